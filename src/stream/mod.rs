//! Streaming for training loops: deterministic epochs over shards, split over ranks and
//! workers, resumable in O(1), prefetched from local or remote stores.
//!
//! The order of an epoch is a pure function of (version, the [`StreamOptions`], epoch): never
//! of the number of nodes, ranks or workers, of timing, or of shared memory. Every consumer
//! computes its own slice; nothing is coordinated, so nothing can race or hang.
//!
//! # The epoch order
//!
//! SPEC.md §9 is the normative text (with point streams and the state's JSON); in short:
//!
//! Randomness is [`SplitMix64`](crate::rng::SplitMix64) keyed by
//! [`derive_seed`](crate::rng::derive_seed) and the forward Fisher–Yates
//! [`shuffle`](crate::rng::shuffle) (SPEC.md §4.4, `sample` module docs). Options: `seed`,
//! `partitions` C ≥ 1, `block_shards` ≥ 1, `chunk` u ≥ 1, `tail` ∈ {drop, pad}, `shuffle`,
//! `split` (train, test, holdout or all).
//!
//! 1. **Layout.** The version's shards in manifest order whose subject is in `split` (all for
//!    none), each a contiguous range of dataset indices; N = their patches.
//! 2. **Shard order.** If `shuffle`, shuffle the list of shards with
//!    `SplitMix64(derive_seed(seed, [16, epoch]))`. X = the shards' index ranges concatenated.
//! 3. **Partitions.** L = ⌊N / (C·u)⌋·u (drop) or ⌈N / (C·u)⌉·u (pad); drop with L = 0 is an
//!    error. X' = the first C·L elements of X repeated cyclically (drop: X truncated; pad: X
//!    followed by X again…). Partition c is X'[c·L .. (c+1)·L).
//! 4. **Blocks.** Walking partition c, a *span* is a maximal run of consecutive elements taken
//!    from one shard range (a new span starts at each shard change, and where X' wraps); block
//!    b is spans b·block_shards .. (b+1)·block_shards (the last block may hold fewer). If
//!    `shuffle`, the elements of block b are shuffled with
//!    `SplitMix64(derive_seed(seed, [17, epoch, c, b]))`. P_c = its blocks in order.
//! 5. **Global order.** Position p ∈ [0, C·L): chunk q = ⌊p / u⌋, partition c = q mod C, index
//!    i = ⌊q / C⌋·u + (p mod u); `G[p] = P_c[i]`. So consecutive chunks of u positions cycle
//!    through the partitions.
//! 6. **Consumers.** A [`Topology`] (W ranks × K workers, per-rank batch b) resuming at
//!    `start` (= `samples_seen`, 0 for a fresh epoch) runs S = ⌊(C·L − start) / (W·b)⌋ steps
//!    (drop) or ⌈…⌉ (pad; 0 when start ≥ C·L). At step t, rank r takes positions
//!    `start + t·W·b + r·b + j`, j ∈ [0, b), in that order; a position p ≥ C·L reads
//!    `G[p − C·L]` (pad). Worker w of a rank produces its steps t ≡ w (mod K) (the order a
//!    PyTorch DataLoader yields them in).
//!
//! # Guarantees, by construction
//!
//! - **Every rank runs the same number of steps** (S) of b samples: no rank waits on another.
//! - **Exactly once, with a stated tail.** The positions consumed are `[start, start + S·W·b)`.
//!   With drop each sample is used at most once; [`EpochOrder::dropped`] + the plan's tail are
//!   left out. With pad every sample is used at least once; [`EpochOrder::padded`] + the plan's
//!   tail repeat the first positions. The union is the same for every topology up to that
//!   tail (pad: the same set of samples, whatever the topology).
//! - **Resume in O(1)**, on the same or another topology: the state is `(epoch,
//!   samples_seen)`; resuming computes step 6 with `start = samples_seen`, replaying nothing.
//!   Only the options and the version must match ([`StreamState::check`] says what differs);
//!   `world_size`, `workers` and `batch_size` may change freely. On the same topology the
//!   resumed stream is exactly the rest of the uninterrupted one.
//! - **Bounded residency.** A consumer reads its positions in increasing order, so in every
//!   partition it touches it needs only the blocks its next positions fall in:
//!   [`EpochPlan::resident_shards`] bounds the shards it holds at once, and the loader
//!   refuses a cache that could not hold them.
//!
//! Locality across nodes: with C = W (or a multiple of W, or W a multiple of C) and u = b,
//! rank r reads only the partitions ≡ r (mod gcd(C, W)), so nodes download disjoint shards.
//! With C = 1 (the default) every rank reads the same window of one order.

mod loader;
mod order;
mod state;
mod views;

use serde::{Deserialize, Serialize};

pub use loader::{
    BatchData, Decode, LoaderOptions, LoaderStats, Recycler, StreamBatch, StreamLoader,
};
pub use order::{Cursor, EpochOrder, Layout};
pub use state::{StreamState, STATE_FORMAT};
pub use views::point_views_of;
pub(crate) use views::{capacity, groups};

use crate::error::{Error, Result};
use crate::format::Split;
use std::ops::Range;
use std::sync::Arc;

/// Tag of the per-epoch shard order: words `[TAG_STREAM_SHARDS, epoch]`.
pub const TAG_STREAM_SHARDS: u64 = 16;
/// Tag of the shuffle of one block: words `[TAG_STREAM_BLOCK, epoch, partition, block]`.
pub const TAG_STREAM_BLOCK: u64 = 17;
/// Tag of a point stream's random views of one label: words `[TAG_STREAM_VIEWS, epoch, label]`.
pub const TAG_STREAM_VIEWS: u64 = 18;
/// Tag of a point stream's groups of one label for one cycle of epochs: words
/// `[TAG_STREAM_CYCLE, cycle, label]`.
pub const TAG_STREAM_CYCLE: u64 = 19;

/// Largest number of canonical partitions.
pub const MAX_PARTITIONS: u32 = 1 << 16;
/// Largest chunk, block span count and batch size.
pub const MAX_UNIT: u32 = 1 << 24;

/// What happens to the samples that do not fill a whole partition or step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Tail {
    /// Leave them out (each sample at most once per epoch).
    #[default]
    Drop,
    /// Repeat the first positions of the order (each sample at least once per epoch).
    Pad,
}

/// How a point stream picks a label's k views each epoch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViewMode {
    /// HyNet/SOSNet: the label's patches form t groups of k from distinct images; epoch e uses
    /// group e mod t, so each patch is used at most once per epoch and, over t consecutive
    /// epochs, each grouped patch exactly once.
    #[default]
    Cycle,
    /// HardNet: k patches at random each epoch (distinct images first).
    Random,
}

/// The options that fix an epoch's order (part of the resume state).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
#[non_exhaustive]
pub struct StreamOptions {
    /// Seed of every random stream.
    pub seed: u64,
    /// Canonical partitions C (≥ 1).
    pub partitions: u32,
    /// Spans (≈ shards) per shuffle block (≥ 1): the shuffle's reach and the residency unit.
    pub block_shards: u32,
    /// Positions per chunk u when interleaving partitions (≥ 1; set it to the batch size when
    /// C > 1).
    pub chunk: u32,
    /// The tail rule.
    pub tail: Tail,
    /// Shuffle shards and blocks (false: dataset order, e.g. for evaluation).
    pub shuffle: bool,
    /// Only the subjects of this split (`None`: every subject).
    pub split: Option<Split>,
    /// 0: a patch stream (a sample is a patch). k ≥ 2: a point stream (a sample is a label
    /// with at least k patches, delivered as k views).
    #[serde(default)]
    pub views: u32,
    /// How a point stream picks views.
    #[serde(default)]
    pub view_mode: ViewMode,
}

impl Default for StreamOptions {
    fn default() -> Self {
        StreamOptions {
            seed: 0,
            partitions: 1,
            block_shards: 4,
            chunk: 1,
            tail: Tail::Drop,
            shuffle: true,
            split: None,
            views: 0,
            view_mode: ViewMode::Cycle,
        }
    }
}

impl StreamOptions {
    /// The defaults with `seed`.
    pub fn seeded(seed: u64) -> Self {
        StreamOptions {
            seed,
            ..Self::default()
        }
    }

    /// Checks the ranges of the numeric options.
    pub fn check(&self) -> Result<()> {
        check_ranges(
            "stream option",
            &[
                ("partitions", self.partitions, MAX_PARTITIONS),
                ("block_shards", self.block_shards, MAX_UNIT),
                ("chunk", self.chunk, MAX_UNIT),
            ],
        )?;
        if self.views == 1 || self.views > 1024 {
            return Err(Error::input(
                "stream option views",
                self.views,
                "must be 0 (patches) or 2..=1024 (views per point)",
            ));
        }
        if self.views > 0 && self.tail == Tail::Pad {
            return Err(Error::input(
                "stream option tail",
                "pad",
                "a point stream uses each label at most once per epoch: use tail = drop",
            ));
        }
        Ok(())
    }

    /// `name: self value, other value` for every option that differs.
    pub fn differences(&self, other: &StreamOptions) -> Vec<String> {
        let (a, b) = (self.fields(), other.fields());
        a.into_iter()
            .zip(b)
            .filter(|(x, y)| x.1 != y.1)
            .map(|(x, y)| format!("{}: state {}, stream {}", x.0, x.1, y.1))
            .collect()
    }

    fn fields(&self) -> [(&'static str, String); 9] {
        [
            ("seed", self.seed.to_string()),
            ("partitions", self.partitions.to_string()),
            ("block_shards", self.block_shards.to_string()),
            ("chunk", self.chunk.to_string()),
            ("tail", format!("{:?}", self.tail).to_lowercase()),
            ("shuffle", self.shuffle.to_string()),
            (
                "split",
                self.split.map_or("all", |s| s.as_str()).to_string(),
            ),
            ("views", self.views.to_string()),
            ("view_mode", format!("{:?}", self.view_mode).to_lowercase()),
        ]
    }
}

/// Refuses any `(name, value, max)` whose value is outside `1..=max`, naming it as
/// `{prefix} {name}`.
fn check_ranges(prefix: &str, ranges: &[(&str, u32, u32)]) -> Result<()> {
    for &(what, value, max) in ranges {
        if value == 0 || value > max {
            return Err(Error::input(
                format!("{prefix} {what}"),
                value,
                format!("must be in 1..={max}"),
            ));
        }
    }
    Ok(())
}

/// Who consumes an epoch: W ranks, K loader workers per rank, b samples per rank per step.
/// Not part of the order: a stream may resume on another topology.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Topology {
    /// Ranks W (≥ 1).
    pub world_size: u32,
    /// Loader workers per rank K (≥ 1).
    pub workers: u32,
    /// Samples per rank per step b (≥ 1).
    pub batch_size: u32,
}

impl Topology {
    /// One rank, one worker, batches of `batch_size`.
    pub fn single(batch_size: u32) -> Self {
        Topology {
            world_size: 1,
            workers: 1,
            batch_size,
        }
    }

    fn check(&self) -> Result<()> {
        check_ranges(
            "stream",
            &[
                ("world_size", self.world_size, MAX_PARTITIONS),
                ("workers", self.workers, MAX_PARTITIONS),
                ("batch_size", self.batch_size, MAX_UNIT),
            ],
        )
    }

    /// Samples per step over all ranks (W·b).
    pub fn global_batch(&self) -> u64 {
        u64::from(self.world_size) * u64::from(self.batch_size)
    }
}

/// One epoch for one topology from a start position (step 6 of the module docs).
#[derive(Clone, Debug)]
pub struct EpochPlan {
    order: Arc<EpochOrder>,
    topology: Topology,
    start: u64,
    steps: u64,
}

impl EpochPlan {
    /// The plan of `order` for `topology`, resuming after `start` consumed positions.
    pub fn new(order: Arc<EpochOrder>, topology: Topology, start: u64) -> Result<Self> {
        topology.check()?;
        let remaining = order.len().saturating_sub(start);
        let per_step = topology.global_batch();
        let steps = match order.options().tail {
            Tail::Drop => remaining / per_step,
            Tail::Pad => remaining.div_ceil(per_step),
        };
        Ok(EpochPlan {
            order,
            topology,
            start,
            steps,
        })
    }

    /// The order.
    pub fn order(&self) -> &Arc<EpochOrder> {
        &self.order
    }

    /// The topology.
    pub fn topology(&self) -> Topology {
        self.topology
    }

    /// The first position consumed.
    pub fn start(&self) -> u64 {
        self.start
    }

    /// Steps every rank runs (S).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One past the last position consumed: `start + S·W·b`.
    pub fn end(&self) -> u64 {
        self.start + self.steps * self.topology.global_batch()
    }

    /// Positions of the epoch's remaining order left out by the step tail (drop).
    pub fn tail_dropped(&self) -> u64 {
        self.order.len().saturating_sub(self.end().max(self.start))
    }

    /// Positions past the end of the order read again from its start (pad).
    pub fn tail_padded(&self) -> u64 {
        self.end().saturating_sub(self.order.len().max(self.start))
    }

    /// The global positions rank `rank` takes at step `step` (`< W`, `< S`; may reach past the
    /// order's end under pad: read them with [`Cursor::index_at`], which wraps).
    pub fn positions(&self, rank: u32, step: u64) -> Range<u64> {
        let b = u64::from(self.topology.batch_size);
        let first = self.start + step * self.topology.global_batch() + u64::from(rank) * b;
        first..first + b
    }

    /// The worker of a rank that produces step `step`.
    pub fn worker_of(&self, step: u64) -> u32 {
        (step % u64::from(self.topology.workers)) as u32
    }

    /// An upper bound on the shards one consumer (a rank's loader, or one worker when
    /// `workers` > 1) holds at once while `lookahead` steps beyond the current one are in
    /// flight: partitions it touches × blocks a window of its positions overlaps ×
    /// `block_shards`, at most the shards the epoch reads.
    pub fn resident_shards(&self, lookahead: u64) -> u64 {
        let o = self.order.options();
        let (c, u) = (u64::from(o.partitions), u64::from(o.chunk));
        let span = (lookahead + 1)
            .saturating_mul(u64::from(self.topology.workers))
            .saturating_mul(self.topology.global_batch());
        // Chunks a window of `span` positions overlaps, then those of one partition.
        let chunks = span.div_ceil(u) + 1;
        let window = (chunks.div_ceil(c) + 1).saturating_mul(u);
        let mut blocks = self.order.max_blocks_in_window(window);
        if o.tail == Tail::Pad {
            // A window that wraps also reads the first block of each partition.
            blocks += 1;
        }
        let touched = self.partitions_touched();
        touched
            .saturating_mul(blocks)
            .saturating_mul(u64::from(o.block_shards))
            .min(self.order.distinct_shards())
    }

    /// Partitions one rank's positions fall in (all C unless chunks align with steps).
    fn partitions_touched(&self) -> u64 {
        let o = self.order.options();
        let (c, u) = (u64::from(o.partitions), u64::from(o.chunk));
        let per_step = self.topology.global_batch();
        if c == 1 || !per_step.is_multiple_of(u) {
            return c;
        }
        // Each step advances the chunk by W·b/u, so the pattern repeats after C steps.
        let (w, c_steps) = (u64::from(self.topology.world_size), c);
        if w.saturating_mul(c_steps) > 1 << 20 {
            return c;
        }
        // Only `start mod (C·u)` shifts the pattern; a hostile `start` (from a state) cannot
        // overflow this way.
        let base = self.start % (c * u);
        let b = u64::from(self.topology.batch_size);
        let mut most = 0;
        for rank in 0..self.topology.world_size {
            let mut seen = vec![false; c as usize];
            for step in 0..c_steps {
                let first = base + step * per_step + u64::from(rank) * b;
                let (first, last) = (first / u, (first + b - 1) / u);
                for q in first..=last.min(first + c) {
                    seen[(q % c) as usize] = true;
                }
            }
            most = most.max(seen.iter().filter(|&&s| s).count() as u64);
        }
        most
    }
}
