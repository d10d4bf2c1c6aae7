//! Selection over recon-metrics files: the overall choice on each candidate's "All Subjects"
//! row, and — when every candidate has a table over the same subjects — the choice per subject
//! (the paper's "(BEST)" labels of Table 6).

use std::collections::{BTreeMap, BTreeSet};

use serde::Serialize;

use super::select::{select, Candidate, Selection};
use super::table::{MetricsFile, MetricsRow};
use crate::error::{Error, Result};

/// The outcome of [`compare`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Comparison {
    /// The choice on the overall rows.
    pub overall: Selection,
    /// The choice per subject, in the first table's subject order (empty unless every
    /// candidate has a table).
    pub per_subject: Vec<(String, Selection)>,
    /// How many subjects each candidate won, for every candidate (input order).
    pub wins: Vec<(String, usize)>,
}

fn candidate(name: &str, r: &MetricsRow) -> Candidate {
    Candidate::new(
        name,
        r.dense_points,
        r.sparse_points,
        r.mean_reprojection_error,
    )
}

/// Selects among named candidates' metrics with tolerance `tolerance`. Tables over different
/// subject sets are refused (a per-subject comparison would be meaningless).
pub fn compare(candidates: &[(String, MetricsFile)], tolerance: f64) -> Result<Comparison> {
    let overall: Vec<Candidate> = candidates
        .iter()
        .map(|(name, f)| candidate(name, f.overall()))
        .collect();
    let overall = select(&overall, tolerance)?;
    let tables: Vec<_> = candidates
        .iter()
        .filter_map(|(name, f)| match f {
            MetricsFile::Table(t) => Some((name, t)),
            MetricsFile::Single(_) => None,
        })
        .collect();
    let mut per_subject = Vec::new();
    if !tables.is_empty() && tables.len() == candidates.len() {
        let subjects_of = |t: &super::MetricsTable| -> BTreeMap<String, MetricsRow> {
            t.subjects
                .iter()
                .map(|s| (s.subject.clone(), s.metrics.clone()))
                .collect()
        };
        let by_name: Vec<_> = tables.iter().map(|(n, t)| (*n, subjects_of(t))).collect();
        let first: BTreeSet<&String> = by_name[0].1.keys().collect();
        for (name, rows) in &by_name[1..] {
            let theirs: BTreeSet<&String> = rows.keys().collect();
            if theirs != first {
                let differ: Vec<&&String> = first.symmetric_difference(&theirs).collect();
                return Err(Error::input(
                    format!("candidate {name}"),
                    format!("subjects {differ:?}"),
                    "every table must cover the same subjects",
                ));
            }
        }
        for s in &tables[0].1.subjects {
            // Every table has exactly the first table's subjects (checked above): the index
            // cannot miss.
            let row: Vec<Candidate> = by_name
                .iter()
                .map(|(name, rows)| candidate(name, &rows[&s.subject]))
                .collect();
            per_subject.push((s.subject.clone(), select(&row, tolerance)?));
        }
    }
    let wins = candidates
        .iter()
        .map(|(name, _)| {
            let n = per_subject
                .iter()
                .filter(|(_, s)| &s.winner == name)
                .count();
            (name.clone(), n)
        })
        .collect();
    Ok(Comparison {
        overall,
        per_subject,
        wins,
    })
}
