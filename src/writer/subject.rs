//! One subject's share of a version: its canonical order and its shards.
//!
//! A subject is put in canonical order (cameras by image id, points by point id — the position
//! is the subject-local label —, patches by (label, image id) with input order breaking ties),
//! then its shards are written. Under [`LabelLayout::Local`] a shard's bytes depend on the
//! subject alone, so they can be written before anything is known about the other subjects
//! (the units of a distributed build do exactly this); the result, a [`SubjectPart`], is all the
//! version's assembly needs besides them.

use std::collections::BTreeSet;
use std::ops::Range;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::format::manifest::LabelLayout;
use crate::format::shard::{shard_size, write_shard};
use crate::format::{CameraRow, ObjectId, ObjectKind, PatchMeta, PointRow, Split, PATCH_BYTES};
use crate::progress::Progress;
use crate::store::Store;

use super::{PointInput, SubjectInput};

/// One shard of a subject, labels counted from the subject's first label.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ShardPart {
    /// Object id.
    pub id: ObjectId,
    /// Raw size in bytes.
    pub raw_size: u64,
    /// Rows (patches).
    pub rows: u64,
    /// Subject-local labels the shard holds.
    pub labels: Range<u32>,
}

/// Everything about a subject that the version's tables and manifest need: no pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct SubjectPart {
    /// Subject id.
    pub id: String,
    /// Split.
    pub split: Split,
    /// `Some(reason)` for a failed subject (then every list below is empty).
    pub failure: Option<String>,
    /// Registered images, sorted by image id, `subject` = `id`.
    pub cameras: Vec<CameraRow>,
    /// Points sorted by point id: the position is the subject-local label.
    pub points: Vec<PointInput>,
    /// Patches per subject-local label (`n_views`).
    pub n_views: Vec<u32>,
    /// The image id of every patch, in the subject's patch order.
    pub patch_images: Vec<u32>,
    /// The subject's shards, in label order.
    pub shards: Vec<ShardPart>,
}

impl SubjectPart {
    /// A failed subject.
    pub fn failed(id: &str, split: Split, reason: &str) -> SubjectPart {
        SubjectPart {
            id: id.to_string(),
            split,
            failure: Some(reason.to_string()),
            cameras: Vec::new(),
            points: Vec::new(),
            n_views: Vec::new(),
            patch_images: Vec::new(),
            shards: Vec::new(),
        }
    }

    /// An ok subject from its canonical rows: `meta` in patch order with subject-local labels.
    pub(crate) fn ok(
        id: String,
        split: Split,
        cameras: Vec<CameraRow>,
        points: Vec<PointInput>,
        meta: &[PatchMeta],
        shards: Vec<ShardPart>,
    ) -> SubjectPart {
        SubjectPart {
            n_views: n_views(meta, points.len()),
            patch_images: meta.iter().map(|m| m.image_id).collect(),
            id,
            split,
            failure: None,
            cameras,
            points,
            shards,
        }
    }

    /// The subject's `table:points` rows, its labels counted from `first_label`.
    pub fn point_rows(&self, first_label: u32) -> Vec<PointRow> {
        self.points
            .iter()
            .zip(&self.n_views)
            .zip(first_label..)
            .map(|((p, &n_views), label)| PointRow {
                subject: self.id.clone(),
                point_id: p.point_id,
                label,
                xyz: p.xyz,
                normal: p.normal,
                rgb: p.rgb,
                n_views,
                anchor_dist_px: p.anchor_dist_px,
            })
            .collect()
    }

    /// Patches of the subject.
    pub fn n_patches(&self) -> u64 {
        self.patch_images.len() as u64
    }

    /// Checks the part is consistent (it may have been read from a file another process wrote):
    /// a valid id; a failed subject has nothing else; an ok one has points, every label at
    /// least one patch, `Σ n_views` patches, and shards that cover its labels in order, each
    /// with the rows of its labels and the size of a shard of that many rows.
    pub fn check(&self) -> std::result::Result<(), String> {
        crate::format::check_subject_id(&self.id).map_err(|e| e.to_string())?;
        if self.failure.is_some() {
            let empty = self.cameras.is_empty()
                && self.points.is_empty()
                && self.n_views.is_empty()
                && self.patch_images.is_empty()
                && self.shards.is_empty();
            return if empty {
                Ok(())
            } else {
                Err("a failed subject holds no cameras, points, patches or shards".into())
            };
        }
        if self.points.is_empty() {
            return Err("an ok subject has at least one point".into());
        }
        if self.n_views.len() != self.points.len() {
            return Err(format!(
                "{} n_views for {} points",
                self.n_views.len(),
                self.points.len()
            ));
        }
        if self.n_views.contains(&0) {
            return Err("every point has at least one patch".into());
        }
        if self
            .points
            .windows(2)
            .any(|w| w[0].point_id >= w[1].point_id)
        {
            return Err("points must be sorted by point_id, ids unique".into());
        }
        if self
            .cameras
            .windows(2)
            .any(|w| w[0].image_id >= w[1].image_id)
        {
            return Err("cameras must be sorted by image_id, ids unique".into());
        }
        if let Some(c) = self.cameras.iter().find(|c| c.subject != self.id) {
            return Err(format!(
                "camera {} names subject {:?}",
                c.image_id, c.subject
            ));
        }
        let patches: u64 = self.n_views.iter().map(|&v| u64::from(v)).sum();
        if patches != self.n_patches() {
            return Err(format!(
                "Σ n_views = {patches}, but {} patch image ids",
                self.n_patches()
            ));
        }
        self.check_patch_images()?;
        self.check_shards()
    }

    /// Within each label the image ids ascend (the canonical patch order), and every one is a
    /// camera of the subject when it has cameras.
    fn check_patch_images(&self) -> std::result::Result<(), String> {
        let mut start = 0usize;
        for (label, &views) in self.n_views.iter().enumerate() {
            let end = start + views as usize;
            let ids = &self.patch_images[start..end];
            if ids.windows(2).any(|w| w[0] > w[1]) {
                return Err(format!(
                    "label {label}: patch image ids not in ascending order"
                ));
            }
            let known = |id: &u32| {
                self.cameras
                    .binary_search_by_key(id, |c| c.image_id)
                    .is_ok()
            };
            if let Some(id) = ids.iter().find(|id| !self.cameras.is_empty() && !known(id)) {
                return Err(format!(
                    "label {label}: patch image id {id} is not a camera"
                ));
            }
            start = end;
        }
        Ok(())
    }

    fn check_shards(&self) -> std::result::Result<(), String> {
        let mut next_label = 0u32;
        let mut rows_total = 0u64;
        for (i, s) in self.shards.iter().enumerate() {
            if s.labels.start != next_label || s.labels.end <= s.labels.start {
                return Err(format!(
                    "shards[{i}] holds labels {:?}: must continue from {next_label} and hold at least one",
                    s.labels
                ));
            }
            let views = self
                .n_views
                .get(s.labels.start as usize..s.labels.end as usize)
                .ok_or_else(|| format!("shards[{i}] labels {:?} beyond the points", s.labels))?;
            let rows: u64 = views.iter().map(|&v| u64::from(v)).sum();
            if rows != s.rows || shard_size(rows) != Some(s.raw_size) {
                return Err(format!(
                    "shards[{i}]: {} rows of {} bytes, its labels have {rows} patches",
                    s.rows, s.raw_size
                ));
            }
            next_label = s.labels.end;
            rows_total += rows;
        }
        if next_label as usize != self.points.len() || rows_total != self.n_patches() {
            return Err(format!(
                "shards cover {next_label} of {} labels",
                self.points.len()
            ));
        }
        Ok(())
    }
}

/// A subject in canonical order: patch `meta[k]` (subject-local label) shows the pixels of input
/// patch `order[k]`.
pub(crate) struct Canonical {
    pub(crate) id: String,
    pub(crate) split: Split,
    pub(crate) cameras: Vec<CameraRow>,
    pub(crate) points: Vec<PointInput>,
    pub(crate) meta: Vec<PatchMeta>,
    pub(crate) order: Vec<usize>,
    pub(crate) pixels: Vec<u8>,
}

impl Canonical {
    /// Validates a subject and orders it canonically (SPEC.md §3.2, §4.2, §4.3).
    pub(crate) fn new(subject: SubjectInput) -> Result<Canonical> {
        crate::format::check_subject_id(&subject.id)?;
        let SubjectInput {
            id,
            split,
            mut cameras,
            mut points,
            patches,
            pixels,
        } = subject;
        let what = |field: &str| format!("subject {id}: {field}");
        if pixels.len() != patches.len() * PATCH_BYTES {
            return Err(Error::input(
                what("pixels"),
                format!("{} bytes for {} patches", pixels.len(), patches.len()),
                format!("must be {PATCH_BYTES} bytes per patch"),
            ));
        }
        if points.is_empty() {
            return Err(Error::input(
                what("points"),
                0,
                "an ok subject has at least one point (use add_failed otherwise)",
            ));
        }
        sort_unique(&mut cameras, |c| u64::from(c.image_id))
            .map_err(|dup| Error::input(what("cameras.image_id"), dup, "duplicate image id"))?;
        for c in &mut cameras {
            c.subject = id.clone();
        }
        sort_unique(&mut points, |p| p.point_id)
            .map_err(|dup| Error::input(what("points.point_id"), dup, "duplicate point id"))?;
        if let Some(p) = points.iter().find(|p| {
            !p.xyz.iter().all(|v| v.is_finite())
                || !p.normal.iter().all(|v| v.is_finite())
                || !p.anchor_dist_px.is_finite()
        }) {
            return Err(Error::input(
                what("point"),
                p.point_id,
                "coordinates, normal and anchor distance must be finite",
            ));
        }
        let image_ids: BTreeSet<u32> = cameras.iter().map(|c| c.image_id).collect();
        let mut keyed = Vec::with_capacity(patches.len());
        for (i, p) in patches.iter().enumerate() {
            let label = points
                .binary_search_by_key(&p.point_id, |q| q.point_id)
                .map_err(|_| {
                    Error::input(
                        what(&format!("patches[{i}].point_id")),
                        p.point_id,
                        "not among the subject's points",
                    )
                })?;
            if !cameras.is_empty() && !image_ids.contains(&p.image_id) {
                return Err(Error::input(
                    what(&format!("patches[{i}].image_id")),
                    p.image_id,
                    "not among the subject's cameras",
                ));
            }
            if !p.x.is_finite() || !p.y.is_finite() {
                return Err(Error::input(
                    what(&format!("patches[{i}]")),
                    format!("({}, {})", p.x, p.y),
                    "patch centre must be finite",
                ));
            }
            keyed.push((label as u32, p.image_id, i));
        }
        // Stable order: (label, image_id), then input order.
        keyed.sort_unstable();
        let mut seen = vec![false; points.len()];
        for &(label, _, _) in &keyed {
            seen[label as usize] = true;
        }
        if let Some(l) = seen.iter().position(|s| !s) {
            return Err(Error::input(
                what("points"),
                points[l].point_id,
                "point has no patch",
            ));
        }
        let meta = keyed
            .iter()
            .map(|&(label, image_id, i)| PatchMeta {
                label,
                point_id: patches[i].point_id,
                image_id,
                x: patches[i].x,
                y: patches[i].y,
            })
            .collect();
        Ok(Canonical {
            id,
            split: split.unwrap_or(Split::Train),
            cameras,
            points,
            meta,
            order: keyed.iter().map(|k| k.2).collect(),
            pixels,
        })
    }

    /// The pixels of canonical patches `rows`, in order.
    pub(crate) fn pixels_of(&self, rows: Range<usize>) -> Vec<u8> {
        let mut out = Vec::with_capacity(rows.len() * PATCH_BYTES);
        for &i in &self.order[rows] {
            out.extend_from_slice(&self.pixels[i * PATCH_BYTES..(i + 1) * PATCH_BYTES]);
        }
        out
    }

    /// Writes the subject's shards under [`LabelLayout::Local`] and returns its part.
    pub(crate) fn write(self, store: &Store, shard_bytes: u64) -> Result<SubjectPart> {
        let fetch = |rows: Range<usize>| Ok(self.pixels_of(rows));
        let shards = write_shards(
            store,
            &self.meta,
            shard_bytes,
            LabelLayout::Local,
            0,
            &fetch,
            &crate::progress::NoProgress,
        )?;
        Ok(SubjectPart::ok(
            self.id,
            self.split,
            self.cameras,
            self.points,
            &self.meta,
            shards,
        ))
    }
}

/// Validates `subject`, writes its shards (labels local, SPEC.md §3.1) and returns its part:
/// the per-subject step of a build, which needs nothing from any other subject.
pub fn write_subject(
    store: &Store,
    subject: SubjectInput,
    shard_bytes: u64,
) -> Result<SubjectPart> {
    Canonical::new(subject)?.write(store, shard_bytes.max(PATCH_BYTES as u64))
}

/// Patches per label of canonical `meta` (labels `0 .. labels`).
fn n_views(meta: &[PatchMeta], labels: usize) -> Vec<u32> {
    let mut views = vec![0u32; labels];
    for m in meta {
        views[m.label as usize] += 1;
    }
    views
}

/// Writes the shards of one subject's canonical `meta` (subject-local labels), in parallel:
/// split at label boundaries under `shard_bytes`, labels stored relative to each shard
/// ([`LabelLayout::Local`]) or offset by `label_base` ([`LabelLayout::Dataset`]); `fetch`
/// gives the pixels of a row range.
pub(crate) fn write_shards(
    store: &Store,
    meta: &[PatchMeta],
    shard_bytes: u64,
    layout: LabelLayout,
    label_base: u32,
    fetch: &(dyn Fn(Range<usize>) -> Result<Vec<u8>> + Sync),
    progress: &dyn Progress,
) -> Result<Vec<ShardPart>> {
    split_at_labels(meta, shard_bytes)
        .into_par_iter()
        .map(|(rows, labels)| {
            let offset = match layout {
                LabelLayout::Local => labels.start.wrapping_neg(),
                LabelLayout::Dataset => label_base,
            };
            let stored: Vec<PatchMeta> = meta[rows.clone()]
                .iter()
                .map(|m| PatchMeta {
                    label: m.label.wrapping_add(offset),
                    ..*m
                })
                .collect();
            let mut pixels = Some(fetch(rows.clone())?);
            let obj = store.put_with(ObjectKind::Shard, &mut |w| {
                let path = std::path::Path::new(crate::store::OBJECT_STREAM);
                write_shard(&stored, pixels.take().unwrap_or_default(), w, path)
            })?;
            progress.advance(rows.len() as u64);
            Ok(ShardPart {
                id: obj.id,
                raw_size: obj.raw_size,
                rows: rows.len() as u64,
                labels,
            })
        })
        .collect()
}

/// Sorts `items` by `key` and returns the first duplicated key as an error.
fn sort_unique<T>(items: &mut [T], key: impl Fn(&T) -> u64) -> std::result::Result<(), u64> {
    items.sort_by_key(&key);
    match items.windows(2).find(|w| key(&w[0]) == key(&w[1])) {
        Some(w) => Err(key(&w[0])),
        None => Ok(()),
    }
}

/// Splits a subject's rows into shards of at most `cap` pixel bytes, never splitting a label.
/// Returns (row range, subject-local label range) per shard.
fn split_at_labels(meta: &[PatchMeta], cap: u64) -> Vec<(Range<usize>, Range<u32>)> {
    let max_rows = ((cap / PATCH_BYTES as u64).max(1)) as usize;
    let mut out = Vec::new();
    let mut start = 0usize;
    while start < meta.len() {
        let mut end = start;
        // Grow by whole labels while the shard stays under the cap (always take one label).
        while end < meta.len() {
            let label = meta[end].label;
            let label_end = end + meta[end..].iter().take_while(|m| m.label == label).count();
            if end > start && label_end - start > max_rows {
                break;
            }
            end = label_end;
        }
        out.push((start..end, meta[start].label..meta[end - 1].label + 1));
        start = end;
    }
    out
}
