//! `verify`: re-hash every object and check every ref and reachable manifest.

use std::collections::BTreeSet;
use std::fs;
use std::path::Path;

use rayon::prelude::*;

use super::reach::{list_fanout, mark_version, Marks};
use super::{Encoding, Store};
use crate::error::Result;
use crate::format::{ObjectId, ObjectKind};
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
    /// Entries under `refs/` whose names break the ref-name rule (SPEC.md §2.5): not refs, so
    /// ignored (not problems), and listed so that a person can look at them.
    pub ignored_ref_entries: Vec<String>,
    /// Everything found wrong; empty means the store verifies.
    pub problems: Vec<Problem>,
}

impl VerifyReport {
    /// True when no problem was found.
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
    }
}

impl Store {
    /// Re-hashes every object and checks every ref and reachable manifest. Never modifies the
    /// store. Problems are collected, not returned as errors, so one report names them all.
    pub fn verify(&self, progress: &dyn Progress) -> Result<VerifyReport> {
        let mut report = VerifyReport::default();
        let mut problems = Vec::new();
        let mut expected = Marks::new();
        let mut roots = Vec::new();
        let (names, ignored) = self.ref_entries()?;
        report.ignored_ref_entries = ignored;
        for name in names {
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
            if !self.has(&id)? {
                problems.push(problem(format!("points at missing manifest {id}")));
                continue;
            }
            roots.push(id);
        }
        self.walk_versions(roots, &mut |id, manifest| {
            match manifest {
                Ok(m) => {
                    report.versions += 1;
                    mark_version(&mut expected, id, &m);
                }
                Err(e) => {
                    expected.insert(id, (ObjectKind::Manifest, None));
                    problems.push(Problem {
                        object: id.to_hex(),
                        kind: "manifest".into(),
                        problem: e.to_string(),
                    });
                }
            }
            Ok(())
        })?;
        if let Some(r) = self.remote_parts() {
            problems.extend(self.remote_verify_objects(r, &expected, &mut report, progress)?);
            report.problems = problems;
            return Ok(report);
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
                let ok = self.check_raw_file(&path, &id, "cache", size, true).is_ok();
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
            Encoding::Raw => self.check_raw_file(path, id, kind, expected, true),
            // Bounded by the declared size when known; an unreferenced object is only streamed
            // into a sink, so no bound on memory is needed.
            Encoding::Zstd => {
                self.copy_verified(id, kind, expected, u64::MAX / 2, &mut std::io::sink())
            }
        }
    }
}
