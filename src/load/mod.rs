//! Reading a version: [`Dataset`] opens a manifest and its metadata tables (never pixels),
//! builds the label → patches index, and memory-maps shards on first use.

pub mod gather;
mod shards;
mod to_f32;
mod verify;
mod view;

use std::fs::File;
use std::ops::Range;
use std::sync::OnceLock;

use bytes::Bytes;

pub use gather::Normalize;
pub use verify::verify_store;
pub use view::View;

use crate::error::{Error, Result};
use crate::format::manifest::{Manifest, ObjectRef};
use crate::format::shard::{decode_shard, ShardColumns, ShardPlace};
use crate::format::tables::{decode_table, TableData};
use crate::format::{
    CameraRow, ObjectKind, PairRow, PatchMeta, PointRow, Split, SubjectRow, SubjectStatus,
    TableKind, VersionId, PATCH_BYTES,
};
use crate::store::Store;

/// How to open a dataset: `OpenOptions::default().verify_shards(true).residency(…)`.
#[derive(Clone, Copy, Debug, Default)]
#[non_exhaustive]
pub struct OpenOptions {
    /// Hash every shard in full when it is first used (default: size, footer and row checks
    /// only; `porepatch verify` re-hashes the whole store).
    pub verify_shards: bool,
    /// Where shard bytes live while the dataset is open.
    pub residency: Residency,
}

impl OpenOptions {
    /// Hash every shard in full on first use.
    pub fn verify_shards(mut self, verify: bool) -> Self {
        self.verify_shards = verify;
        self
    }

    /// Memory-map shards (the default) or read them into memory.
    pub fn residency(mut self, residency: Residency) -> Self {
        self.residency = residency;
        self
    }
}

/// Where an open dataset keeps shard bytes.
///
/// A memory map is zero-copy and pages in only what is read, but it shares the file with the
/// file system: if another program truncates or rewrites a mapped shard file, a read of the
/// lost pages kills the process with `SIGBUS`, and a rewrite changes the bytes under a `&[u8]`
/// that was checked when the shard was mapped. Objects are immutable under SPEC.md §2.4 (this
/// crate never modifies an object file in place), so this only happens when something outside
/// the format edits the store: a sync tool, a network file system, a user. Choose
/// [`Residency::Memory`] (with [`OpenOptions::verify_shards`]) when that can happen: each shard
/// is read once into memory on first use and checked there, so later changes to the file can
/// no longer reach the data handed out.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[non_exhaustive]
pub enum Residency {
    /// Memory-map each shard file (zero-copy; see the type's docs for the contract).
    #[default]
    Mmap,
    /// Read each shard into memory on first use (costs its size in RAM; immune to changes of
    /// the file afterwards, and with `verify_shards` the hash is checked on the bytes served).
    Memory,
}

/// One open version. `Send + Sync`: loader threads share one `Dataset`.
pub struct Dataset {
    store: Store,
    id: VersionId,
    manifest: Manifest,
    subjects: Vec<SubjectRow>,
    /// Cumulative rows: shard `s` holds patches `shard_starts[s] .. shard_starts[s + 1]`.
    shard_starts: Vec<u64>,
    /// Lazily mapped shards.
    shards: Vec<OnceLock<ShardColumns>>,
    /// CSR: label `l` owns the patches `label_offsets[l] .. label_offsets[l + 1]`.
    label_offsets: Vec<u32>,
    /// Number of patches.
    len: usize,
    /// Patch range of each subject (in `subjects` order; empty for failed subjects).
    subject_patches: Vec<Range<u32>>,
    options: OpenOptions,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset")
            .field("id", &self.id)
            .field("label", &self.manifest.label)
            .field("patches", &self.len())
            .finish()
    }
}

/// Reads one of the tables every version has (SPEC.md §5.3).
fn required_table(store: &Store, manifest: &Manifest, kind: TableKind) -> Result<TableData> {
    table(store, manifest, kind)?.ok_or_else(|| Error::InvalidManifest {
        id: format!("{} (dataset {:?})", manifest.label, manifest.dataset),
        reason: format!("tables.{} is missing", kind.name()),
    })
}

/// Reads table `kind`; `Ok(None)` when the version has no such (optional) table.
fn table(store: &Store, manifest: &Manifest, kind: TableKind) -> Result<Option<TableData>> {
    let Some(t) = manifest.tables.get(kind) else {
        return Ok(None);
    };
    let bytes = store.get(
        &t.id,
        t.kind,
        Some(t.raw_size),
        crate::store::MAX_TABLE_BYTES,
    )?;
    let data = decode_table(&t.id.to_hex(), kind, &bytes, Some(t.rows))?;
    // decode_table checked the rows against the manifest; kept as a guard of that contract.
    if data.rows() as u64 != t.rows {
        return Err(Error::table(
            t.id.to_hex(),
            t.kind.to_string(),
            format!("{} rows, manifest declares {}", data.rows(), t.rows),
        ));
    }
    Ok(Some(data))
}

impl Dataset {
    /// Opens the version a ref (or full version id) names.
    pub fn open(store: &Store, name_or_id: &str) -> Result<Self> {
        Self::open_with(store, name_or_id, OpenOptions::default())
    }

    /// Opens with options.
    pub fn open_with(store: &Store, name_or_id: &str, options: OpenOptions) -> Result<Self> {
        let id = store.resolve(name_or_id)?;
        let manifest = store.manifest(&id)?;
        if let (Some(cache), Some(largest)) = (
            store.cache(),
            manifest.shards.iter().max_by_key(|s| s.raw_size),
        ) {
            // A cache that cannot hold one shard could never serve this version.
            cache.check_fits(
                largest.raw_size,
                &format!("the largest shard of {id} ({})", largest.id),
            )?;
        }
        let subjects = required_table(store, &manifest, TableKind::Subjects)?.subjects()?;
        let points = required_table(store, &manifest, TableKind::Points)?;
        let labels = points.u32s("label")?;
        let n_views = points.u32s("n_views")?;
        let points_ref = &manifest.tables.points;
        let bad_points = |reason: String| {
            Error::table(points_ref.id.to_hex(), points_ref.kind.to_string(), reason)
        };
        let mut label_offsets = Vec::with_capacity(labels.len() + 1);
        label_offsets.push(0u32);
        let mut total = 0u64;
        for (row, (&label, &n)) in labels.iter().zip(n_views).enumerate() {
            if label as usize != row {
                return Err(bad_points(format!(
                    "row {row} has label {label}: labels must equal row numbers"
                )));
            }
            if n == 0 {
                return Err(bad_points(format!("label {label} has n_views = 0")));
            }
            total += u64::from(n);
            if total > u64::from(u32::MAX) {
                return Err(bad_points("more than 2^32-1 patches".into()));
            }
            label_offsets.push(total as u32);
        }
        let mut shard_starts = Vec::with_capacity(manifest.shards.len() + 1);
        shard_starts.push(0u64);
        for (i, s) in manifest.shards.iter().enumerate() {
            let start = *shard_starts.last().unwrap_or(&0);
            // The manifest was validated (labels continue, Σ labels = points rows), but a
            // bad index here must be an error, not a panic.
            let (l0, l1) = (
                s.first_label as usize,
                s.first_label.saturating_add(s.labels) as usize,
            );
            let (Some(&o0), Some(&o1)) = (label_offsets.get(l0), label_offsets.get(l1)) else {
                return Err(bad_points(format!(
                    "manifest shards[{i}] holds labels {l0}..{l1}, the points table has {} labels",
                    label_offsets.len() - 1
                )));
            };
            let expect = u64::from(o1) - u64::from(o0);
            if expect != s.rows || u64::from(o0) != start {
                return Err(bad_points(format!(
                    "n_views of labels {l0}..{l1} sum to {expect} from patch {o0}, manifest shards[{i}] holds {} rows from patch {start}",
                    s.rows
                )));
            }
            shard_starts.push(start + s.rows);
        }
        let subject_patches = subject_ranges(&manifest, &subjects)?;
        let shards = (0..manifest.shards.len())
            .map(|_| OnceLock::new())
            .collect();
        Ok(Dataset {
            store: store.clone(),
            id,
            manifest,
            subjects,
            shard_starts,
            shards,
            label_offsets,
            len: total as usize,
            subject_patches,
            options,
        })
    }

    /// The version id.
    pub fn id(&self) -> VersionId {
        self.id
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The subjects table.
    pub fn subjects(&self) -> &[SubjectRow] {
        &self.subjects
    }

    /// Number of patches.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when the version has no patches.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of labels (3D points).
    pub fn num_labels(&self) -> usize {
        self.label_offsets.len() - 1
    }

    /// Heap bytes held by the index: 4 bytes per label (CSR), about 600 bytes per shard and a
    /// range per subject; nothing per patch.
    pub fn index_bytes(&self) -> usize {
        self.label_offsets.capacity() * 4
            + self.shard_starts.capacity() * 8
            + self.shards.capacity() * std::mem::size_of::<OnceLock<ShardColumns>>()
            + self.subject_patches.capacity() * std::mem::size_of::<Range<u32>>()
    }

    fn check_index(&self, index: usize) -> Result<()> {
        if index < self.len() {
            Ok(())
        } else {
            Err(Error::IndexOutOfRange {
                index: index as u64,
                len: self.len() as u64,
            })
        }
    }

    /// The shard holding patch `index` (checked) and the row within it.
    fn locate(&self, index: usize) -> Result<(&ShardColumns, usize)> {
        self.check_index(index)?;
        let i = index as u64;
        // shard_starts is sorted; the shard is the last start ≤ i.
        let s = self.shard_starts.partition_point(|&start| start <= i) - 1;
        let shard = self.shard(s)?;
        Ok((shard, (i - self.shard_starts[s]) as usize))
    }

    /// Maps shard `s` on first use: size and Arrow footer checked, rows checked against the index.
    fn shard(&self, s: usize) -> Result<&ShardColumns> {
        if let Some(columns) = self.shards[s].get() {
            return Ok(columns);
        }
        let mapped = self.map_shard(s)?;
        // A racing thread may have mapped it first; either copy is equivalent.
        let _ = self.shards[s].set(mapped);
        Ok(self.shards[s]
            .get()
            .expect("set above or by a racing thread"))
    }

    fn map_shard(&self, s: usize) -> Result<ShardColumns> {
        self.map_shard_with(s, false)
    }

    /// Maps shard `s`; `populate` pre-faults the whole mapping (a reader about to read all of it).
    pub(crate) fn map_shard_with(&self, s: usize, populate: bool) -> Result<ShardColumns> {
        let r = &self.manifest.shards[s];
        let obj = ObjectRef {
            id: r.id,
            kind: ObjectKind::Shard,
            raw_size: r.raw_size,
        };
        let (buffer, path) = match self.options.residency {
            Residency::Mmap => {
                let file = self.store.raw_file(&obj, self.options.verify_shards)?;
                let path = file.path().to_path_buf();
                (map_file(file, r.raw_size, &r.id, populate)?, path)
            }
            Residency::Memory => {
                // Hash the bytes served, not the file: it may change after it is read.
                let file = self.store.raw_file(&obj, false)?;
                let path = file.path().to_path_buf();
                let buffer = read_file(&path, r.raw_size, &r.id)?;
                if self.options.verify_shards {
                    let actual = crate::format::ObjectId::of(&buffer);
                    if actual != r.id {
                        return Err(Error::HashMismatch {
                            id: r.id.to_hex(),
                            kind: "shard".into(),
                            actual: actual.to_hex(),
                        });
                    }
                }
                (buffer, path)
            }
        };
        let place = ShardPlace::of(r, self.manifest.label_layout());
        let columns = decode_shard(&r.id.to_hex(), buffer, place).map_err(|e| match e {
            Error::InvalidShard { id, reason, .. } => Error::InvalidShard {
                id,
                path: Some(path.clone()),
                reason,
            },
            other => other,
        })?;
        // Rows must agree with the CSR built from the points table.
        let base = self.shard_starts[s] as usize;
        for row in 0..columns.len() {
            let label = columns.label(row) as usize;
            let g = (base + row) as u32;
            if g < self.label_offsets[label] || g >= self.label_offsets[label + 1] {
                return Err(Error::InvalidShard {
                    id: r.id.to_hex(),
                    path: Some(path.clone()),
                    reason: format!("row {row} has label {label}, but the points table places patch {g} outside that label"),
                });
            }
        }
        Ok(columns)
    }

    /// The pixels of patch `index`, borrowed from the memory map (no copy).
    #[inline]
    pub fn patch(&self, index: usize) -> Result<&[u8; PATCH_BYTES]> {
        let (shard, row) = self.locate(index)?;
        Ok(shard.pixels_of(row))
    }

    /// The metadata of patch `index`.
    pub fn meta(&self, index: usize) -> Result<PatchMeta> {
        let (shard, row) = self.locate(index)?;
        Ok(shard.meta_of(row))
    }

    /// The label of patch `index` (from the index; maps nothing).
    pub fn label_of(&self, index: usize) -> Result<u32> {
        self.check_index(index)?;
        let i = index as u32;
        Ok((self.label_offsets.partition_point(|&o| o <= i) - 1) as u32)
    }

    /// The labels of the patches `range`, in order: one pass over the label index, O(len +
    /// labels spanned) rather than a search per patch.
    pub fn labels_in(&self, range: Range<usize>) -> Result<Vec<u32>> {
        if range.start > range.end || range.end > self.len() {
            return Err(Error::IndexOutOfRange {
                index: range.end as u64,
                len: self.len() as u64,
            });
        }
        if range.is_empty() {
            return Ok(Vec::new());
        }
        let mut label = self.label_of(range.start)? as usize;
        let mut out = Vec::with_capacity(range.len());
        for i in range {
            // Terminates inside the table: its last offset is len() > i.
            while self.label_offsets[label + 1] as usize <= i {
                label += 1;
            }
            out.push(label as u32);
        }
        Ok(out)
    }

    /// The patches of `label`: one contiguous index range (SPEC.md §1), in image id order.
    pub fn patches_of(&self, label: u32) -> Result<Range<u32>> {
        let l = label as usize;
        if l >= self.num_labels() {
            return Err(Error::IndexOutOfRange {
                index: u64::from(label),
                len: self.num_labels() as u64,
            });
        }
        Ok(self.label_offsets[l]..self.label_offsets[l + 1])
    }

    /// The pixel bytes of shard `s` in row order (for sequential scans).
    pub fn shard_pixels(&self, s: usize) -> Result<&[u8]> {
        if s >= self.shards.len() {
            return Err(Error::IndexOutOfRange {
                index: s as u64,
                len: self.shards.len() as u64,
            });
        }
        Ok(self.shard(s)?.pixel_data())
    }

    /// Number of shards.
    pub fn num_shards(&self) -> usize {
        self.shards.len()
    }

    /// All patches as a view.
    pub fn all(&self) -> View<'_> {
        let everything = 0..self.len() as u32;
        View::new(self, std::iter::once(everything).collect())
    }

    /// The patches of the subjects in `split`.
    pub fn split(&self, split: Split) -> View<'_> {
        let ranges = self
            .subjects
            .iter()
            .zip(&self.subject_patches)
            .filter(|(s, r)| s.split == split && !r.is_empty())
            .map(|(_, r)| r.clone())
            .collect();
        View::new(self, ranges)
    }

    /// The training split.
    pub fn train(&self) -> View<'_> {
        self.split(Split::Train)
    }

    /// The test split.
    pub fn test(&self) -> View<'_> {
        self.split(Split::Test)
    }

    /// The patches of one subject, if it exists.
    pub fn subject(&self, id: &str) -> Option<View<'_>> {
        let i = self.subjects.iter().position(|s| s.id == id)?;
        Some(View::new(self, vec![self.subject_patches[i].clone()]))
    }

    /// Table `kind`'s object as stored (Parquet, SPEC.md §4), hash-verified: for readers such
    /// as pyarrow. `None` when the version has no such (optional) table.
    pub fn table_bytes(&self, kind: TableKind) -> Result<Option<Vec<u8>>> {
        let Some(t) = self.manifest.tables.get(kind) else {
            return Ok(None);
        };
        let bytes = self.store.get(
            &t.id,
            t.kind,
            Some(t.raw_size),
            crate::store::MAX_TABLE_BYTES,
        )?;
        Ok(Some(bytes))
    }

    fn read_table(&self, kind: TableKind) -> Result<TableData> {
        required_table(&self.store, &self.manifest, kind)
    }

    /// The points table (one row per label).
    pub fn points(&self) -> Result<Vec<PointRow>> {
        self.read_table(TableKind::Points)?.points()
    }

    /// The cameras table.
    pub fn cameras(&self) -> Result<Vec<CameraRow>> {
        self.read_table(TableKind::Cameras)?.cameras()
    }

    /// The verification pairs, checked against the dataset size.
    pub fn pairs(&self) -> Result<Vec<PairRow>> {
        let pairs = self.read_table(TableKind::Pairs)?.pairs()?;
        self.check_pairs(TableKind::Pairs, pairs)
    }

    /// The mined hard verification pairs (`table:pairs_hard`, format 2.1), checked against the
    /// dataset size; `None` when the version has none.
    pub fn pairs_hard(&self) -> Result<Option<Vec<PairRow>>> {
        match table(&self.store, &self.manifest, TableKind::PairsHard)? {
            None => Ok(None),
            Some(data) => Ok(Some(self.check_pairs(TableKind::PairsHard, data.pairs()?)?)),
        }
    }

    /// Checks both indices of every pair are in range and `is_match` equals label equality
    /// (SPEC.md §4.4), and the rows of `table:pairs_hard` are canonical (§4.5), naming the
    /// table, row and values when not.
    fn check_pairs(&self, kind: TableKind, pairs: Vec<PairRow>) -> Result<Vec<PairRow>> {
        // The table was just read through the manifest, so it is present there.
        let id = self
            .manifest
            .tables
            .get(kind)
            .map(|t| t.id.to_hex())
            .unwrap_or_default();
        let canonical = kind == TableKind::PairsHard;
        for (row, p) in pairs.iter().enumerate() {
            let ordered = p.patch_a < p.patch_b
                && (row == 0
                    || (pairs[row - 1].patch_a, pairs[row - 1].patch_b) < (p.patch_a, p.patch_b));
            if canonical && !ordered {
                return Err(Error::table(
                    id,
                    ObjectKind::Table(kind).to_string(),
                    format!(
                        "row {row}: ({}, {}) breaks the table's canonical rows (patch_a < patch_b, sorted by (patch_a, patch_b), unique; SPEC.md §4.5)",
                        p.patch_a, p.patch_b
                    ),
                ));
            }
            let worst = p.patch_a.max(p.patch_b) as usize;
            if worst >= self.len() {
                return Err(Error::table(
                    id,
                    ObjectKind::Table(kind).to_string(),
                    format!(
                        "row {row}: patch {worst} out of range (the version has {} patches)",
                        self.len()
                    ),
                ));
            }
            let same = self.label_of(p.patch_a as usize)? == self.label_of(p.patch_b as usize)?;
            if same != p.is_match {
                return Err(Error::table(
                    id,
                    ObjectKind::Table(kind).to_string(),
                    format!(
                        "row {row}: is_match = {} but patches {} and {} {} the same label",
                        p.is_match,
                        p.patch_a,
                        p.patch_b,
                        if same { "have" } else { "do not have" }
                    ),
                ));
            }
        }
        Ok(pairs)
    }
}

/// Memory-maps a shard file of `raw_size` bytes.
/// A mapped object file and what keeps it valid: for a cache entry, the pin that stops
/// eviction, held for as long as any `Bytes` slice of the mapping lives.
struct MappedObject {
    map: memmap2::Mmap,
    _object: crate::store::LocalObject,
}

impl AsRef<[u8]> for MappedObject {
    fn as_ref(&self) -> &[u8] {
        &self.map
    }
}

fn map_file(
    object: crate::store::LocalObject,
    raw_size: u64,
    id: &VersionId,
    populate: bool,
) -> Result<Bytes> {
    let path = object.path();
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut options = memmap2::MmapOptions::new();
    if populate {
        // Fault every page in now (one call) rather than one fault per patch read later.
        options.populate();
    }
    // SAFETY: objects are immutable once published (written to a temp file, then renamed),
    // and this crate never writes to an object path again except to replace a damaged file by
    // rename, which leaves this mapping's inode untouched. A third party truncating or
    // rewriting the file breaks the contract documented on `Residency` (SPEC.md §6), which
    // offers `Residency::Memory` for stores that others may modify.
    let mmap = unsafe { options.map(&file) }.map_err(|e| Error::io(path, e))?;
    if mmap.len() as u64 != raw_size {
        return Err(Error::SizeMismatch {
            id: id.to_hex(),
            kind: "shard".into(),
            expected: raw_size,
            actual: mmap.len() as u64,
        });
    }
    Ok(Bytes::from_owner(MappedObject {
        map: mmap,
        _object: object,
    }))
}

/// Reads a shard file of `raw_size` bytes into memory.
fn read_file(path: &std::path::Path, raw_size: u64, id: &VersionId) -> Result<Bytes> {
    use std::io::Read;
    let len = usize::try_from(raw_size).map_err(|_| Error::LimitExceeded {
        what: format!("shard {id} raw_size"),
        value: raw_size,
        limit: usize::MAX as u64,
    })?;
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    // The size is the manifest's, checked against the file when it was mapped or verified.
    let mut buffer = vec![0u8; len];
    file.read_exact(&mut buffer)
        .map_err(|e| Error::io(path, e))?;
    let mut probe = [0u8; 1];
    if file.read(&mut probe).map_err(|e| Error::io(path, e))? != 0 {
        return Err(Error::SizeMismatch {
            id: id.to_hex(),
            kind: "shard".into(),
            expected: raw_size,
            actual: raw_size + 1,
        });
    }
    Ok(buffer.into())
}

/// Patch ranges per subject, checked against the subjects table.
fn subject_ranges(manifest: &Manifest, subjects: &[SubjectRow]) -> Result<Vec<Range<u32>>> {
    let t = &manifest.tables.subjects;
    let bad = |reason: String| Error::table(t.id.to_hex(), t.kind.to_string(), reason);
    let mut out = Vec::with_capacity(subjects.len());
    let mut shard = 0usize;
    let mut start = 0u64;
    for (i, row) in subjects.iter().enumerate() {
        if i > 0 && subjects[i - 1].id >= row.id {
            return Err(bad(format!(
                "row {i}: subject {:?} out of order (rows are sorted by id, unique)",
                row.id
            )));
        }
        let mut rows = 0u64;
        while shard < manifest.shards.len() && manifest.shards[shard].subject == row.id {
            rows += manifest.shards[shard].rows;
            shard += 1;
        }
        if rows != row.n_patches || (row.status == SubjectStatus::Failed && rows != 0) {
            return Err(bad(format!(
                "subject {:?} ({:?}) declares {} patches, its shards hold {rows}",
                row.id, row.status, row.n_patches
            )));
        }
        if row.reason.is_some() != (row.status == SubjectStatus::Failed) {
            return Err(bad(format!(
                "row {i}: subject {:?} has status {:?} and reason {:?}: reason is non-null exactly for failed subjects (SPEC.md §4.1)",
                row.id, row.status, row.reason
            )));
        }
        out.push(start as u32..(start + rows) as u32);
        start += rows;
    }
    if shard != manifest.shards.len() {
        return Err(bad(format!(
            "manifest shard {shard} names subject {:?}, not in the subjects table",
            manifest.shards[shard].subject
        )));
    }
    check_stats_against_subjects(manifest, subjects).map_err(bad)?;
    Ok(out)
}

/// `stats` (the manifest's Table 2) against the subjects table: subject counts by status and
/// patch counts by split (SPEC.md §5.4).
fn check_stats_against_subjects(
    manifest: &Manifest,
    subjects: &[SubjectRow],
) -> std::result::Result<(), String> {
    let st = &manifest.stats;
    let ok = subjects
        .iter()
        .filter(|s| s.status == SubjectStatus::Ok)
        .count() as u64;
    let failed = subjects.len() as u64 - ok;
    if (ok, failed) != (st.subjects_ok, st.subjects_failed) {
        return Err(format!(
            "{ok} ok and {failed} failed subjects, manifest stats.subjects_ok = {}, subjects_failed = {}",
            st.subjects_ok, st.subjects_failed
        ));
    }
    for (split, declared, member) in [
        (Split::Train, st.patches_train, "patches_train"),
        (Split::Test, st.patches_test, "patches_test"),
        (Split::Holdout, st.patches_holdout, "patches_holdout"),
    ] {
        // Each n_patches was checked against the shards, whose total fits in u32.
        let sum: u64 = subjects
            .iter()
            .filter(|s| s.split == split)
            .map(|s| s.n_patches)
            .sum();
        if sum != declared {
            return Err(format!(
                "the {} subjects hold {sum} patches, manifest stats.{member} = {declared}",
                split.as_str()
            ));
        }
    }
    Ok(())
}
