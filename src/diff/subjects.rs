//! Subjects added, removed, changed (status, split, reconstruction, points, shard objects) or
//! identical — identical ones decided from metadata alone, their shards never read.

use std::collections::{BTreeMap, BTreeSet};
use std::ops::Range;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::patches::{self, Compared, PatchMatch};
use super::points::{self, Matched, PointMatch};
use super::DiffOptions;
use crate::error::Result;
use crate::format::{CameraRow, ObjectId, PairRow, PointRow, SubjectRow, SubjectStatus};
use crate::load::Dataset;
use crate::progress::Progress;

/// A subject as one version has it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SubjectSide {
    /// Subject id.
    pub id: String,
    /// `ok` or `failed`.
    pub status: String,
    /// Why it failed.
    pub reason: Option<String>,
    /// `train`, `test` or `holdout`.
    pub split: String,
    /// Registered images.
    pub images: u32,
    /// Labels (3D points).
    pub points: u32,
    /// Patches.
    pub patches: u64,
    /// Shard objects.
    pub shards: u64,
}

/// A subject in both versions that differs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubjectChange {
    /// Subject id.
    pub id: String,
    /// In A.
    pub a: SubjectSide,
    /// In B.
    pub b: SubjectSide,
    /// What differs, of `status`, `reason`, `split`, `cameras`, `points`, `shards`.
    pub changes: Vec<String>,
    /// B's points − A's.
    pub delta_points: i64,
    /// B's patches − A's.
    pub delta_patches: i64,
    /// Point persistence (both ok).
    pub points: Option<PointMatch>,
    /// Patches of persisted points (both ok).
    pub patches: Option<PatchMatch>,
}

/// The subjects section.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SubjectsDiff {
    /// Only in B.
    pub added: Vec<SubjectSide>,
    /// Only in A.
    pub removed: Vec<SubjectSide>,
    /// In both, different.
    pub changed: Vec<SubjectChange>,
    /// In both, the same rows, points, cameras and shard objects (not read).
    pub identical: Vec<String>,
}

/// One version's tables, grouped by subject.
pub(super) struct Side<'a> {
    pub ds: &'a Dataset,
    pub points: Vec<PointRow>,
    pub cameras: Vec<CameraRow>,
    point_rows: BTreeMap<String, Range<usize>>,
    camera_rows: BTreeMap<String, Range<usize>>,
    shard_rows: BTreeMap<String, Range<usize>>,
}

impl<'a> Side<'a> {
    fn read(ds: &'a Dataset) -> Result<Self> {
        let points = ds.points()?;
        let cameras = ds.cameras()?;
        let point_rows = runs(points.iter().map(|p| p.subject.as_str()));
        let camera_rows = runs(cameras.iter().map(|c| c.subject.as_str()));
        let shard_rows = runs(ds.manifest().shards.iter().map(|s| s.subject.as_str()));
        Ok(Side {
            ds,
            points,
            cameras,
            point_rows,
            camera_rows,
            shard_rows,
        })
    }

    /// The subject's rows of the points table (sorted by label, hence by point id).
    pub fn points_of(&self, id: &str) -> &[PointRow] {
        self.point_rows
            .get(id)
            .map_or(&[], |r| &self.points[r.clone()])
    }

    /// The subject's rows of the cameras table.
    pub fn cameras_of(&self, id: &str) -> &[CameraRow] {
        self.camera_rows
            .get(id)
            .map_or(&[], |r| &self.cameras[r.clone()])
    }

    /// The subject's shards (manifest indices).
    pub fn shards_of(&self, id: &str) -> Range<usize> {
        self.shard_rows.get(id).cloned().unwrap_or(0..0)
    }

    fn shard_ids(&self, id: &str) -> Vec<ObjectId> {
        let shards = &self.ds.manifest().shards;
        self.shards_of(id).map(|s| shards[s].id).collect()
    }

    fn row(&self, id: &str) -> Option<&SubjectRow> {
        self.ds.subjects().iter().find(|r| r.id == id)
    }
}

/// The row ranges of each value of a sequence in which equal values are consecutive (SPEC.md
/// §4: the points, cameras and shards of a subject are). A value seen again later keeps its
/// first run; the open checks rule that out for a valid version.
fn runs<'s>(keys: impl Iterator<Item = &'s str>) -> BTreeMap<String, Range<usize>> {
    let mut out: BTreeMap<String, Range<usize>> = BTreeMap::new();
    let mut current: Option<(&str, usize)> = None;
    let mut n = 0;
    for (i, k) in keys.enumerate() {
        n = i + 1;
        match current {
            Some((c, _)) if c == k => {}
            Some((c, start)) => {
                out.entry(c.to_string()).or_insert(start..i);
                current = Some((k, i));
            }
            None => current = Some((k, i)),
        }
    }
    if let Some((c, start)) = current {
        out.entry(c.to_string()).or_insert(start..n);
    }
    out
}

/// Both versions' tables, and A's verification pairs.
pub(super) struct Tables<'a> {
    pub a: Side<'a>,
    pub b: Side<'a>,
    pub pairs_a: Vec<PairRow>,
}

impl<'a> Tables<'a> {
    pub fn read(a: &'a Dataset, b: &'a Dataset) -> Result<Self> {
        let ((sa, sb), pairs_a) = rayon::join(
            || rayon::join(|| Side::read(a), || Side::read(b)),
            || a.pairs(),
        );
        Ok(Tables {
            a: sa?,
            b: sb?,
            pairs_a: pairs_a?,
        })
    }
}

fn side(t: &Side<'_>, row: &SubjectRow) -> SubjectSide {
    SubjectSide {
        id: row.id.clone(),
        status: match row.status {
            SubjectStatus::Ok => "ok",
            SubjectStatus::Failed => "failed",
        }
        .into(),
        reason: row.reason.clone(),
        split: row.split.as_str().into(),
        images: row.n_images,
        points: row.n_points,
        patches: row.n_patches,
        shards: t.shards_of(&row.id).len() as u64,
    }
}

/// Points rows equal but for the dataset-wide label (which shifts when an earlier subject
/// gains or loses points).
fn same_points(a: &[PointRow], b: &[PointRow]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| {
            (
                x.point_id,
                x.xyz,
                x.normal,
                x.rgb,
                x.n_views,
                x.anchor_dist_px,
            ) == (
                y.point_id,
                y.xyz,
                y.normal,
                y.rgb,
                y.n_views,
                y.anchor_dist_px,
            )
        })
}

fn changes(t: &Tables<'_>, ra: &SubjectRow, rb: &SubjectRow) -> Vec<String> {
    let id = ra.id.as_str();
    let mut c = Vec::new();
    if ra.status != rb.status {
        c.push("status");
    }
    if ra.reason != rb.reason {
        c.push("reason");
    }
    if ra.split != rb.split {
        c.push("split");
    }
    if t.a.cameras_of(id) != t.b.cameras_of(id) {
        c.push("cameras");
    }
    if !same_points(t.a.points_of(id), t.b.points_of(id)) {
        c.push("points");
    }
    if t.a.shard_ids(id) != t.b.shard_ids(id) {
        c.push("shards");
    }
    c.into_iter().map(String::from).collect()
}

/// A changed subject's points and patches, with the raw values the totals pool.
pub(super) struct Detail {
    pub matched: Option<Matched>,
    pub compared: Option<Compared>,
}

/// Classifies every subject, matching the points and patches of the changed ones (in
/// parallel); returns the section and the details of the changed subjects in id order.
pub(super) fn compare(
    a: &Dataset,
    b: &Dataset,
    t: &Tables<'_>,
    options: &DiffOptions,
    progress: &dyn Progress,
) -> Result<(SubjectsDiff, Vec<Detail>)> {
    let ids: BTreeSet<&str> = a
        .subjects()
        .iter()
        .chain(b.subjects())
        .map(|r| r.id.as_str())
        .collect();
    let mut out = SubjectsDiff::default();
    let mut changed: Vec<(&SubjectRow, &SubjectRow, Vec<String>)> = Vec::new();
    for id in ids {
        match (t.a.row(id), t.b.row(id)) {
            (Some(ra), None) => out.removed.push(side(&t.a, ra)),
            (None, Some(rb)) => out.added.push(side(&t.b, rb)),
            (Some(ra), Some(rb)) => {
                let c = changes(t, ra, rb);
                if c.is_empty() && ra == rb {
                    out.identical.push(id.to_string());
                } else {
                    changed.push((ra, rb, c));
                }
            }
            (None, None) => {}
        }
    }
    let pair_patches = patches::pair_patches(&t.pairs_a);
    progress.stage("diff changed subjects", changed.len() as u64);
    let results: Vec<Result<(SubjectChange, Detail)>> = changed
        .par_iter()
        .map(|(ra, rb, c)| {
            let r = change(t, ra, rb, c.clone(), options, &pair_patches);
            progress.advance(1);
            r
        })
        .collect();
    let mut details = Vec::with_capacity(results.len());
    for r in results {
        let (change, detail) = r?;
        out.changed.push(change);
        details.push(detail);
    }
    Ok((out, details))
}

fn change(
    t: &Tables<'_>,
    ra: &SubjectRow,
    rb: &SubjectRow,
    changes: Vec<String>,
    options: &DiffOptions,
    pair_patches: &[u32],
) -> Result<(SubjectChange, Detail)> {
    let id = ra.id.as_str();
    let both_ok = ra.status == SubjectStatus::Ok && rb.status == SubjectStatus::Ok;
    let matched = both_ok.then(|| points::match_subject(t, id, options.tolerance));
    let compared = match &matched {
        Some(m) => Some(patches::compare_subject(
            t,
            id,
            m,
            options.pixels,
            pair_patches,
        )?),
        None => None,
    };
    let delta = |x: u64, y: u64| {
        (i128::from(y) - i128::from(x)).clamp(i64::MIN.into(), i64::MAX.into()) as i64
    };
    let change = SubjectChange {
        id: id.to_string(),
        a: side(&t.a, ra),
        b: side(&t.b, rb),
        changes,
        delta_points: delta(ra.n_points.into(), rb.n_points.into()),
        delta_patches: delta(ra.n_patches, rb.n_patches),
        points: matched.as_ref().map(Matched::report),
        patches: compared.as_ref().map(|c| c.report(options.pixels)),
    };
    Ok((change, Detail { matched, compared }))
}

#[cfg(test)]
mod tests {
    use super::runs;

    #[test]
    fn runs_of_consecutive_keys() {
        let r = runs(["a", "a", "b", "c", "c", "c"].into_iter());
        assert_eq!(r["a"], 0..2);
        assert_eq!(r["b"], 2..3);
        assert_eq!(r["c"], 3..6);
        assert!(runs(std::iter::empty()).is_empty());
    }
}
