//! Evaluating a descriptor on a version's verification pairs: describe the unique patches of the
//! pairs, L2 distances, metrics with a per-subject breakdown (subject of `patch_a`).

use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::{evaluate, EvalOptions, Report};
use crate::describe::{describe_indices, Descriptor};
use crate::error::{Error, Result};
use crate::format::PairRow;
use crate::load::Dataset;
use crate::progress::Progress;

/// Which pairs table of a version to evaluate on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PairSet {
    /// `table:pairs`: random pairs of the test split, half matching (SPEC.md §4.4).
    #[default]
    Random,
    /// `table:pairs_hard`: mined hard pairs (present only in versions that have the table).
    Hard,
}

impl PairSet {
    /// `"random"` or `"hard"`.
    pub fn name(self) -> &'static str {
        match self {
            PairSet::Random => "random",
            PairSet::Hard => "hard",
        }
    }
}

/// The result of [`evaluate_dataset`]: the metrics plus what was evaluated and how fast.
#[derive(Clone, Debug, Serialize)]
pub struct DatasetReport {
    /// Version id (hex).
    pub version: String,
    /// Descriptor name ([`Descriptor::name`]).
    pub descriptor: String,
    /// Descriptor dimension.
    pub dim: usize,
    /// The pairs table evaluated.
    pub pair_set: PairSet,
    /// Unique patches described.
    pub patches: usize,
    /// Wall-clock seconds spent describing them.
    pub describe_seconds: f64,
    /// `patches / describe_seconds`.
    pub patches_per_second: f64,
    /// The metrics.
    #[serde(flatten)]
    pub metrics: Report,
}

/// L2 distances between rows `a[i]` and `b[i]` of `descriptors` (rows of `dim` f32), summed in
/// f32 in coordinate order (deterministic). The caller guarantees every row index is in range.
pub fn l2_distances(descriptors: &[f32], dim: usize, a: &[u32], b: &[u32]) -> Vec<f32> {
    a.par_iter()
        .zip(b.par_iter())
        .map(|(&i, &j)| {
            let x = &descriptors[i as usize * dim..(i as usize + 1) * dim];
            let y = &descriptors[j as usize * dim..(j as usize + 1) * dim];
            x.iter()
                .zip(y)
                .map(|(p, q)| (p - q) * (p - q))
                .sum::<f32>()
                .sqrt()
        })
        .collect()
}

/// First patch of every subject row, plus the total: subjects own contiguous patch ranges in
/// subjects-table order (SPEC.md §1, §4.1).
fn subject_starts(ds: &Dataset) -> Vec<u64> {
    let mut starts = Vec::with_capacity(ds.subjects().len() + 1);
    let mut at = 0u64;
    for s in ds.subjects() {
        starts.push(at);
        at += s.n_patches;
    }
    starts.push(at);
    starts
}

/// Evaluates descriptor `d` on the pairs of `ds` named by `pairs`: describes each patch that
/// occurs in a pair once ([`describe_indices`]), computes L2 distances and the metrics of
/// [`evaluate`], grouped per subject of `patch_a`. Errors when the version has no such pairs.
pub fn evaluate_dataset(
    ds: &Dataset,
    d: &dyn Descriptor,
    pairs: PairSet,
    options: &EvalOptions,
    progress: &dyn Progress,
) -> Result<DatasetReport> {
    let rows: Vec<PairRow> = match pairs {
        PairSet::Random => ds.pairs()?,
        PairSet::Hard => ds.pairs_hard()?.ok_or_else(|| {
            Error::input(
                "pairs",
                "hard",
                format!(
                    "version {} has no pairs_hard table (mine hard pairs first: `porepatch mine`)",
                    ds.id().to_hex()
                ),
            )
        })?,
    };
    if rows.is_empty() {
        return Err(Error::input(
            "pairs",
            format!("0 {} pairs in version {}", pairs.name(), ds.id().to_hex()),
            "evaluation needs verification pairs (the version has no test split?)",
        ));
    }
    let mut unique: Vec<u32> = rows.iter().flat_map(|p| [p.patch_a, p.patch_b]).collect();
    unique.par_sort_unstable();
    unique.dedup();
    let start = Instant::now();
    let descriptors = describe_indices(ds, d, &unique, progress)?;
    let seconds = start.elapsed().as_secs_f64();
    let dim = d.dim();
    if descriptors.len() != unique.len() * dim {
        return Err(Error::input(
            format!("descriptor {}", d.name()),
            format!("{} values for {} patches", descriptors.len(), unique.len()),
            format!("describe_indices must return patches × dim ({dim})"),
        ));
    }
    // Row of each pair's patches in `descriptors` (every pair index is in `unique`).
    let row = |p: u32| unique.partition_point(|&u| u < p) as u32;
    let a: Vec<u32> = rows.par_iter().map(|p| row(p.patch_a)).collect();
    let b: Vec<u32> = rows.par_iter().map(|p| row(p.patch_b)).collect();
    let distances = l2_distances(&descriptors, dim, &a, &b);
    let is_match: Vec<bool> = rows.iter().map(|p| p.is_match).collect();
    let starts = subject_starts(ds);
    // The last subject starting at or before patch_a (empty subjects share a start with the
    // next one, which the search skips). starts[0] = 0, so the point is ≥ 1.
    let groups: Vec<u32> = rows
        .iter()
        .map(|p| (starts.partition_point(|&s| s <= u64::from(p.patch_a)) - 1) as u32)
        .collect();
    let names: Vec<String> = ds.subjects().iter().map(|s| s.id.clone()).collect();
    let metrics = evaluate(&distances, &is_match, Some((&groups, &names)), options)?;
    Ok(DatasetReport {
        version: ds.id().to_hex(),
        descriptor: d.name().to_string(),
        dim,
        pair_set: pairs,
        patches: unique.len(),
        describe_seconds: seconds,
        patches_per_second: if seconds > 0.0 {
            unique.len() as f64 / seconds
        } else {
            f64::INFINITY
        },
        metrics,
    })
}
