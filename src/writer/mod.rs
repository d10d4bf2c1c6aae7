//! Writing a version: stage subjects as they come, then commit shards, tables and the manifest.
//!
//! Output depends only on the set of subjects and the commit options, never on the order
//! subjects were added or the number of threads: subjects are ordered by id, points by id,
//! patches by (label, image_id) with input order breaking ties.

pub mod pairs;

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::PathBuf;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::format::manifest::{
    created_now, Manifest, ObjectRef, PairProvenance, Provenance, ShardRef, Stats, TableRef,
    Tables, FORMAT,
};
use crate::format::shard::write_shard;
use crate::format::tables;
use crate::format::{
    CameraRow, ObjectKind, PairRow, PatchMeta, PointRow, Split, SubjectRow, SubjectStatus,
    TableKind, VersionId, PATCH_BYTES,
};
use crate::progress::Progress;
use crate::store::{temp_path, RefExpect, Store};

/// Default shard size cap (SPEC.md §3.2).
pub const DEFAULT_SHARD_BYTES: u64 = 256 << 20;

/// A 3D point of a subject, before labels are assigned.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PointInput {
    /// Id in the subject's dense reconstruction (unique within the subject).
    pub point_id: u64,
    /// World position.
    pub xyz: [f64; 3],
    /// Unit normal, zeros when unknown.
    pub normal: [f32; 3],
    /// Colour.
    pub rgb: [u8; 3],
    /// Distance from the frontal projection to the nearest frontal keypoint, pixels.
    pub anchor_dist_px: f32,
}

/// Where one patch of a subject was cut from.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PatchInput {
    /// The point it shows (must be in the subject's points).
    pub point_id: u64,
    /// The image it was cut from (must be in the subject's cameras when cameras are given).
    pub image_id: u32,
    /// Centre x, COLMAP convention.
    pub x: f32,
    /// Centre y, COLMAP convention.
    pub y: f32,
}

/// Everything about one successfully processed subject.
#[derive(Clone, Debug, Default)]
pub struct SubjectInput {
    /// Subject id: 1-64 characters of `A-Z a-z 0-9 . _ -`.
    pub id: String,
    /// Split (train by default).
    pub split: Option<Split>,
    /// Registered images; the `subject` field is overwritten with `id`.
    pub cameras: Vec<CameraRow>,
    /// Keypoint-anchored points; each must have at least one patch.
    pub points: Vec<PointInput>,
    /// Patch metadata, one per 4096 bytes of `pixels`.
    pub patches: Vec<PatchInput>,
    /// Patch pixels, 64×64 row-major u8 each, concatenated in `patches` order.
    pub pixels: Vec<u8>,
}

/// How the verification pairs of a version are made.
#[derive(Clone, Debug, PartialEq)]
pub enum PairSource {
    /// No pairs (an empty `pairs` table).
    None,
    /// `count` pairs over the test split by SPEC.md §4.4 from `seed`.
    Random {
        /// Number of pairs (half matching).
        count: usize,
        /// Generator seed.
        seed: u64,
    },
    /// Given pairs of dataset patch indices (validated against the final layout).
    Explicit(Vec<PairRow>),
}

/// What `commit` records besides the data.
#[derive(Clone, Debug)]
pub struct CommitOptions {
    /// Dataset name.
    pub dataset: String,
    /// Version label, e.g. `v1`.
    pub label: String,
    /// Parent version ids.
    pub parents: Vec<VersionId>,
    /// Provenance; `source.subjects` is filled in from the subjects added.
    pub provenance: Provenance,
    /// Verification pairs.
    pub pairs: PairSource,
    /// Creation time (RFC 3339); `None` = `SOURCE_DATE_EPOCH` or now.
    pub created: Option<String>,
}

struct StagedSubject {
    split: Split,
    failure: Option<String>,
    cameras: Vec<CameraRow>,
    points: Vec<PointInput>,
    /// Patch metadata in final order with subject-local labels.
    meta: Vec<PatchMeta>,
    /// The staged pixels, in final order.
    pixels: Option<PathBuf>,
}

/// Builds one version in a store. Holds the store's shared lock until dropped, so `gc` never
/// removes objects of a commit in progress; a writer killed at any point leaves only temp files.
pub struct VersionWriter<'s> {
    store: &'s Store,
    _lock: File,
    stage_dir: PathBuf,
    subjects: BTreeMap<String, StagedSubject>,
    shard_bytes: u64,
}

impl<'s> VersionWriter<'s> {
    /// Starts a version in `store`.
    pub fn new(store: &'s Store) -> Result<Self> {
        let lock = store.lock_shared()?;
        let stage_dir = temp_path(&store.tmp_dir(), "stage");
        fs::create_dir_all(&stage_dir).map_err(|e| Error::io(&stage_dir, e))?;
        Ok(VersionWriter {
            store,
            _lock: lock,
            stage_dir,
            subjects: BTreeMap::new(),
            shard_bytes: DEFAULT_SHARD_BYTES,
        })
    }

    /// Sets the shard size cap (pixel bytes per shard; a subject over it is split at label
    /// boundaries).
    pub fn with_shard_bytes(mut self, bytes: u64) -> Self {
        self.shard_bytes = bytes.max(PATCH_BYTES as u64);
        self
    }

    fn check_new(&self, id: &str) -> Result<()> {
        crate::format::check_subject_id(id)?;
        if self.subjects.contains_key(id) {
            return Err(Error::input("subject id", id, "added twice"));
        }
        Ok(())
    }

    /// Records a subject that produced no data, with the reason (the paper's failed subjects).
    pub fn add_failed(&mut self, id: &str, split: Split, reason: &str) -> Result<()> {
        self.check_new(id)?;
        self.subjects.insert(
            id.to_string(),
            StagedSubject {
                split,
                failure: Some(reason.to_string()),
                cameras: Vec::new(),
                points: Vec::new(),
                meta: Vec::new(),
                pixels: None,
            },
        );
        Ok(())
    }

    /// Validates a subject, orders it canonically and spools its pixels to the store's temp
    /// area, so memory holds only metadata between subjects.
    pub fn add_subject(&mut self, subject: SubjectInput) -> Result<()> {
        self.check_new(&subject.id)?;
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
        for p in &points {
            if !p.xyz.iter().all(|v| v.is_finite())
                || !p.normal.iter().all(|v| v.is_finite())
                || !p.anchor_dist_px.is_finite()
            {
                return Err(Error::input(
                    what("point"),
                    p.point_id,
                    "coordinates, normal and anchor distance must be finite",
                ));
            }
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
        keyed.sort();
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
        let path = self.stage_dir.join(format!("{id}.pixels"));
        let file = crate::store::create_file(&path)?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        let mut meta = Vec::with_capacity(keyed.len());
        for &(label, image_id, i) in &keyed {
            w.write_all(&pixels[i * PATCH_BYTES..(i + 1) * PATCH_BYTES])
                .map_err(|e| Error::io(&path, e))?;
            let p = patches[i];
            meta.push(PatchMeta {
                label,
                point_id: p.point_id,
                image_id,
                x: p.x,
                y: p.y,
            });
        }
        w.flush().map_err(|e| Error::io(&path, e))?;
        drop(pixels);
        self.subjects.insert(
            id,
            StagedSubject {
                split: split.unwrap_or(Split::Train),
                failure: None,
                cameras,
                points,
                meta,
                pixels: Some(path),
            },
        );
        Ok(())
    }

    /// Commits (see [`VersionWriter::commit`]) and points ref `name` at the new version under
    /// `expect`, still holding the store lock, so `gc` cannot remove the version in between.
    pub fn commit_to_ref(
        self,
        options: CommitOptions,
        name: &str,
        expect: RefExpect,
        progress: &dyn Progress,
    ) -> Result<VersionId> {
        let store = self.store;
        crate::store::check_ref_name(name)?;
        let lock = store.lock_shared()?;
        let id = self.commit(options, progress)?;
        store.set_ref(name, &id, expect)?;
        drop(lock);
        Ok(id)
    }

    /// Writes shards, tables and the manifest; returns the version id. Does not touch refs
    /// (see [`VersionWriter::commit_to_ref`]), so a crash here leaves every ref as it was. The
    /// new version is unreferenced once this returns: a concurrent `gc` may remove it before a
    /// later [`Store::set_ref`].
    pub fn commit(self, options: CommitOptions, progress: &dyn Progress) -> Result<VersionId> {
        let store = self.store;
        // Plan: dataset-wide label and patch offsets in subject-id order.
        struct Job<'a> {
            subject: &'a str,
            staged: &'a StagedSubject,
            label_base: u32,
            rows: std::ops::Range<usize>,
            labels: std::ops::Range<u32>,
        }
        let mut jobs = Vec::new();
        let mut label_base = 0u64;
        let mut patch_total = 0u64;
        for (id, s) in &self.subjects {
            if s.failure.is_some() {
                continue;
            }
            for (rows, labels) in split_at_labels(&s.meta, self.shard_bytes) {
                jobs.push(Job {
                    subject: id,
                    staged: s,
                    label_base: label_base as u32,
                    rows,
                    labels,
                });
            }
            label_base += s.points.len() as u64;
            patch_total += s.meta.len() as u64;
            if label_base > u64::from(u32::MAX) || patch_total > u64::from(u32::MAX) {
                return Err(Error::input(
                    "version size",
                    format!("{patch_total} patches, {label_base} labels"),
                    "format 2 indexes patches and labels with u32",
                ));
            }
        }
        progress.stage("write shards", patch_total);
        let shards: Vec<ShardRef> = jobs
            .par_iter()
            .map(|job| {
                let rows = job.rows.clone();
                let meta: Vec<PatchMeta> = job.staged.meta[rows.clone()]
                    .iter()
                    .map(|m| PatchMeta {
                        label: m.label + job.label_base,
                        ..*m
                    })
                    .collect();
                // Invariant: ok subjects always have a staged pixel file.
                let path = job.staged.pixels.as_ref().expect("ok subject has pixels");
                let file = File::open(path).map_err(|e| Error::io(path, e))?;
                let mut pixels = vec![0u8; rows.len() * PATCH_BYTES];
                file.read_exact_at(&mut pixels, (rows.start * PATCH_BYTES) as u64)
                    .map_err(|e| Error::io(path, e))?;
                let mut pixels = Some(pixels);
                let obj = store.put_with(ObjectKind::Shard, &mut |w| {
                    let path = std::path::Path::new(crate::store::OBJECT_STREAM);
                    write_shard(&meta, pixels.take().unwrap_or_default(), w, path)
                })?;
                progress.advance(rows.len() as u64);
                Ok(ShardRef {
                    id: obj.id,
                    kind: obj.kind,
                    raw_size: obj.raw_size,
                    subject: job.subject.to_string(),
                    rows: rows.len() as u64,
                    first_label: u64::from(job.label_base + job.labels.start),
                    labels: u64::from(job.labels.end - job.labels.start),
                })
            })
            .collect::<Result<_>>()?;

        let (subject_rows, camera_rows, point_rows, stats) = self.tables_and_stats();
        let pairs = self.make_pairs(&options.pairs, &subject_rows, patch_total)?;
        let put_table = |kind: TableKind, rows: usize, bytes: Vec<u8>| -> Result<TableRef> {
            let rows = rows as u64;
            let ObjectRef { id, kind, raw_size } = store.put(ObjectKind::Table(kind), &bytes)?;
            Ok(TableRef {
                id,
                kind,
                raw_size,
                rows,
            })
        };
        let tables = Tables {
            subjects: put_table(
                TableKind::Subjects,
                subject_rows.len(),
                tables::encode_subjects(&subject_rows)?,
            )?,
            cameras: put_table(
                TableKind::Cameras,
                camera_rows.len(),
                tables::encode_cameras(&camera_rows)?,
            )?,
            points: put_table(
                TableKind::Points,
                point_rows.len(),
                tables::encode_points(&point_rows)?,
            )?,
            pairs: put_table(
                TableKind::Pairs,
                pairs.len(),
                tables::encode_pairs(TableKind::Pairs, &pairs)?,
            )?,
            pairs_hard: None,
        };
        let mut provenance = options.provenance;
        provenance.source.subjects = self.subjects.keys().cloned().collect();
        let manifest = Manifest {
            format: FORMAT.to_string(),
            required_features: Vec::new(),
            dataset: options.dataset,
            label: options.label,
            parents: options.parents,
            created: match options.created {
                Some(c) => c,
                None => created_now()?,
            },
            provenance,
            tables,
            shards,
            pair_source: match &options.pairs {
                PairSource::None => PairProvenance::None,
                PairSource::Random { count, seed } => PairProvenance::Random {
                    count: *count as u64,
                    seed: seed.to_string(),
                },
                PairSource::Explicit(_) => PairProvenance::Explicit,
            },
            stats,
        };
        manifest.validate("<new manifest>")?;
        store.put_manifest(&manifest)
    }

    fn tables_and_stats(&self) -> (Vec<SubjectRow>, Vec<CameraRow>, Vec<PointRow>, Stats) {
        let mut subjects = Vec::new();
        let mut cameras = Vec::new();
        let mut points = Vec::new();
        let mut stats = Stats::default();
        for (id, s) in &self.subjects {
            let n_patches = s.meta.len() as u64;
            subjects.push(SubjectRow {
                id: id.clone(),
                status: if s.failure.is_some() {
                    SubjectStatus::Failed
                } else {
                    SubjectStatus::Ok
                },
                reason: s.failure.clone(),
                split: s.split,
                n_images: s.cameras.len() as u32,
                n_points: s.points.len() as u32,
                n_patches,
            });
            if s.failure.is_some() {
                stats.subjects_failed += 1;
                continue;
            }
            stats.subjects_ok += 1;
            cameras.extend(s.cameras.iter().cloned());
            let mut views = vec![0u32; s.points.len()];
            for m in &s.meta {
                views[m.label as usize] += 1;
            }
            for (local, p) in s.points.iter().enumerate() {
                points.push(PointRow {
                    subject: id.clone(),
                    point_id: p.point_id,
                    label: points.len() as u32,
                    xyz: p.xyz,
                    normal: p.normal,
                    rgb: p.rgb,
                    n_views: views[local],
                    anchor_dist_px: p.anchor_dist_px,
                });
            }
            stats.dense_points += s.points.len() as u64;
            stats.patches_total += n_patches;
            match s.split {
                Split::Train => stats.patches_train += n_patches,
                Split::Test => stats.patches_test += n_patches,
                Split::Holdout => stats.patches_holdout += n_patches,
            }
        }
        (subjects, cameras, points, stats)
    }

    fn make_pairs(
        &self,
        source: &PairSource,
        subjects: &[SubjectRow],
        total: u64,
    ) -> Result<Vec<PairRow>> {
        match source {
            PairSource::None => Ok(Vec::new()),
            PairSource::Explicit(pairs) => {
                for (i, p) in pairs.iter().enumerate() {
                    if u64::from(p.patch_a.max(p.patch_b)) >= total {
                        return Err(Error::input(
                            format!("pairs[{i}]"),
                            format!("({}, {})", p.patch_a, p.patch_b),
                            format!("patch index must be below {total}"),
                        ));
                    }
                }
                Ok(pairs.clone())
            }
            PairSource::Random { count, seed } => {
                // CSR of test labels in dataset order, and the image id of each test patch.
                let mut labels = Vec::new();
                let mut images = vec![u32::MAX; total as usize];
                let mut patch_base = 0u32;
                for row in subjects {
                    let staged = &self.subjects[&row.id];
                    if row.status == SubjectStatus::Ok && row.split == Split::Test {
                        let mut start = 0usize;
                        while start < staged.meta.len() {
                            let label = staged.meta[start].label;
                            let end = start
                                + staged.meta[start..]
                                    .iter()
                                    .take_while(|m| m.label == label)
                                    .count();
                            labels.push((patch_base + start as u32, (end - start) as u32));
                            start = end;
                        }
                        for (i, m) in staged.meta.iter().enumerate() {
                            images[patch_base as usize + i] = m.image_id;
                        }
                    }
                    patch_base += row.n_patches as u32;
                }
                let image_of = |p: u32| images.get(p as usize).copied().unwrap_or(u32::MAX);
                let universe = pairs::PairUniverse {
                    labels: &labels,
                    image_of: &image_of,
                };
                Ok(pairs::random_pairs(&universe, *count, *seed))
            }
        }
    }
}

impl Drop for VersionWriter<'_> {
    fn drop(&mut self) {
        // Staged pixels are temp data; a killed process leaves them for gc instead.
        let _ = fs::remove_dir_all(&self.stage_dir);
    }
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
fn split_at_labels(
    meta: &[PatchMeta],
    cap: u64,
) -> Vec<(std::ops::Range<usize>, std::ops::Range<u32>)> {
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
