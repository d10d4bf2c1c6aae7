//! Descriptor evaluation on verification pairs (SPEC.md §8): FPR at 95 % recall (FPR95) in
//! linear time, in the exact definition or DagnyT/hardnet's, ROC AUC, average precision, a
//! bootstrap confidence interval and a per-subject breakdown.
//!
//! ```
//! use porepatch::eval::{evaluate, fpr_at_recall, Compat, EvalOptions};
//!
//! let d = [0.1, 0.2, 0.3, 0.4, 0.25, 0.5];
//! let m = [true, true, true, true, false, false];
//! // d* = 4th smallest positive = 0.4: one of the two negatives (0.25) is accepted.
//! assert_eq!(fpr_at_recall(&d, &m, 0.95, Compat::Exact)?, 0.5);
//! let report = evaluate(&d, &m, None, &EvalOptions { bootstrap: 100, ..Default::default() })?;
//! assert_eq!(report.fpr95, 0.5);
//! # Ok::<(), porepatch::Error>(())
//! ```
//!
//! `evaluate_dataset` runs a [`Descriptor`](crate::describe::Descriptor) over a version's
//! pairs; [`read_distances`] reads distances computed elsewhere (CSV or `.npy`).

pub mod bootstrap;
pub mod dataset;
pub mod derive;
pub mod distances;
pub mod metrics;
pub mod mine;

use serde::Serialize;

pub use bootstrap::{bootstrap_fpr, BootstrapCi};
pub use dataset::{evaluate_dataset, l2_distances, DatasetReport, PairSet};
pub use derive::{derive_with_hard_pairs, DeriveOptions, DERIVE_BUILDER};
pub use distances::read_distances;
pub use metrics::{
    average_precision, fpr_at_recall, fpr_threshold_at_recall, recall_rank, roc_auc, Compat,
};

use crate::error::{Error, Result};

/// How to evaluate.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOptions {
    /// FPR definition (default [`Compat::Exact`]).
    pub compat: Compat,
    /// Bootstrap replicates for the 95 % interval (default 1000; 0 = no interval).
    pub bootstrap: usize,
    /// Seed of the bootstrap (default 0).
    pub seed: u64,
    /// The recall at which FPR is reported (default 0.95).
    pub recall: f64,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            compat: Compat::Exact,
            bootstrap: 1000,
            seed: 0,
            recall: 0.95,
        }
    }
}

/// Metrics of one group of pairs (one subject). A group without positives or without negatives
/// has no metrics; `note` says why.
#[derive(Clone, Debug, Serialize)]
pub struct GroupReport {
    /// Subject id.
    pub subject: String,
    /// Pairs in the group.
    pub pairs: usize,
    /// Matching pairs.
    pub positives: usize,
    /// Non-matching pairs.
    pub negatives: usize,
    /// FPR at the report's recall.
    pub fpr95: Option<f64>,
    /// ROC AUC.
    pub auc: Option<f64>,
    /// Average precision.
    pub ap: Option<f64>,
    /// Why metrics are missing.
    pub note: Option<String>,
}

/// The result of [`evaluate`].
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// Pairs evaluated.
    pub pairs: usize,
    /// Matching pairs (P).
    pub positives: usize,
    /// Non-matching pairs (N).
    pub negatives: usize,
    /// FPR definition used.
    pub compat: Compat,
    /// The recall of `fpr95` (0.95 unless changed).
    pub recall: f64,
    /// FPR at `recall` (a fraction, not a percentage).
    pub fpr95: f64,
    /// The threshold distance (d*, or the cut pair's distance in HardNet mode).
    pub threshold: f32,
    /// 95 % bootstrap interval of `fpr95` as [lo, hi]; `None` without bootstrap.
    pub ci95: Option<[f64; 2]>,
    /// Bootstrap replicates used.
    pub bootstrap: usize,
    /// Bootstrap seed.
    pub seed: u64,
    /// ROC AUC (score = −distance, ties count one half).
    pub auc: f64,
    /// Average precision (score = −distance).
    pub ap: f64,
    /// Per group (subject of `patch_a`), in group order, groups with at least one pair.
    pub per_subject: Vec<GroupReport>,
}

fn group_report(name: &str, d: &[f32], m: &[bool], options: &EvalOptions) -> Result<GroupReport> {
    let c = metrics::check(d, m)?;
    let mut g = GroupReport {
        subject: name.to_string(),
        pairs: d.len(),
        positives: c.positives,
        negatives: c.negatives,
        fpr95: None,
        auc: None,
        ap: None,
        note: None,
    };
    if c.positives == 0 || c.negatives == 0 {
        g.note = Some(if c.positives == 0 {
            "no positives".into()
        } else {
            "no negatives".into()
        });
        return Ok(g);
    }
    g.fpr95 = Some(fpr_at_recall(d, m, options.recall, options.compat)?);
    g.auc = Some(roc_auc(d, m)?);
    g.ap = Some(average_precision(d, m)?);
    Ok(g)
}

/// Evaluates pair distances: FPR at `options.recall`, its bootstrap interval, ROC AUC, AP, and,
/// when `groups` = (group of each pair, group names) is given, the same per group (pairs of a
/// group keep their input order). Errors as [`fpr_at_recall`] does, and on group indices out of
/// range.
pub fn evaluate(
    distances: &[f32],
    is_match: &[bool],
    groups: Option<(&[u32], &[String])>,
    options: &EvalOptions,
) -> Result<Report> {
    let c = metrics::check(distances, is_match)?;
    let (fpr95, threshold) =
        fpr_threshold_at_recall(distances, is_match, options.recall, options.compat)?;
    let ci = bootstrap_fpr(
        distances,
        is_match,
        options.recall,
        options.compat,
        options.bootstrap,
        options.seed,
        0.95,
    )?;
    let mut per_subject = Vec::new();
    if let Some((group, names)) = groups {
        if group.len() != distances.len() {
            return Err(Error::input(
                "groups",
                format!("{} groups for {} pairs", group.len(), distances.len()),
                "one group per pair",
            ));
        }
        let mut members: Vec<(Vec<f32>, Vec<bool>)> = vec![Default::default(); names.len()];
        for (i, &g) in group.iter().enumerate() {
            let slot = members.get_mut(g as usize).ok_or_else(|| {
                Error::input(
                    format!("groups[{i}]"),
                    g,
                    format!("must be < {} (the number of group names)", names.len()),
                )
            })?;
            slot.0.push(distances[i]);
            slot.1.push(is_match[i]);
        }
        for (name, (d, m)) in names.iter().zip(&members) {
            if !d.is_empty() {
                per_subject.push(group_report(name, d, m, options)?);
            }
        }
    }
    Ok(Report {
        pairs: distances.len(),
        positives: c.positives,
        negatives: c.negatives,
        compat: options.compat,
        recall: options.recall,
        fpr95,
        threshold,
        ci95: ci.map(|ci| [ci.lo, ci.hi]),
        bootstrap: options.bootstrap,
        seed: options.seed,
        auc: roc_auc(distances, is_match)?,
        ap: average_precision(distances, is_match)?,
        per_subject,
    })
}
