//! Store maintenance: `verify` (re-hash every object) and `gc` (mark from refs, sweep the rest).

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::{Encoding, Store};
use crate::error::{Error, Result};
use crate::format::{ObjectId, ObjectKind, VersionId};
use crate::progress::Progress;

/// One thing wrong in a store.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Problem {
    /// The object id, ref name or path concerned.
    pub object: String,
    /// Its kind (`manifest`, `shard`, `table:points`, `ref`, `unreferenced`, …).
    pub kind: String,
    /// What is wrong.
    pub problem: String,
}

/// The result of [`Store::verify`].
#[derive(Clone, Debug, Default)]
pub struct VerifyReport {
    /// Refs read.
    pub refs: u64,
    /// Versions (manifests) reachable from refs.
    pub versions: u64,
    /// Object files hashed.
    pub objects: u64,
    /// Raw bytes hashed.
    pub bytes: u64,
    /// Temp files left by interrupted writers (harmless; `gc` removes them).
    pub stale_temp_files: u64,
    /// Everything found wrong; empty means the store verifies.
    pub problems: Vec<Problem>,
}

impl VerifyReport {
    /// True when no problem was found.
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// The result of [`Store::gc`].
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct GcReport {
    /// Objects kept (reachable from refs).
    pub kept: u64,
    /// Objects removed.
    pub removed: u64,
    /// Bytes of object files removed.
    pub bytes_freed: u64,
    /// Temp files and directories removed.
    pub temp_removed: u64,
    /// Cache entries removed.
    pub cache_removed: u64,
}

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
fn list_fanout(dir: &Path) -> Result<Fanout> {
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
    /// Every object reachable from the refs (manifests, their parents present in the store, and
    /// all objects they list) with kind and raw size. Fails on anything unreadable, so callers
    /// that delete (gc) never act on a partial mark.
    fn mark(&self) -> Result<BTreeMap<ObjectId, (ObjectKind, Option<u64>)>> {
        let mut marked = BTreeMap::new();
        let mut queue: Vec<VersionId> = self.refs()?.into_iter().map(|(_, id)| id).collect();
        while let Some(id) = queue.pop() {
            if marked.contains_key(&id) {
                continue;
            }
            let manifest = self.manifest(&id)?;
            marked.insert(id, (ObjectKind::Manifest, None));
            for obj in manifest.objects() {
                marked.insert(obj.id, (obj.kind, Some(obj.raw_size)));
            }
            queue.extend(
                manifest
                    .parents
                    .iter()
                    .filter(|p| self.contains(p))
                    .copied(),
            );
        }
        Ok(marked)
    }

    /// Every version reachable from the refs (following parents present in the store), newest
    /// first (by `created`, then id).
    pub fn versions(&self) -> Result<Vec<(VersionId, crate::format::Manifest)>> {
        let mut seen = BTreeMap::new();
        let mut queue: Vec<VersionId> = self.refs()?.into_iter().map(|(_, id)| id).collect();
        while let Some(id) = queue.pop() {
            if seen.contains_key(&id) {
                continue;
            }
            let manifest = self.manifest(&id)?;
            queue.extend(
                manifest
                    .parents
                    .iter()
                    .filter(|p| self.contains(p))
                    .copied(),
            );
            seen.insert(id, manifest);
        }
        let mut out: Vec<_> = seen.into_iter().collect();
        out.sort_by(|a, b| b.1.created.cmp(&a.1.created).then(a.0.cmp(&b.0)));
        Ok(out)
    }

    /// Re-hashes every object and checks every ref and reachable manifest. Never modifies the
    /// store. Problems are collected, not returned as errors, so one report names them all.
    pub fn verify(&self, progress: &dyn Progress) -> Result<VerifyReport> {
        let mut report = VerifyReport::default();
        let mut problems = Vec::new();
        let mut expected: BTreeMap<ObjectId, (ObjectKind, Option<u64>)> = BTreeMap::new();
        let refs_dir = self.root.join("refs");
        for entry in fs::read_dir(&refs_dir).map_err(|e| Error::io(&refs_dir, e))? {
            let entry = entry.map_err(|e| Error::io(&refs_dir, e))?;
            let name = entry.file_name().to_string_lossy().to_string();
            if name == ".lock" {
                continue;
            }
            report.refs += 1;
            let problem = |p: String| Problem {
                object: format!("refs/{name}"),
                kind: "ref".into(),
                problem: p,
            };
            let id = match self.read_ref(&name) {
                Ok(Some(id)) => id,
                Ok(None) => continue,
                Err(e) => {
                    problems.push(problem(e.to_string()));
                    continue;
                }
            };
            if !self.contains(&id) {
                problems.push(problem(format!("points at missing manifest {id}")));
                continue;
            }
            let mut queue = vec![id];
            while let Some(v) = queue.pop() {
                if expected.contains_key(&v) {
                    continue;
                }
                expected.insert(v, (ObjectKind::Manifest, None));
                match self.manifest(&v) {
                    Ok(m) => {
                        report.versions += 1;
                        for obj in m.objects() {
                            expected.insert(obj.id, (obj.kind, Some(obj.raw_size)));
                        }
                        queue.extend(m.parents.iter().filter(|p| self.contains(p)).copied());
                    }
                    Err(e) => problems.push(Problem {
                        object: v.to_hex(),
                        kind: "manifest".into(),
                        problem: e.to_string(),
                    }),
                }
            }
        }
        let (objects, stray) = list_fanout(&self.root.join("objects"))?;
        for path in stray {
            problems.push(Problem {
                object: path.display().to_string(),
                kind: "stray".into(),
                problem: "not named by a valid object id".into(),
            });
        }
        let present: BTreeSet<ObjectId> = objects.iter().map(|(id, _)| *id).collect();
        for (id, (kind, _)) in &expected {
            if !present.contains(id) {
                problems.push(Problem {
                    object: id.to_hex(),
                    kind: kind.to_string(),
                    problem: "missing from objects/".into(),
                });
            }
        }
        let total: u64 = objects
            .iter()
            .map(|(_, p)| fs::metadata(p).map(|m| m.len()).unwrap_or(0))
            .sum();
        progress.stage("verify objects", total);
        let results: Vec<(u64, Option<Problem>)> = objects
            .par_iter()
            .map(|(id, path)| {
                let (kind, size) = expected
                    .get(id)
                    .copied()
                    .map_or(("unreferenced".to_string(), None), |(k, s)| {
                        (k.to_string(), s)
                    });
                let on_disk = fs::metadata(path).map(|m| m.len()).unwrap_or(0);
                let outcome = self.check_object(id, path, size, &kind);
                progress.advance(on_disk);
                match outcome {
                    Ok(bytes) => (bytes, None),
                    Err(e) => (
                        0,
                        Some(Problem {
                            object: id.to_hex(),
                            kind,
                            problem: e.to_string(),
                        }),
                    ),
                }
            })
            .collect();
        for (bytes, problem) in results {
            report.objects += 1;
            report.bytes += bytes;
            problems.extend(problem);
        }
        if self.encoding == Encoding::Zstd {
            let (cached, _) = list_fanout(&self.root.join("cache"))?;
            for (id, path) in cached {
                let size = expected.get(&id).and_then(|(_, s)| *s);
                let ok = hash_file(&path).is_ok_and(|h| h == id)
                    && size.is_none_or(|s| fs::metadata(&path).is_ok_and(|m| m.len() == s));
                if !ok {
                    problems.push(Problem {
                        object: path.display().to_string(),
                        kind: "cache".into(),
                        problem: "cached copy does not match its id (gc removes it)".into(),
                    });
                }
            }
        }
        report.stale_temp_files = fs::read_dir(self.tmp_dir())
            .map(|d| d.count() as u64)
            .unwrap_or(0);
        report.problems = problems;
        Ok(report)
    }

    /// Hashes one object file (decoding it in a zstd store); returns its raw size.
    fn check_object(
        &self,
        id: &ObjectId,
        path: &Path,
        expected: Option<u64>,
        kind: &str,
    ) -> Result<u64> {
        match self.encoding {
            Encoding::Raw => {
                let len = fs::metadata(path).map_err(|e| Error::io(path, e))?.len();
                if let Some(e) = expected.filter(|&e| e != len) {
                    return Err(Error::SizeMismatch {
                        id: id.to_hex(),
                        kind: kind.into(),
                        expected: e,
                        actual: len,
                    });
                }
                let actual = hash_file(path)?;
                if actual != *id {
                    return Err(Error::HashMismatch {
                        id: id.to_hex(),
                        kind: kind.into(),
                        actual: actual.to_hex(),
                    });
                }
                Ok(len)
            }
            // Bounded by the declared size when known; an unreferenced object is only streamed
            // into a sink, so no bound on memory is needed.
            Encoding::Zstd => {
                self.copy_verified(id, kind, expected, u64::MAX / 2, &mut std::io::sink())
            }
        }
    }

    /// Deletes every object not reachable from a ref (through manifests and their parents), all
    /// temp files, and unreachable cache entries. Needs the store to itself: fails with
    /// [`Error::StoreBusy`] while a writer, ref update or cache fill holds the store lock.
    pub fn gc(&self) -> Result<GcReport> {
        let _lock = self.lock_exclusive()?;
        let marked = self.mark()?;
        let mut report = GcReport::default();
        let (objects, _) = list_fanout(&self.root.join("objects"))?;
        for (id, path) in objects {
            if marked.contains_key(&id) {
                report.kept += 1;
                continue;
            }
            let len = fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
            report.removed += 1;
            report.bytes_freed += len;
        }
        let (cached, _) = list_fanout(&self.root.join("cache"))?;
        for (id, path) in cached {
            let keep = marked.get(&id).is_some_and(|(_, size)| {
                hash_file(&path).is_ok_and(|h| h == id)
                    && size.is_none_or(|s| fs::metadata(&path).is_ok_and(|m| m.len() == s))
            });
            if !keep {
                fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
                report.cache_removed += 1;
            }
        }
        let tmp = self.tmp_dir();
        for entry in fs::read_dir(&tmp).map_err(|e| Error::io(&tmp, e))? {
            let path = entry.map_err(|e| Error::io(&tmp, e))?.path();
            let removed = if path.is_dir() {
                fs::remove_dir_all(&path)
            } else {
                fs::remove_file(&path)
            };
            removed.map_err(|e| Error::io(&path, e))?;
            report.temp_removed += 1;
        }
        Ok(report)
    }
}
