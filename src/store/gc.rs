//! `gc`: mark from refs, sweep everything else.

use std::fs;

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
}

impl Store {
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
                self.check_raw_file(&path, &id, "cache", *size, true)
                    .is_ok()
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
