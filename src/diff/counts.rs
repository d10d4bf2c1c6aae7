//! The paper's Table 2 side by side (from the manifests' stats), and the same counts per split
//! (from the subjects tables).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::format::{Split, SubjectRow, SubjectStatus};
use crate::load::Dataset;

/// One count in A and B.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CountRow {
    /// What is counted (`subjects_ok`, `dense_points`, `patches_train`, …).
    pub metric: String,
    /// In A.
    pub a: u64,
    /// In B.
    pub b: u64,
    /// B − A.
    pub delta: i64,
    /// (B − A) / A; `None` when A is 0.
    pub relative: Option<f64>,
}

impl CountRow {
    fn new(metric: &str, a: u64, b: u64) -> Self {
        CountRow {
            metric: metric.into(),
            a,
            b,
            delta: i128::from(b)
                .saturating_sub(i128::from(a))
                .clamp(i64::MIN.into(), i64::MAX.into()) as i64,
            relative: (a > 0).then(|| (b as f64 - a as f64) / a as f64),
        }
    }
}

/// Table 2 and the per-split counts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    /// The manifest stats: `subjects_ok`, `subjects_failed`, `dense_points`, `patches_total`,
    /// `patches_train`, `patches_test`, `patches_holdout`.
    pub table2: Vec<CountRow>,
    /// Per split (`train`, `test`, `holdout`): `subjects_ok`, `subjects_failed`, `images`,
    /// `points`, `patches`.
    pub splits: BTreeMap<String, Vec<CountRow>>,
}

pub(super) fn counts(a: &Dataset, b: &Dataset) -> Counts {
    let (sa, sb) = (&a.manifest().stats, &b.manifest().stats);
    let table2 = vec![
        CountRow::new("subjects_ok", sa.subjects_ok, sb.subjects_ok),
        CountRow::new("subjects_failed", sa.subjects_failed, sb.subjects_failed),
        CountRow::new("dense_points", sa.dense_points, sb.dense_points),
        CountRow::new("patches_total", sa.patches_total, sb.patches_total),
        CountRow::new("patches_train", sa.patches_train, sb.patches_train),
        CountRow::new("patches_test", sa.patches_test, sb.patches_test),
        CountRow::new("patches_holdout", sa.patches_holdout, sb.patches_holdout),
    ];
    let splits = [Split::Train, Split::Test, Split::Holdout]
        .into_iter()
        .map(|s| {
            let (x, y) = (split_counts(a.subjects(), s), split_counts(b.subjects(), s));
            let rows = NAMES
                .iter()
                .zip(x.iter().zip(&y))
                .map(|(name, (&va, &vb))| CountRow::new(name, va, vb))
                .collect();
            (s.as_str().to_string(), rows)
        })
        .collect();
    Counts { table2, splits }
}

const NAMES: [&str; 5] = [
    "subjects_ok",
    "subjects_failed",
    "images",
    "points",
    "patches",
];

fn split_counts(rows: &[SubjectRow], split: Split) -> [u64; 5] {
    let mut c = [0u64; 5];
    for r in rows.iter().filter(|r| r.split == split) {
        let ok = r.status == SubjectStatus::Ok;
        c[0] += u64::from(ok);
        c[1] += u64::from(!ok);
        // Counts of u32/u64 columns over at most u32::MAX patches: no overflow in u64.
        c[2] += u64::from(r.n_images);
        c[3] += u64::from(r.n_points);
        c[4] = c[4].saturating_add(r.n_patches);
    }
    c
}
