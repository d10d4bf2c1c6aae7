//! `verify` and `gc` on a remote store (SPEC.md §2.8.5): objects are listed, streamed through
//! BLAKE3, and (gc) deleted only when unreachable and older than a grace period, so a push in
//! flight — objects uploaded, ref not yet moved — is never broken.

use std::collections::BTreeSet;
use std::time::{Duration, SystemTime};

use rayon::prelude::*;

use super::reach::Marks;
use super::remote_ops::{object_key, RemoteParts};
use super::verify::{Problem, VerifyReport};
use super::{GcReport, Store};
use crate::error::Result;
use crate::format::ObjectId;
use crate::progress::Progress;

/// Unreferenced objects younger than this are kept by a remote `gc` (a push uploads objects
/// first and moves the ref last; it must finish within this time).
pub const DEFAULT_GC_GRACE: Duration = Duration::from_secs(3600);

/// A listed remote object: id (None for a stray key), key, stored size, time.
struct Listed {
    id: Option<ObjectId>,
    key: String,
    size: u64,
    modified: SystemTime,
}

fn parse_object_key(key: &str) -> Option<ObjectId> {
    let rest = key.strip_prefix("objects/")?;
    let (a, b) = rest.split_once('/')?;
    let id = ObjectId::parse(&format!("{a}{b}")).ok()?;
    // Only the exact fan-out path names an object.
    (object_key(&id) == key).then_some(id)
}

impl Store {
    fn remote_objects(&self, r: &RemoteParts) -> Result<Vec<Listed>> {
        Ok(self
            .remote_list(r, "objects")?
            .into_iter()
            .map(|m| Listed {
                id: parse_object_key(&m.key),
                key: m.key,
                size: m.size,
                modified: m.last_modified,
            })
            .collect())
    }

    /// The object part of [`Store::verify`] on a remote store.
    pub(super) fn remote_verify_objects(
        &self,
        r: &RemoteParts,
        expected: &Marks,
        report: &mut VerifyReport,
        progress: &dyn Progress,
    ) -> Result<Vec<Problem>> {
        let listed = self.remote_objects(r)?;
        let mut problems = Vec::new();
        let mut present = BTreeSet::new();
        let mut objects = Vec::new();
        for item in listed {
            match item.id {
                Some(id) => {
                    present.insert(id);
                    objects.push((id, item.size));
                }
                None => problems.push(Problem {
                    object: item.key,
                    kind: "stray".into(),
                    problem: "not named by a valid object id".into(),
                }),
            }
        }
        for (id, (kind, _)) in expected {
            if !present.contains(id) {
                problems.push(Problem {
                    object: id.to_hex(),
                    kind: kind.to_string(),
                    problem: "missing from objects/".into(),
                });
            }
        }
        // Sizes come from the server's listing: the sum saturates rather than wraps.
        let total = objects.iter().fold(0u64, |t, (_, s)| t.saturating_add(*s));
        progress.stage("verify objects", total);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(r.remote.concurrency)
            .build()
            .map_err(|e| crate::Error::input("verify jobs", r.remote.concurrency, e.to_string()))?;
        let results: Vec<(u64, Option<Problem>)> = pool.install(|| {
            objects
                .par_iter()
                .map(|(id, stored)| {
                    let (kind, size) = expected
                        .get(id)
                        .map_or(("unreferenced".to_string(), None), |(k, s)| {
                            (k.to_string(), *s)
                        });
                    let limit = match size {
                        Some(s) => s,
                        None => super::MAX_TABLE_BYTES,
                    };
                    let outcome = self.remote_rehash(r, id, &kind, size, limit);
                    progress.advance(*stored);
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
                .collect()
        });
        for (bytes, problem) in results {
            report.objects += 1;
            report.bytes += bytes;
            problems.extend(problem);
        }
        Ok(problems)
    }

    /// `gc` on a remote store: deletes objects unreachable from refs whose last modification
    /// is older than `grace`; with `dry_run`, only counts them.
    pub(super) fn remote_gc(
        &self,
        r: &RemoteParts,
        grace: Duration,
        dry_run: bool,
    ) -> Result<GcReport> {
        let marked = self.mark()?;
        let cutoff = SystemTime::now()
            .checked_sub(grace)
            .unwrap_or(SystemTime::UNIX_EPOCH);
        let mut report = GcReport::default();
        for item in self.remote_objects(r)? {
            let Some(id) = item.id else {
                // Not ours to delete: gc removes only what it can name as an object.
                continue;
            };
            if marked.contains_key(&id) {
                report.kept += 1;
                continue;
            }
            if item.modified > cutoff {
                report.recent_kept += 1;
                continue;
            }
            if !dry_run {
                r.remote.delete(&item.key)?;
            }
            report.removed += 1;
            report.bytes_freed = report.bytes_freed.saturating_add(item.size);
        }
        Ok(report)
    }
}
