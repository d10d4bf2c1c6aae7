//! What changed between two versions, down to the 3D point (`porepatch diff`): lineage and
//! options, the paper's Table 2 side by side, subjects added, removed, changed or identical,
//! the objects shared and what a push of B costs where A is published, which points persisted
//! (by id within one reconstruction, else geometrically after aligning the cameras), how far
//! patch centres moved, and which verification pairs survive.
//!
//! Metadata only by default: tables and the patches' metadata columns of the shards of changed
//! subjects (whose pixel pages are never touched in a raw store); a subject whose shard objects
//! are the same in both versions is not read at all. `pixels` adds the mean absolute pixel
//! difference of the patches compared, reading those shards' pixels.
//!
//! ```no_run
//! use porepatch::diff::{diff, DiffOptions};
//! use porepatch::{Dataset, NoProgress, Store};
//! let store = Store::open("demo-store")?;
//! let (a, b) = (Dataset::open(&store, "v1")?, Dataset::open(&store, "v2")?);
//! let report = diff(&a, &b, &DiffOptions::default(), &NoProgress)?;
//! println!("{}", report.to_markdown());
//! # Ok::<(), porepatch::Error>(())
//! ```

mod counts;
mod geometry;
mod lineage;
mod objects;
mod patches;
mod points;
mod render;
mod subjects;
mod summary;

use serde::{Deserialize, Serialize};

pub use counts::{CountRow, Counts};
pub use geometry::{
    centre as camera_centre, median_spacing, rotation as camera_rotation, umeyama, KdTree,
    Similarity, SimilarityReport,
};
pub use lineage::{GeneratorSide, Lineage, OptionChange, Relation};
pub use objects::{KindObjects, Objects, PushCost};
pub use patches::{PairsDiff, PatchMatch, PatchesDiff};
pub use points::{PointMatch, PointsDiff};
pub use subjects::{SubjectChange, SubjectSide, SubjectsDiff};
pub use summary::Summary;

use crate::error::Result;
use crate::load::Dataset;
use crate::progress::Progress;

/// The `format` member of every diff this version writes (`schema/diff.schema.json`).
pub const DIFF_FORMAT: &str = "porepatch-diff/1";

/// How to diff.
#[derive(Clone, Debug, Default, PartialEq)]
#[non_exhaustive]
pub struct DiffOptions {
    /// Geometric matching: a B point persists when it is A's mutual nearest neighbour within
    /// this distance (A's world units) after alignment. Default, per subject: half the median
    /// distance between A's points and their nearest neighbours.
    pub tolerance: Option<f64>,
    /// Also compare the pixels of the patches compared (reads those shards' pixels).
    pub pixels: bool,
}

impl DiffOptions {
    /// Sets `tolerance`.
    pub fn tolerance(mut self, tolerance: Option<f64>) -> Self {
        self.tolerance = tolerance;
        self
    }

    /// Sets `pixels`.
    pub fn pixels(mut self, yes: bool) -> Self {
        self.pixels = yes;
        self
    }
}

/// One side of the diff.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct VersionSide {
    /// Version id.
    pub id: String,
    /// Where it was read from.
    pub store: String,
    /// The manifest's `dataset`.
    pub dataset: String,
    /// The manifest's `label`.
    pub label: String,
    /// The manifest's `created`.
    pub created: String,
}

impl VersionSide {
    fn of(ds: &Dataset) -> Self {
        let m = ds.manifest();
        VersionSide {
            id: ds.id().to_hex(),
            store: ds.store().location(),
            dataset: m.dataset.clone(),
            label: m.label.clone(),
            created: m.created.clone(),
        }
    }
}

/// Shard objects the diff mapped, per side (never those of identical subjects).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Reads {
    /// Shards of A read.
    pub shards_a: u64,
    /// Shards of B read.
    pub shards_b: u64,
    /// Whether pixels were read (`DiffOptions::pixels`).
    pub pixels: bool,
}

/// Everything `porepatch diff` reports (its `--json`, `schema/diff.schema.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VersionDiff {
    /// Always [`DIFF_FORMAT`].
    pub format: String,
    /// The old version.
    pub a: VersionSide,
    /// The new version.
    pub b: VersionSide,
    /// Ancestry, generating descriptors and options.
    pub lineage: Lineage,
    /// Table 2 side by side, and per split.
    pub counts: Counts,
    /// Subjects added, removed, changed and identical.
    pub subjects: SubjectsDiff,
    /// Objects shared and not, and the cost of pushing B where A is.
    pub objects: Objects,
    /// Point persistence over the subjects in both (ok in both).
    pub points: PointsDiff,
    /// Patches of persisted points in the same image.
    pub patches: PatchesDiff,
    /// A's verification pairs in B.
    pub pairs: PairsDiff,
    /// What was read.
    pub reads: Reads,
}

impl VersionDiff {
    /// True when nothing differs but, perhaps, the version ids' history: no subject added,
    /// removed or changed, no option changed and no object only on one side.
    pub fn is_empty(&self) -> bool {
        self.subjects.added.is_empty()
            && self.subjects.removed.is_empty()
            && self.subjects.changed.is_empty()
            && self.lineage.options.is_empty()
            && self.objects.only_a() == 0
            && self.objects.only_b() == 0
    }
}

/// Diffs version `a` (old) against `b` (new); they may come from two stores.
pub fn diff(
    a: &Dataset,
    b: &Dataset,
    options: &DiffOptions,
    progress: &dyn Progress,
) -> Result<VersionDiff> {
    let lineage = lineage::lineage(a, b)?;
    let counts = counts::counts(a, b);
    let objects = objects::objects(a, b)?;
    let tables = subjects::Tables::read(a, b)?;
    let (subjects, details) = subjects::compare(a, b, &tables, options, progress)?;
    let points = points::PointsDiff::pool(&details);
    let patches = patches::PatchesDiff::pool(&details, options.pixels);
    let pairs = patches::pairs(a, b, &tables, &subjects, &details)?;
    let mapped = |ds: &Dataset| (0..ds.num_shards()).filter(|&s| ds.is_mapped(s)).count() as u64;
    Ok(VersionDiff {
        format: DIFF_FORMAT.into(),
        a: VersionSide::of(a),
        b: VersionSide::of(b),
        lineage,
        counts,
        subjects,
        objects,
        points,
        patches,
        pairs,
        reads: Reads {
            shards_a: mapped(a),
            shards_b: mapped(b),
            pixels: options.pixels,
        },
    })
}
