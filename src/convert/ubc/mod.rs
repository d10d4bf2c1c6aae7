//! The UBC PhotoTour (Brown) layout: [`export_ubc`] writes a version's patches to it and
//! [`import_ubc`] reads one into a store. Export → import → export is byte-identical.
//!
//! # Layout written
//!
//! - `patchesNNNN.bmp`: 1024×1024 8-bit grey-palette BMP sheets of 16×16 patches, left to right
//!   then top to bottom ([`bmp`]); numbers zero-padded to at least 4 digits so lexical order is
//!   patch order; the last sheet is padded with black cells.
//! - `info.txt`: per patch `<point id> 0`. Point ids are dense from 0 in export order and the
//!   patches of a point are contiguous (dataset order already groups patches by label).
//! - `interest.txt`: per patch `<image id> <x> <y> 0 1`: the COLMAP image id and patch centre
//!   (COLMAP pixel convention) printed as the shortest decimal that parses back to the same `f32`
//!   (never exponent notation), then orientation 0 (patches are axis-aligned) and scale 1 (one
//!   patch pixel per image pixel). Import reads the first three columns only.
//! - `m50_<n>_<n>_0.txt`: per pair `<patch 1> <point 1> 0 <patch 2> <point 2> 0`, ids as in
//!   `info.txt`, `⌈n/2⌉` matching and `⌊n/2⌋` non-matching pairs.
//!
//! Every line ends with `\n`; nothing else is written, so the bytes depend only on the version
//! and the options.
//!
//! # Which patches and pairs
//!
//! The export holds the patches of one split, or all patches (the default: a UBC directory is
//! one dataset, like Liberty), in dataset order. The m50 files are chosen per export:
//!
//! 1. Sizes: `--pairs`, else the sizes an imported version recorded (`m50_sizes` in its builder
//!    options), else 100,000.
//! 2. A size an imported version recorded as its own segment (`m50_segments`, written when its
//!    m50 files were not nested, see below) is written verbatim from that segment of the pairs
//!    table, under its original file name, when all its patches are exported.
//! 3. Every other size draws on one sequence `S`: let `N` be the largest such size. If the
//!    version's pairs table, restricted to pairs with both patches exported (in table order),
//!    has at least `⌈N/2⌉` matching and `⌊N/2⌋` non-matching pairs, `S` is that list. Otherwise
//!    `S` is `N` pairs drawn by SPEC.md §4.4's generator ([`crate::writer::pairs::random_pairs`])
//!    over the exported patches (labels as exported, positive pairs preferring two images) with
//!    seed [`M50_SEED`]: positives at even positions, negatives at odd ones.
//! 4. The file of size `n` holds the first `⌈n/2⌉` matching and the first `⌊n/2⌋` non-matching
//!    pairs of `S`, in `S` order. So every smaller file is a selection of the largest one.
//!
//! # Import
//!
//! Labels come from `info.txt` (patches grouped by point id; labels dense in point id order),
//! image ids and centres from `interest.txt`, pairs from every `m50_*.txt`. Patches are stored
//! in the writer's canonical order (point id, image id, file order), which for our own exports
//! is the file order; pair patch ids are remapped through that permutation. When every smaller
//! m50 file is the selection (rule 4) of the largest, the pairs table is the largest file and the
//! builder options record `m50_sizes`; otherwise the table is every file in ascending size order
//! and `m50_segments` records each file's name, size and row range. No cameras; points have
//! zero position and normal; provenance source is `UBC PhotoTour/<name>`.

pub mod bmp;
mod export;
mod import;
mod m50;

use std::path::PathBuf;

pub use export::export_ubc;
pub use import::import_ubc;

use crate::format::{Split, VersionId};

/// Seed of the deterministic pair draw (rule 3 above).
pub const M50_SEED: u64 = 50;
/// The m50 size exported when neither the options nor the version name one (torchvision reads
/// only `m50_100000_100000_0.txt`).
pub const DEFAULT_PAIRS: usize = 100_000;
/// The builder name import records in provenance.
pub const IMPORT_BUILDER: &str = "porepatch import ubc";

/// How to export.
#[derive(Clone, Debug, Default)]
pub struct ExportOptions {
    /// The split to export; `None` exports every patch.
    pub split: Option<Split>,
    /// m50 sizes; `None` = the sizes an imported version recorded, else [`DEFAULT_PAIRS`].
    pub pair_sizes: Option<Vec<usize>>,
    /// Replace an existing non-empty output directory.
    pub force: bool,
    /// Delete torchvision's cache `<parent>/<basename>.pt` instead of refusing to export.
    pub remove_stale_cache: bool,
}

/// Where the pairs of an m50 file came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PairOrigin {
    /// The version's pairs table (rule 3, first case).
    Table,
    /// Drawn with [`M50_SEED`] (rule 3, second case).
    Sampled,
    /// A segment an import recorded (rule 2).
    Recorded,
}

/// One m50 file written.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct M50File {
    /// File name.
    pub file: String,
    /// Pairs in it.
    pub pairs: usize,
    /// Where they came from.
    pub origin: PairOrigin,
}

/// What an export wrote.
#[derive(Clone, Debug)]
pub struct ExportReport {
    /// The output directory.
    pub dir: PathBuf,
    /// Patches exported.
    pub patches: usize,
    /// Distinct point ids (labels) exported.
    pub points: usize,
    /// BMP sheets written.
    pub sheets: usize,
    /// m50 files written, in size order.
    pub m50: Vec<M50File>,
    /// Whether a stale torchvision cache was removed.
    pub removed_cache: Option<PathBuf>,
}

/// How to import.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Subject id and provenance name, e.g. `liberty`.
    pub name: String,
    /// Split of the one subject (test by default).
    pub split: Split,
    /// Dataset name recorded in the manifest.
    pub dataset: String,
    /// Version label recorded in the manifest.
    pub label: String,
    /// Creation time (RFC 3339); `None` = `SOURCE_DATE_EPOCH` or now.
    pub created: Option<String>,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            name: "liberty".into(),
            split: Split::Test,
            dataset: "UBC PhotoTour".into(),
            label: "ubc".into(),
            created: None,
        }
    }
}

/// What an import stored.
#[derive(Clone, Debug)]
pub struct ImportReport {
    /// The new version.
    pub version: VersionId,
    /// Patches read.
    pub patches: usize,
    /// Distinct point ids.
    pub points: usize,
    /// Rows of the pairs table.
    pub pairs: usize,
    /// m50 files read, `(file name, pairs)`, in size order.
    pub m50: Vec<(String, usize)>,
    /// Whether the smaller m50 files were selections of the largest (pairs table = largest).
    pub nested: bool,
}
