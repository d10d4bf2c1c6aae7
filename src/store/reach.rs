//! What is reachable in a store: object listing, hashing, and the walk over versions from refs
//! that `verify`, `gc` and `log` share.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use super::Store;
use crate::error::{Error, Result};
use crate::format::{Manifest, ObjectId, ObjectKind, VersionId};

/// Objects reachable from refs, with kind and declared raw size (`None` for manifests).
pub(super) type Marks = BTreeMap<ObjectId, (ObjectKind, Option<u64>)>;

/// BLAKE3 of a file's bytes (memory-mapped, multi-threaded).
pub(crate) fn hash_file(path: &Path) -> Result<ObjectId> {
    let mut hasher = blake3::Hasher::new();
    hasher
        .update_mmap_rayon(path)
        .map_err(|e| Error::io(path, e))?;
    Ok(ObjectId::from_hash(hasher.finalize()))
}

/// `(id, path)` of every well-named file under a fan-out directory, and the stray paths.
type Fanout = (Vec<(ObjectId, PathBuf)>, Vec<PathBuf>);

/// Lists every file under a two-level `ab/cdef…` directory; stray names are returned separately.
pub(super) fn list_fanout(dir: &Path) -> Result<Fanout> {
    let mut found = Vec::new();
    let mut stray = Vec::new();
    let top = match fs::read_dir(dir) {
        Ok(t) => t,
        Err(e) if super::is_not_found(&e) => return Ok((found, stray)),
        Err(e) => return Err(Error::io(dir, e)),
    };
    for prefix in top {
        let prefix = prefix.map_err(|e| Error::io(dir, e))?;
        let p = prefix.path();
        if !p.is_dir() {
            stray.push(p);
            continue;
        }
        let a = prefix.file_name().to_string_lossy().to_string();
        for entry in fs::read_dir(&p).map_err(|e| Error::io(&p, e))? {
            let entry = entry.map_err(|e| Error::io(&p, e))?;
            let b = entry.file_name().to_string_lossy().to_string();
            match ObjectId::parse(&format!("{a}{b}")) {
                Ok(id) => found.push((id, entry.path())),
                Err(_) => stray.push(entry.path()),
            }
        }
    }
    found.sort();
    Ok((found, stray))
}

impl Store {
    /// Checks a local file holding the raw bytes of `id`: present, `expected` bytes long (when
    /// known), and — with `hash` — hashing to `id`. Returns its length.
    pub(super) fn check_raw_file(
        &self,
        path: &Path,
        id: &ObjectId,
        kind: &str,
        expected: Option<u64>,
        hash: bool,
    ) -> Result<u64> {
        let len = fs::metadata(path)
            .map_err(|e| {
                if super::is_not_found(&e) {
                    Error::ObjectMissing {
                        id: id.to_hex(),
                        kind: kind.to_string(),
                        store: self.origin(),
                    }
                } else {
                    Error::io(path, e)
                }
            })?
            .len();
        if let Some(e) = expected.filter(|&e| e != len) {
            return Err(Error::SizeMismatch {
                id: id.to_hex(),
                kind: kind.to_string(),
                expected: e,
                actual: len,
            });
        }
        if hash {
            let actual = hash_file(path)?;
            if actual != *id {
                return Err(Error::HashMismatch {
                    id: id.to_hex(),
                    kind: kind.to_string(),
                    actual: actual.to_hex(),
                });
            }
        }
        Ok(len)
    }

    /// Visits every version reachable from `roots` through parents present in the store, once
    /// each, with its manifest or the error reading it gave; stops at the first error `visit`
    /// returns.
    pub(super) fn walk_versions(
        &self,
        roots: impl IntoIterator<Item = VersionId>,
        visit: &mut dyn FnMut(VersionId, Result<Manifest>) -> Result<()>,
    ) -> Result<()> {
        let mut seen = BTreeSet::new();
        let mut queue: Vec<VersionId> = roots.into_iter().collect();
        while let Some(id) = queue.pop() {
            if !seen.insert(id) {
                continue;
            }
            let manifest = self.manifest(&id);
            if let Ok(m) = &manifest {
                // A remote store that cannot answer is an error, never an absent parent.
                for parent in &m.parents {
                    if self.has(parent)? {
                        queue.push(*parent);
                    }
                }
            }
            visit(id, manifest)?;
        }
        Ok(())
    }

    /// The entries under `refs/`, split by the ref-name rule (SPEC.md §2.5): the refs, sorted,
    /// and the other names, which are not refs and are ignored (the lock file is not listed).
    pub(super) fn ref_entries(&self) -> Result<(Vec<String>, Vec<String>)> {
        let mut names = Vec::new();
        if let Some(r) = self.remote_parts() {
            for meta in self.remote_list(r, "refs")? {
                if let Some(name) = meta.key.strip_prefix("refs/") {
                    names.push(name.to_string());
                }
            }
        } else {
            let dir = self.root.join("refs");
            for entry in fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))? {
                let name = entry.map_err(|e| Error::io(&dir, e))?.file_name();
                let name = name.to_string_lossy().to_string();
                if name != ".lock" {
                    names.push(name);
                }
            }
        }
        names.sort();
        let (refs, ignored) = names
            .into_iter()
            .partition(|n| super::check_ref_name(n).is_ok());
        Ok((refs, ignored))
    }

    fn ref_roots(&self) -> Result<Vec<VersionId>> {
        Ok(self.refs()?.into_iter().map(|(_, id)| id).collect())
    }

    /// Every object reachable from the refs. Fails on anything unreadable, so callers that
    /// delete (gc) never act on a partial mark.
    pub(super) fn mark(&self) -> Result<Marks> {
        let mut marked = Marks::new();
        self.walk_versions(self.ref_roots()?, &mut |id, manifest| {
            mark_version(&mut marked, id, &manifest?);
            Ok(())
        })?;
        Ok(marked)
    }

    /// The ids of every version reachable from the refs whose manifest reads (the others are
    /// problems `verify` reports).
    pub(crate) fn readable_versions(&self) -> Result<Vec<VersionId>> {
        let mut roots = Vec::new();
        for name in self.ref_entries()?.0 {
            // Bad refs are reported by verify itself; the good ones still get checked.
            if let Ok(Some(id)) = self.read_ref(&name) {
                roots.push(id);
            }
        }
        let mut out = Vec::new();
        self.walk_versions(roots, &mut |id, manifest| {
            if manifest.is_ok() {
                out.push(id);
            }
            Ok(())
        })?;
        Ok(out)
    }

    /// Every version reachable from the refs (following parents present in the store), newest
    /// first (by `created`, then id).
    pub fn versions(&self) -> Result<Vec<(VersionId, Manifest)>> {
        let mut out = Vec::new();
        self.walk_versions(self.ref_roots()?, &mut |id, manifest| {
            out.push((id, manifest?));
            Ok(())
        })?;
        out.sort_by(|a, b| b.1.created.cmp(&a.1.created).then(a.0.cmp(&b.0)));
        Ok(out)
    }
}

/// Records a manifest and every object it lists.
pub(super) fn mark_version(marks: &mut Marks, id: VersionId, manifest: &Manifest) {
    marks.insert(id, (ObjectKind::Manifest, None));
    for obj in manifest.objects() {
        marks.insert(obj.id, (obj.kind, Some(obj.raw_size)));
    }
}
