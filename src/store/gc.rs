//! `gc`: mark from refs, sweep everything else.

use std::fs;

use super::fsutil;
use super::reach::list_fanout;
use super::Store;
use crate::error::{Error, Result};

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
    /// Unreachable objects kept because they are younger than the grace period (remote).
    pub recent_kept: u64,
    /// True when nothing was deleted (the counts say what would be).
    pub dry_run: bool,
}

/// How to collect garbage.
#[derive(Clone, Copy, Debug)]
#[non_exhaustive]
pub struct GcOptions {
    /// Remote stores: keep unreachable objects modified more recently than this, so a push in
    /// flight (objects sent, ref not yet moved) is never broken. A local store needs none: gc
    /// takes the store lock exclusively, which every writer holds shared.
    pub grace: std::time::Duration,
    /// Count what would be deleted; delete nothing.
    pub dry_run: bool,
}

impl Default for GcOptions {
    fn default() -> Self {
        GcOptions {
            grace: super::remote_maint::DEFAULT_GC_GRACE,
            dry_run: false,
        }
    }
}

impl GcOptions {
    /// Sets the grace period.
    pub fn grace(mut self, grace: std::time::Duration) -> Self {
        self.grace = grace;
        self
    }

    /// Sets `dry_run`.
    pub fn dry_run(mut self, yes: bool) -> Self {
        self.dry_run = yes;
        self
    }
}

impl Store {
    /// Deletes every object not reachable from a ref (through manifests and their parents), all
    /// temp files, and unreachable cache entries. Needs the store to itself: fails with
    /// [`Error::StoreBusy`] while a writer, ref update or cache fill holds the store lock.
    pub fn gc(&self) -> Result<GcReport> {
        self.gc_with(&GcOptions::default())
    }

    /// [`Store::gc`] with options; on a remote store, deletes unreachable objects older than
    /// the grace period (SPEC.md §2.8.5).
    pub fn gc_with(&self, options: &GcOptions) -> Result<GcReport> {
        if let Some(r) = self.remote_parts() {
            let mut report = self.remote_gc(r, options.grace, options.dry_run)?;
            report.dry_run = options.dry_run;
            return Ok(report);
        }
        let _lock = self.lock_exclusive()?;
        let marked = self.mark()?;
        let dry = options.dry_run;
        let mut report = GcReport {
            dry_run: dry,
            ..GcReport::default()
        };
        let (objects, _) = list_fanout(&self.root.join("objects"))?;
        for (id, path) in objects {
            if marked.contains_key(&id) {
                report.kept += 1;
                continue;
            }
            let len = fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            if !dry {
                fsutil::remove_file(&path).map_err(|e| Error::io(&path, e))?;
            }
            report.removed += 1;
            report.bytes_freed += len;
        }
        let (cached, _) = list_fanout(&self.root.join("cache"))?;
        for (id, path) in cached {
            let keep = marked.get(&id).is_some_and(|(_, size)| {
                self.check_raw_file(&path, &id, "cache", *size, true)
                    .is_ok()
            });
            if !keep {
                if !dry {
                    fsutil::remove_file(&path).map_err(|e| Error::io(&path, e))?;
                }
                report.cache_removed += 1;
            }
        }
        let tmp = self.tmp_dir();
        for entry in fs::read_dir(&tmp).map_err(|e| Error::io(&tmp, e))? {
            let path = entry.map_err(|e| Error::io(&tmp, e))?.path();
            if dry {
                report.temp_removed += 1;
                continue;
            }
            let removed = if path.is_dir() {
                fsutil::remove_dir_all(&path)
            } else {
                fsutil::remove_file(&path)
            };
            removed.map_err(|e| Error::io(&path, e))?;
            report.temp_removed += 1;
        }
        Ok(report)
    }
}
