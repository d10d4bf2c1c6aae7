//! Training-side sampling: point batches for HardNet/HyNet-style training, in-batch hardest
//! negatives on the CPU, and geometric (spatial) hard negatives from the points table.
//!
//! - [`PointBatchSampler`] (`batch.rs`): batches of B distinct labels × k patches, the k patches
//!   of a label from distinct images; HardNet or HyNet mode; deterministic from
//!   `(seed, epoch)`, random access by `(epoch, step)`, partitioned by `(rank, world_size)`.
//! - [`hardest_negatives`] (`hardest.rs`): HardNet's hardest-in-batch negative per anchor,
//!   certified exact against an f64 reference.
//! - [`GeometricNegatives`] (`geometric.rs`, on the k-d tree of `kdtree.rs`): other 3D points of
//!   the same subject near a label on the face.
//!
//! # Randomness (normative for reimplementations)
//!
//! All randomness is [`SplitMix64`](crate::rng::SplitMix64) (SPEC.md §4.4):
//! `next_u64` adds `0x9E3779B97F4A7C15` to the state and returns the standard SplitMix64 mix;
//! `below(n)` draws `v = next_u64()` until `v < u64::MAX - (u64::MAX % n)` and returns `v % n`.
//! Streams are keyed with [`derive_seed`]: `h = seed; for w in words: h =
//! SplitMix64(h ^ w).next_u64()`, so the stream for words `[w0, w1, …]` is
//! `SplitMix64(derive_seed(seed, [w0, w1, …]))`. The first word is a tag naming the use (the
//! `TAG_*` constants below). `shuffle(v)` is the forward Fisher–Yates shuffle: for `i` in
//! `0 .. len-1`: `j = i + below(len - i)`, swap `v[i]` and `v[j]` (nothing is drawn for
//! `len ≤ 1`). The full batch algorithms are in the [`batch`] module documentation.

pub mod batch;
mod geometric;
mod hardest;
mod kdtree;

pub use batch::{Batch, PointBatchSampler};
pub use geometric::GeometricNegatives;
pub use hardest::{
    hardest_negatives, hardest_negatives_labeled, hardest_negatives_naive, HardestConfig,
    HardestNegative, NegativeSide,
};

/// Tag of the HardNet-mode label stream of one batch: words `[TAG_HARDNET, epoch, step]`.
pub const TAG_HARDNET: u64 = 1;
/// Tag of the HardNet-mode patch stream of one label of a batch: words
/// `[TAG_PATCHES, epoch, step, position in the global batch]`.
pub const TAG_PATCHES: u64 = 2;
/// Tag of the HyNet-mode label order of one round: words `[TAG_ROUND, epoch, round]`.
pub const TAG_ROUND: u64 = 3;
/// Tag of the HyNet-mode patch groups of one label in one epoch: words
/// `[TAG_GROUPS, epoch, dataset label]`.
pub const TAG_GROUPS: u64 = 4;

pub use crate::rng::derive_seed;
pub(crate) use crate::rng::shuffle;

/// How batches are drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SamplerMode {
    /// HardNet: every batch draws its labels at random (distinct within the batch, with
    /// replacement across batches) and the patches of each label at random.
    HardNet,
    /// HyNet/SOSNet: within an epoch every patch is used at most once; labels are visited in
    /// rounds, each round a fresh shuffle.
    #[default]
    HyNet,
}

/// Optional geometric filling of batches: some labels of each batch are spatial neighbours
/// (same subject, within `radius` on the face) of labels already in it, so in-batch negatives
/// are hard.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GeometricConfig {
    /// Neighbourhood radius in world units of the points table (`xyz`); finite, > 0.
    pub radius: f64,
    /// Target fraction of each batch's labels that are neighbours, in `[0, 1)`.
    pub fraction: f64,
    /// Neighbour candidates kept per label (nearest first), ≥ 1.
    pub neighbours: usize,
}

impl GeometricConfig {
    /// `radius` and `fraction` with 8 neighbour candidates per label.
    pub fn new(radius: f64, fraction: f64) -> Self {
        GeometricConfig {
            radius,
            fraction,
            neighbours: 8,
        }
    }
}

/// Configuration of a [`PointBatchSampler`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SamplerConfig {
    /// B: distinct labels per batch (per rank), default 512.
    pub labels_per_batch: usize,
    /// k: patches per label, from distinct images, ≥ 2, default 2.
    pub patches_per_label: usize,
    /// Sampling mode, default HyNet.
    pub mode: SamplerMode,
    /// Seed of every random stream.
    pub seed: u64,
    /// This process's rank, `< world_size`, default 0.
    pub rank: usize,
    /// Number of ranks sharing each step, ≥ 1, default 1.
    pub world_size: usize,
    /// Optional geometric filling (needs the version's points table).
    pub geometric: Option<GeometricConfig>,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            labels_per_batch: 512,
            patches_per_label: 2,
            mode: SamplerMode::HyNet,
            seed: 0,
            rank: 0,
            world_size: 1,
            geometric: None,
        }
    }
}
