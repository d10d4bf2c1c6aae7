//! The paper's selection rule (Sec. 4.1; `shared/reference/dmce-loop.md` §1.4): among the
//! trained candidates, dense points first; among those within a tolerance τ (5 %) of the most,
//! sparse points; among those within τ of the most, the lowest mean reprojection error. Each
//! step stops as soon as one candidate is left. This reproduces every choice the paper made
//! (Stage 1 → HyNet, Stages 2 and 3 → AFSRNet, and the 9 per-subject "BEST" labels of Table 6).
//!
//! ```
//! use porepatch::dmce::{select, Candidate};
//! let c = |name: &str, dense, sparse, reproj| Candidate::new(name, Some(dense), sparse, reproj);
//! let s = select(&[c("a", 100.0, 10.0, 0.9), c("b", 97.0, 12.0, 0.8)], 0.05)?;
//! assert_eq!(s.winner, "b"); // within 5 % on dense points, more sparse points
//! # Ok::<(), porepatch::Error>(())
//! ```

use serde::Serialize;

use crate::error::{Error, Result};

/// One candidate descriptor's reconstruction quality (a subject's, or the mean over subjects).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Candidate {
    /// Its name (e.g. `Pore-HyNet-V1`).
    pub name: String,
    /// Dense points; `None` when no dense cloud was made (then every candidate must lack one,
    /// and sparse points stand in: the sparse cloud is the point cloud).
    pub dense_points: Option<f64>,
    /// Sparse points.
    pub sparse_points: f64,
    /// Mean reprojection error (pixels).
    pub mean_reprojection_error: f64,
}

impl Candidate {
    /// A candidate from its three numbers.
    pub fn new(
        name: &str,
        dense_points: Option<f64>,
        sparse_points: f64,
        mean_reprojection_error: f64,
    ) -> Candidate {
        Candidate {
            name: name.to_string(),
            dense_points,
            sparse_points,
            mean_reprojection_error,
        }
    }
}

/// Which number a step compares.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Criterion {
    /// Dense points, more is better, kept within τ of the most.
    DensePoints,
    /// Sparse points standing in for dense points (no candidate has a dense cloud).
    SparsePointsAsCloud,
    /// Sparse points, more is better, kept within τ of the most.
    SparsePoints,
    /// Mean reprojection error, the lowest wins.
    ReprojectionError,
}

impl Criterion {
    /// A label for tables.
    pub fn label(self) -> &'static str {
        match self {
            Criterion::DensePoints => "dense points",
            Criterion::SparsePointsAsCloud => "sparse points (no dense clouds)",
            Criterion::SparsePoints => "sparse points",
            Criterion::ReprojectionError => "reprojection error",
        }
    }
}

/// One step of the cascade: the candidates it looked at, their values, the bound, and who
/// stayed.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Step {
    /// The number compared.
    pub criterion: Criterion,
    /// The best value among the candidates of this step.
    pub best: f64,
    /// The bound a candidate had to meet: ≥ (1 − τ)·best, or = best for the error.
    pub bound: f64,
    /// (name, value, kept) for every candidate that entered this step, in input order.
    pub candidates: Vec<(String, f64, bool)>,
}

/// The outcome of [`select`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Selection {
    /// The chosen candidate.
    pub winner: String,
    /// The tolerance τ used.
    pub tolerance: f64,
    /// The steps taken (one to three).
    pub steps: Vec<Step>,
}

/// Applies the selection rule with tolerance `tolerance` (the paper's is 0.05). Ties on the
/// reprojection error go to the candidate given first. Fails on no candidates, a value that is
/// not finite or negative, a tolerance outside [0, 1), or dense points for some candidates but
/// not others.
pub fn select(candidates: &[Candidate], tolerance: f64) -> Result<Selection> {
    if !(0.0..1.0).contains(&tolerance) {
        return Err(Error::input("tolerance", tolerance, "must be in [0, 1)"));
    }
    if candidates.is_empty() {
        return Err(Error::input("candidates", 0, "at least one is needed"));
    }
    for c in candidates {
        for (what, v) in [
            ("dense points", c.dense_points.unwrap_or(0.0)),
            ("sparse points", c.sparse_points),
            ("reprojection error", c.mean_reprojection_error),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::input(
                    format!("{} {what}", c.name),
                    v,
                    "must be finite and ≥ 0",
                ));
            }
        }
    }
    let with_dense = candidates
        .iter()
        .filter(|c| c.dense_points.is_some())
        .count();
    let cloud = match with_dense {
        0 => Criterion::SparsePointsAsCloud,
        n if n == candidates.len() => Criterion::DensePoints,
        _ => {
            return Err(Error::input(
                "candidates",
                format!("{with_dense} of {} with dense points", candidates.len()),
                "either every candidate has a dense cloud or none has",
            ))
        }
    };
    let value = |c: &Candidate, criterion: Criterion| match criterion {
        Criterion::DensePoints => c.dense_points.unwrap_or(0.0),
        Criterion::SparsePointsAsCloud | Criterion::SparsePoints => c.sparse_points,
        Criterion::ReprojectionError => c.mean_reprojection_error,
    };
    let mut alive: Vec<&Candidate> = candidates.iter().collect();
    let mut steps = Vec::new();
    for criterion in [cloud, Criterion::SparsePoints, Criterion::ReprojectionError] {
        if alive.len() == 1 {
            break;
        }
        let values: Vec<f64> = alive.iter().map(|c| value(c, criterion)).collect();
        let (best, bound, kept): (f64, f64, Vec<bool>) =
            if criterion == Criterion::ReprojectionError {
                let best = values.iter().copied().fold(f64::INFINITY, f64::min);
                // The first candidate at the minimum wins.
                let first = values.iter().position(|&v| v == best).unwrap_or(0);
                (best, best, (0..values.len()).map(|i| i == first).collect())
            } else {
                let best = values.iter().copied().fold(0.0, f64::max);
                let bound = (1.0 - tolerance) * best;
                (best, bound, values.iter().map(|&v| v >= bound).collect())
            };
        steps.push(Step {
            criterion,
            best,
            bound,
            candidates: alive
                .iter()
                .zip(&values)
                .zip(&kept)
                .map(|((c, &v), &k)| (c.name.clone(), v, k))
                .collect(),
        });
        alive = alive
            .into_iter()
            .zip(kept)
            .filter_map(|(c, k)| k.then_some(c))
            .collect();
    }
    // Each step keeps at least the candidate holding its best value, so one is left.
    let winner = alive.first().map(|c| c.name.clone()).unwrap_or_default();
    Ok(Selection {
        winner,
        tolerance,
        steps,
    })
}

/// The reasoning of a [`Selection`] as a plain-text table, one block per step.
pub fn render_selection(s: &Selection) -> String {
    let mut out = String::new();
    for (i, step) in s.steps.iter().enumerate() {
        let rule = if step.criterion == Criterion::ReprojectionError {
            format!("lowest = {:.4}", step.best)
        } else {
            format!(
                "best {:.1}, keep ≥ {:.1} (within {} %)",
                step.best,
                step.bound,
                s.tolerance * 100.0
            )
        };
        out += &format!("step {}: {} — {rule}\n", i + 1, step.criterion.label());
        for (name, value, kept) in &step.candidates {
            out += &format!(
                "  {} {name:<24} {value:>14.4}\n",
                if *kept { "✓" } else { "✗" }
            );
        }
    }
    out += &format!("selected: {}\n", s.winner);
    out
}
