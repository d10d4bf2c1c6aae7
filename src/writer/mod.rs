//! Writing a version: stage subjects as they come, then commit shards, tables and the manifest.
//!
//! Output depends only on the set of subjects and the commit options, never on the order
//! subjects were added or the number of threads: subjects are ordered by id, points by id,
//! patches by (label, image_id) with input order breaking ties.
//!
//! Two ways in: [`VersionWriter`] stages whole subjects and writes everything at commit (the
//! converters); [`write_subject`] writes one subject's shards at once and returns its
//! [`SubjectPart`], and [`assemble_version`] commits a set of parts from metadata alone (the
//! builder, whose per-subject units may run in different processes).

mod assemble;
pub mod pairs;
mod subject;

pub use assemble::assemble_version;
pub use subject::{write_subject, ShardPart, SubjectPart};

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::PathBuf;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::format::manifest::{LabelLayout, Provenance};
use crate::format::{CameraRow, PairRow, PatchMeta, Split, VersionId, PATCH_BYTES};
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
    layout: LabelLayout,
}

impl<'s> VersionWriter<'s> {
    /// Starts a version in `store` (shards with dataset-wide labels, format 2; see
    /// [`VersionWriter::with_label_layout`]).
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
            layout: LabelLayout::Dataset,
        })
    }

    /// Sets the shard size cap (pixel bytes per shard; a subject over it is split at label
    /// boundaries).
    pub fn with_shard_bytes(mut self, bytes: u64) -> Self {
        self.shard_bytes = bytes.max(PATCH_BYTES as u64);
        self
    }

    /// Sets how shards store labels: [`LabelLayout::Local`] writes format 2.2 with required
    /// feature `local-labels` (the builder's layout).
    pub fn with_label_layout(mut self, layout: LabelLayout) -> Self {
        self.layout = layout;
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
        let c = subject::Canonical::new(subject)?;
        let path = self.stage_dir.join(format!("{}.pixels", c.id));
        let file = crate::store::create_file(&path)?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        for &i in &c.order {
            w.write_all(&c.pixels[i * PATCH_BYTES..(i + 1) * PATCH_BYTES])
                .map_err(|e| Error::io(&path, e))?;
        }
        w.flush().map_err(|e| Error::io(&path, e))?;
        self.subjects.insert(
            c.id,
            StagedSubject {
                split: c.split,
                failure: None,
                cameras: c.cameras,
                points: c.points,
                meta: c.meta,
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
        // Dataset-wide label bases in subject-id order (used by the dataset layout only).
        let mut bases = Vec::with_capacity(self.subjects.len());
        let mut label_base = 0u64;
        let mut patch_total = 0u64;
        for s in self.subjects.values() {
            bases.push(label_base.min(u64::from(u32::MAX)) as u32);
            label_base += s.points.len() as u64;
            patch_total += s.meta.len() as u64;
        }
        if label_base > u64::from(u32::MAX) || patch_total > u64::from(u32::MAX) {
            return Err(Error::input(
                "version size",
                format!("{patch_total} patches, {label_base} labels"),
                "format 2 indexes patches and labels with u32",
            ));
        }
        progress.stage("write shards", patch_total);
        let staged: Vec<(&String, &StagedSubject)> = self.subjects.iter().collect();
        let parts: Vec<SubjectPart> = staged
            .par_iter()
            .zip(bases)
            .map(|((id, s), base)| self.write_staged(id, s, base, progress))
            .collect::<Result<_>>()?;
        assemble_version(self.store, parts, self.layout, options)
    }

    /// Writes the shards of one staged subject and returns its part.
    fn write_staged(
        &self,
        id: &str,
        s: &StagedSubject,
        label_base: u32,
        progress: &dyn Progress,
    ) -> Result<SubjectPart> {
        let Some(path) = &s.pixels else {
            return Ok(SubjectPart::failed(
                id,
                s.split,
                s.failure.as_deref().unwrap_or_default(),
            ));
        };
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let fetch = |rows: std::ops::Range<usize>| {
            let mut pixels = vec![0u8; rows.len() * PATCH_BYTES];
            file.read_exact_at(&mut pixels, (rows.start * PATCH_BYTES) as u64)
                .map_err(|e| Error::io(path, e))?;
            Ok(pixels)
        };
        let shards = subject::write_shards(
            self.store,
            &s.meta,
            self.shard_bytes,
            self.layout,
            label_base,
            &fetch,
            progress,
        )?;
        Ok(SubjectPart::ok(
            id.to_string(),
            s.split,
            s.cameras.clone(),
            s.points.clone(),
            &s.meta,
            shards,
        ))
    }
}

impl Drop for VersionWriter<'_> {
    fn drop(&mut self) {
        // Staged pixels are temp data; a killed process leaves them for gc instead.
        let _ = fs::remove_dir_all(&self.stage_dir);
    }
}
