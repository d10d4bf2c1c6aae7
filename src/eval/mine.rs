//! Offline hard pair mining (SPEC.md §4.5): for every patch of a split, its k nearest
//! non-matching patches under a descriptor plus one ordinary matching pair, as a
//! `table:pairs_hard` of a derived version, so evaluation can report random and hard FPR95.
//!
//! ```no_run
//! use porepatch::eval::mine::{mine_hard_pairs, MineOptions};
//! use porepatch::eval::{derive_with_hard_pairs, DeriveOptions};
//! use porepatch::{describe, Dataset, NoProgress, RefExpect, Store};
//!
//! let store = Store::open("demo-store")?;
//! let ds = Dataset::open(&store, "demo")?;
//! let sift = describe::open("sift", &Default::default())?;
//! let mined = mine_hard_pairs(&ds, sift.as_ref(), &MineOptions::default(), &NoProgress)?;
//! let options = DeriveOptions { record: mined.record(), ..Default::default() };
//! let id = derive_with_hard_pairs(&store, &ds, &mined.pairs, &options)?;
//! store.set_ref("demo-hard", &id, RefExpect::Absent)?;
//! # Ok::<(), porepatch::Error>(())
//! ```

use std::collections::BTreeMap;
use std::ops::Range;

use rayon::prelude::*;
use serde_json::{json, Value};

use crate::describe::{describe_indices, Descriptor};
use crate::error::{Error, Result};
use crate::format::{PairRow, Split};
use crate::load::Dataset;
use crate::progress::Progress;

/// Mining settings.
#[derive(Clone, Debug)]
pub struct MineOptions {
    /// Hard negatives per anchor patch (default 4).
    pub k: usize,
    /// The split whose patches are mined (default `test`, the split the pairs table covers).
    pub split: Split,
}

impl Default for MineOptions {
    fn default() -> Self {
        Self {
            k: 4,
            split: Split::Test,
        }
    }
}

/// The result of mining.
#[derive(Clone, Debug)]
pub struct MinedPairs {
    /// Canonical pairs (`patch_a < patch_b`), sorted, unique.
    pub pairs: Vec<PairRow>,
    /// The descriptor that ranked them.
    pub descriptor: String,
    /// The settings used.
    pub options: MineOptions,
    /// Patches that took part (anchors).
    pub anchors: usize,
}

impl MinedPairs {
    /// What a derived version records under `provenance.builder.options.hard_pairs`.
    pub fn record(&self) -> BTreeMap<String, Value> {
        let value = json!({
            "descriptor": self.descriptor,
            "k": self.options.k,
            "split": self.options.split.as_str(),
            "scope": "subject",
            "positives": "next-in-label",
        });
        BTreeMap::from([("hard_pairs".to_string(), value)])
    }
}

/// Describes every patch of `options.split` with `descriptor` and mines hard pairs among them.
pub fn mine_hard_pairs(
    ds: &Dataset,
    descriptor: &dyn Descriptor,
    options: &MineOptions,
    progress: &dyn Progress,
) -> Result<MinedPairs> {
    let view = ds.split(options.split);
    let ranges = view.ranges().to_vec();
    let indices: Vec<u32> = view.indices().collect();
    let descriptors = describe_indices(ds, descriptor, &indices, progress)?;
    let pairs = mine_from_descriptors(ds, &ranges, &descriptors, descriptor.dim(), options.k)?;
    Ok(MinedPairs {
        pairs,
        descriptor: descriptor.name().to_string(),
        options: options.clone(),
        anchors: indices.len(),
    })
}

/// The mining kernel. `ranges` are the patch ranges to mine, each searched on its own (one per
/// subject: neighbouring pores of one face are the hard negatives); `descriptors` holds one row
/// of `dim` floats per patch of the ranges, in order. For each anchor `a`: the `k` nearest
/// patches of its range with another label (ties → lower index) as negatives, and the next patch
/// of its own label (cyclically, in index order) as a positive, when the label has another
/// patch. Positives are deliberately not mined: hard FPR95 then asks how well a descriptor
/// keeps ordinary matches apart from the most confusable non-matches (mining the farthest
/// positive as well would make the mining descriptor fail by construction). Distances are
/// Euclidean. The result is canonical: `(min, max)` per pair, sorted, unique.
/// Cost: `O(Σ n² · dim)` over the ranges, parallel over anchors.
pub fn mine_from_descriptors(
    ds: &Dataset,
    ranges: &[Range<u32>],
    descriptors: &[f32],
    dim: usize,
    k: usize,
) -> Result<Vec<PairRow>> {
    if dim == 0 {
        return Err(Error::input("mine: dim", dim, "must be > 0"));
    }
    let total: usize = ranges.iter().map(|r| r.len()).sum();
    if descriptors.len() != total * dim {
        return Err(Error::input(
            "mine: descriptors",
            descriptors.len(),
            format!("must hold {total} patches × {dim} floats"),
        ));
    }
    let mut pairs = Vec::new();
    let mut offset = 0usize;
    for range in ranges {
        let n = range.len();
        let rows = &descriptors[offset * dim..(offset + n) * dim];
        offset += n;
        let labels = range
            .clone()
            .map(|i| ds.label_of(i as usize))
            .collect::<Result<Vec<u32>>>()?;
        let runs = label_runs(&labels);
        let per_anchor: Vec<Vec<PairRow>> = (0..n)
            .into_par_iter()
            .map(|i| anchor_pairs(rows, dim, &labels, &runs[i], i, k, range.start))
            .collect();
        pairs.extend(per_anchor.into_iter().flatten());
    }
    pairs.sort_by_key(|p| (p.patch_a, p.patch_b));
    pairs.dedup();
    Ok(pairs)
}

/// For each local index, the local range of its label's run (labels are contiguous, SPEC §4.3).
fn label_runs(labels: &[u32]) -> Vec<Range<usize>> {
    let mut runs = Vec::with_capacity(labels.len());
    let mut start = 0;
    while start < labels.len() {
        let end = start + labels[start..].partition_point(|&l| l == labels[start]);
        runs.extend(std::iter::repeat_n(start..end, end - start));
        start = end;
    }
    runs
}

/// The hard pairs of anchor `i` (local index; its label's patches are `run`) of one range
/// starting at global index `base`.
fn anchor_pairs(
    rows: &[f32],
    dim: usize,
    labels: &[u32],
    run: &Range<usize>,
    i: usize,
    k: usize,
    base: u32,
) -> Vec<PairRow> {
    let anchor = &rows[i * dim..(i + 1) * dim];
    // The k best negatives so far, ascending by (distance, index).
    let mut nearest: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
    for (j, row) in rows.chunks_exact(dim).enumerate() {
        if labels[j] == labels[i] {
            continue;
        }
        let d = squared_l2(anchor, row);
        if k > 0 && (nearest.len() < k || d < nearest[k - 1].0) {
            // Insert after equal distances: those have lower indices.
            let at = nearest.partition_point(|&(e, _)| e <= d);
            nearest.insert(at, (d, j));
            nearest.truncate(k);
        }
    }
    let pair = |j: usize, is_match: bool| {
        let (a, b) = (base + i as u32, base + j as u32);
        PairRow {
            patch_a: a.min(b),
            patch_b: a.max(b),
            is_match,
        }
    };
    let next = run.start + (i - run.start + 1) % run.len();
    (next != i)
        .then(|| pair(next, true))
        .into_iter()
        .chain(nearest.into_iter().map(|(_, j)| pair(j, false)))
        .collect()
}

/// Squared Euclidean distance with eight independent accumulators (so it vectorizes); the
/// summation order is fixed, so results do not depend on threads.
fn squared_l2(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            let d = x[l] - y[l];
            acc[l] += d * d;
        }
    }
    acc.iter().sum::<f32>() + tail
}
