//! Reconstruction metrics over many subjects, as the paper's Tables 4 and 6 lay them out: one
//! row per subject and an "All Subjects" row that is the unweighted mean of each column over the
//! subjects (a mean of per-subject means for track length and reprojection error, not pooled;
//! `shared/reference/dmce-loop.md` §1.3).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::build::subjects::SubjectSpec;
use crate::colmap::{recon_metrics, MetricsInputs, ReconMetrics};
use crate::error::{Error, Result};

/// One row of a metrics table: a subject's metrics, or a mean over subjects. Counts are `f64`
/// so that a mean row has the same shape; columns a source lacks are `None` (the paper reports
/// neither observations nor inlier pairs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsRow {
    /// Registered images.
    pub registered_images: f64,
    /// Sparse points.
    pub sparse_points: f64,
    /// Observations.
    #[serde(default)]
    pub observations: Option<f64>,
    /// Mean track length.
    pub mean_track_length: f64,
    /// Observations per registered image.
    #[serde(default)]
    pub observations_per_image: Option<f64>,
    /// Mean reprojection error (pixels).
    pub mean_reprojection_error: f64,
    /// Dense points.
    #[serde(default)]
    pub dense_points: Option<f64>,
    /// Verified image pairs with inliers.
    #[serde(default)]
    pub inlier_pairs: Option<f64>,
    /// Inlier matches.
    #[serde(default)]
    pub inlier_matches: Option<f64>,
}

impl From<&ReconMetrics> for MetricsRow {
    fn from(m: &ReconMetrics) -> MetricsRow {
        let s = &m.sparse;
        MetricsRow {
            registered_images: s.registered_images as f64,
            sparse_points: s.sparse_points as f64,
            observations: Some(s.observations as f64),
            mean_track_length: s.mean_track_length,
            observations_per_image: Some(s.observations_per_image),
            mean_reprojection_error: s.mean_reprojection_error,
            dense_points: m.dense_points.map(|d| d as f64),
            inlier_pairs: m.database.map(|d| d.inlier_pairs as f64),
            inlier_matches: m.database.map(|d| d.inlier_matches as f64),
        }
    }
}

/// A subject's row.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubjectRow {
    /// Subject id.
    pub subject: String,
    /// Its metrics.
    #[serde(flatten)]
    pub metrics: MetricsRow,
}

/// A table over subjects (`porepatch recon-metrics --subjects FILE --json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsTable {
    /// One row per subject, in the order of the subject list.
    pub subjects: Vec<SubjectRow>,
    /// The unweighted mean over the subjects ("All Subjects").
    pub all: MetricsRow,
}

/// The unweighted mean of each column; an optional column is present only when every row has
/// it. `None` for no rows.
pub fn mean_row<'a>(rows: impl IntoIterator<Item = &'a MetricsRow>) -> Option<MetricsRow> {
    let rows: Vec<&MetricsRow> = rows.into_iter().collect();
    if rows.is_empty() {
        return None;
    }
    let n = rows.len() as f64;
    let mean = |f: fn(&MetricsRow) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / n;
    let mean_opt = |f: fn(&MetricsRow) -> Option<f64>| {
        rows.iter()
            .map(|r| f(r))
            .sum::<Option<f64>>()
            .map(|s| s / n)
    };
    Some(MetricsRow {
        registered_images: mean(|r| r.registered_images),
        sparse_points: mean(|r| r.sparse_points),
        observations: mean_opt(|r| r.observations),
        mean_track_length: mean(|r| r.mean_track_length),
        observations_per_image: mean_opt(|r| r.observations_per_image),
        mean_reprojection_error: mean(|r| r.mean_reprojection_error),
        dense_points: mean_opt(|r| r.dense_points),
        inlier_pairs: mean_opt(|r| r.inlier_pairs),
        inlier_matches: mean_opt(|r| r.inlier_matches),
    })
}

/// Measures every subject's workspace (its `database.db` when present) and averages.
pub fn metrics_table(subjects: &[SubjectSpec]) -> Result<MetricsTable> {
    let rows = subjects
        .iter()
        .map(|s| {
            let m = recon_metrics(&s.workspace, &MetricsInputs::default())?;
            Ok(SubjectRow {
                subject: s.id.clone(),
                metrics: MetricsRow::from(&m),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let all = mean_row(rows.iter().map(|r| &r.metrics))
        .ok_or_else(|| Error::input("subjects", 0, "the subject list is empty"))?;
    Ok(MetricsTable {
        subjects: rows,
        all,
    })
}

/// What a `recon-metrics --json` file holds: one reconstruction's metrics or a table.
#[derive(Clone, Debug, PartialEq)]
pub enum MetricsFile {
    /// `recon-metrics WS --json`.
    Single(MetricsRow),
    /// `recon-metrics --subjects FILE --json`.
    Table(MetricsTable),
}

impl MetricsFile {
    /// The row a selection compares: the metrics, or the table's "All Subjects" row.
    pub fn overall(&self) -> &MetricsRow {
        match self {
            MetricsFile::Single(r) => r,
            MetricsFile::Table(t) => &t.all,
        }
    }
}

/// Reads a `recon-metrics --json` file of either kind.
pub fn read_metrics_file(path: &Path) -> Result<MetricsFile> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let value: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| Error::parse(path, "JSON", e.to_string()))?;
    let parsed = if value.get("all").is_some() {
        serde_json::from_value::<MetricsTable>(value).map(MetricsFile::Table)
    } else if value.get("sparse_points").is_some() && value.get("model").is_some() {
        serde_json::from_value::<ReconMetrics>(value)
            .map(|m| MetricsFile::Single(MetricsRow::from(&m)))
    } else {
        serde_json::from_value::<MetricsRow>(value).map(MetricsFile::Single)
    };
    parsed.map_err(|e| {
        Error::parse(
            path,
            "metrics",
            format!("not recon-metrics JSON (a metrics object or a table with \"all\"): {e}"),
        )
    })
}

/// The table as text, the paper's column order plus the ETH columns it omits.
pub fn render_table(t: &MetricsTable) -> String {
    let mut out = format!(
        "{:<14} {:>5} {:>10} {:>10} {:>7} {:>9} {:>8} {:>11} {:>8} {:>11}\n",
        "subject",
        "reg",
        "sparse",
        "obs",
        "track",
        "obs/img",
        "reproj",
        "dense",
        "pairs",
        "inliers"
    );
    let opt = |v: Option<f64>, digits: usize| {
        v.map(|v| format!("{v:.digits$}"))
            .unwrap_or_else(|| "-".into())
    };
    let mut line = |name: &str, r: &MetricsRow, digits: usize| {
        out += &format!(
            "{name:<14} {:>5.d$} {:>10.d$} {:>10} {:>7.3} {:>9} {:>8.3} {:>11} {:>8} {:>11}\n",
            r.registered_images,
            r.sparse_points,
            opt(r.observations, digits),
            r.mean_track_length,
            opt(r.observations_per_image, 1),
            r.mean_reprojection_error,
            opt(r.dense_points, digits),
            opt(r.inlier_pairs, digits),
            opt(r.inlier_matches, digits),
            d = digits
        );
    };
    for s in &t.subjects {
        line(&s.subject, &s.metrics, 0);
    }
    line("All Subjects", &t.all, 1);
    out
}
