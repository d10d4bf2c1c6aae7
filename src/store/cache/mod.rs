//! A bounded, verified cache of immutable objects shared by processes (SPEC.md §2.7): the local
//! copies a remote store's readers map, and what a DataLoader's workers or several training jobs
//! share on one machine.
//!
//! Guarantees, by construction:
//! - **Verified on entry.** An object enters only as a complete file whose BLAKE3 hash and size
//!   match its id and declared size: it is written to `tmp/`, checked, synced, then renamed into
//!   place, so no reader ever sees a torn or unverified entry. On use an entry is re-checked by
//!   size (and by hash on request); a damaged one is fetched again.
//! - **One download per object.** A per-object lock file serializes fetches of the same object
//!   across threads and processes; whoever waits finds the entry the first fetcher made.
//! - **Pinned while used.** A [`CachedObject`] holds a shared lock on its file; eviction takes
//!   the exclusive lock without waiting, and skips what it cannot take, so an object that a
//!   `Dataset` has mapped is never deleted (usage may then exceed the limit until it is unpinned).
//! - **Least recently used first.** Each use stamps the entry's modification time; eviction
//!   removes the oldest unpinned entries until usage is at most the limit, and before a fetch
//!   until the new entry fits too, so usage exceeds the limit only while pinned entries fill it.
//! - **Deletes only its own entries.** Only files named exactly by an object id in the
//!   `objects/ab/cdef…` fan-out, their lock files, and temp files of dead processes are ever
//!   removed: a cache directory pointed at the wrong place loses nothing else.
//!
//! Layout: `objects/<2 hex>/<62 hex>` (entries), `locks/<64 hex>.lock` (fetch locks), `tmp/`
//! (`<pid>-<n>-<nanos>.fetch` while fetching), `evict.lock`.

use std::fs::{self, File, TryLockError};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use super::fsutil::{self, create_new, is_not_found, lock_file, temp_path, HashingWriter};
use super::reach::{hash_file, list_fanout};
use crate::error::{Error, Result};
use crate::format::ObjectId;

/// What a cache holds right now.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CacheUsage {
    /// Entries (complete, verified objects).
    pub entries: u64,
    /// Their bytes.
    pub bytes: u64,
}

/// A cache directory with an optional byte limit.
#[derive(Clone, Debug)]
pub struct Cache {
    dir: PathBuf,
    limit: Option<u64>,
}

/// A verified cache entry, pinned against eviction for as long as this handle lives.
#[derive(Debug)]
pub struct CachedObject {
    path: PathBuf,
    len: u64,
    file: File,
}

impl CachedObject {
    /// The entry's path (stable while pinned).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Its size in bytes (the object's raw size).
    pub fn len(&self) -> u64 {
        self.len
    }

    /// True for the empty object.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The open, pinned file (map this one: it is the inode that was verified).
    pub fn file(&self) -> &File {
        &self.file
    }

    /// The entry's bytes, read whole (for small objects).
    pub fn read_all(&self) -> Result<Vec<u8>> {
        use std::io::Read;
        let mut out = fsutil::FallibleVec::with_capacity(self.len as usize)
            .map_err(|e| Error::io(&self.path, e))?;
        // The handle pinning the entry may be write-only (a fresh fetch): read through the
        // path, which the pin keeps naming this entry.
        let file = File::open(&self.path).map_err(|e| Error::io(&self.path, e))?;
        io::copy(&mut file.take(self.len), &mut out).map_err(|e| Error::io(&self.path, e))?;
        let bytes = out.into_inner();
        if bytes.len() as u64 != self.len {
            let e = io::Error::new(io::ErrorKind::UnexpectedEof, "cache entry shrank");
            return Err(Error::io(&self.path, e));
        }
        Ok(bytes)
    }
}

impl Cache {
    /// Opens (creating) the cache at `dir`; `limit` bounds its bytes (`None`: unbounded).
    /// Temp files left by processes that no longer run are removed.
    pub fn open(dir: impl AsRef<Path>, limit: Option<u64>) -> Result<Cache> {
        let cache = Cache {
            dir: dir.as_ref().to_path_buf(),
            limit,
        };
        for sub in ["objects", "locks", "tmp"] {
            let path = cache.dir.join(sub);
            fs::create_dir_all(&path).map_err(|e| Error::io(&path, e))?;
        }
        fsutil::remove_dead_temps(&cache.dir.join("tmp"), "fetch")?;
        Ok(cache)
    }

    /// The cache directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The byte limit.
    pub fn limit(&self) -> Option<u64> {
        self.limit
    }

    /// Refuses a limit below `size`, the largest object a reader will need at once (`what`
    /// names it): such a cache could never hold it.
    pub fn check_fits(&self, size: u64, what: &str) -> Result<()> {
        match self.limit {
            Some(limit) if limit < size => Err(Error::InvalidInput {
                what: format!("cache limit of {}", self.dir.display()),
                value: limit.to_string(),
                rule: format!("must be at least {size} bytes, the size of {what}"),
            }),
            _ => Ok(()),
        }
    }

    fn entry_path(&self, id: &ObjectId) -> PathBuf {
        let hex = id.to_hex();
        self.dir.join("objects").join(&hex[..2]).join(&hex[2..])
    }

    /// The entry for `id` if it is present and `size` bytes (and, with `verify`, hashes to
    /// `id`), pinned. A damaged entry is removed and `None` returned.
    pub fn get(&self, id: &ObjectId, size: u64, verify: bool) -> Result<Option<CachedObject>> {
        let path = self.entry_path(id);
        let file = match File::open(&path) {
            Ok(f) => f,
            Err(e) if is_not_found(&e) => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        file.lock_shared().map_err(|e| Error::io(&path, e))?;
        let len = file.metadata().map_err(|e| Error::io(&path, e))?.len();
        let intact = len == size && (!verify || hash_file(&path)? == *id);
        if !intact {
            remove_if_same(&path, &file)?;
            return Ok(None);
        }
        // Best effort: the stamp only orders eviction (a cache shared between users may
        // refuse it, and that costs nothing but LRU precision).
        let _ = file.set_modified(SystemTime::now());
        Ok(Some(CachedObject { path, len, file }))
    }

    /// The entry for `id` whatever its size, if it is at most `limit` bytes and hashes to `id`
    /// (for small objects whose size nobody declared: manifests). A damaged entry is removed.
    pub fn get_unsized(&self, id: &ObjectId, limit: u64) -> Result<Option<CachedObject>> {
        let path = self.entry_path(id);
        let len = match fs::metadata(&path) {
            Ok(m) => m.len(),
            Err(e) if is_not_found(&e) => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        if len > limit {
            let file = File::open(&path).map_err(|e| Error::io(&path, e))?;
            remove_if_same(&path, &file)?;
            return Ok(None);
        }
        self.get(id, len, true)
    }

    /// The entry for `id` (`size` bytes), fetching it with `fetch` when absent or damaged:
    /// `fetch` writes the object's raw bytes, which are verified against `id` and `size`
    /// before they become an entry. At most one fetch of an object runs at a time across
    /// processes. Evicts least recently used, unpinned entries above the limit afterwards.
    pub fn get_or_fetch(
        &self,
        id: &ObjectId,
        size: u64,
        verify: bool,
        fetch: impl FnOnce(&mut dyn Write) -> Result<()>,
    ) -> Result<CachedObject> {
        self.check_fits(size, &format!("object {id}"))?;
        if let Some(hit) = self.get(id, size, verify)? {
            return Ok(hit);
        }
        let lock = self.fetch_lock(id)?;
        // Whoever held the lock before may have fetched it.
        if let Some(hit) = self.get(id, size, false)? {
            return Ok(hit);
        }
        // Make room first, so that usage stays within the limit while unpinned entries can go.
        self.evict_to_make_room(size)?;
        let entry = self.fetch_entry(id, size, fetch)?;
        drop(lock);
        self.evict_above_limit()?;
        Ok(entry)
    }

    /// The bytes of a small object whose size nobody declared (a manifest), at most `limit`:
    /// from its entry, or from `fetch`, whose bytes are verified against `id` before they
    /// become an entry. At most one fetch of an object runs at a time across processes.
    pub fn get_or_fetch_small(
        &self,
        id: &ObjectId,
        limit: u64,
        fetch: impl FnOnce() -> Result<Vec<u8>>,
    ) -> Result<Vec<u8>> {
        if let Some(hit) = self.get_unsized(id, limit)? {
            return hit.read_all();
        }
        let lock = self.fetch_lock(id)?;
        if let Some(hit) = self.get_unsized(id, limit)? {
            return hit.read_all();
        }
        let bytes = fetch()?;
        if bytes.len() as u64 > limit {
            return Err(Error::LimitExceeded {
                what: format!("object {id} fetched into {}", self.dir.display()),
                value: bytes.len() as u64,
                limit,
            });
        }
        self.fetch_entry(id, bytes.len() as u64, |w| {
            w.write_all(&bytes)
                .map_err(|e| Error::io(self.dir.join("tmp"), e))
        })?;
        drop(lock);
        self.evict_above_limit()?;
        Ok(bytes)
    }

    /// Takes the exclusive fetch lock of object `id` (waiting for another fetcher).
    fn fetch_lock(&self, id: &ObjectId) -> Result<File> {
        let lock_path = self.dir.join("locks").join(format!("{}.lock", id.to_hex()));
        let lock = lock_file(&lock_path)?;
        lock.lock().map_err(|e| Error::io(&lock_path, e))?;
        Ok(lock)
    }

    /// Fetches into a temp file, verifies, pins, then renames into place.
    fn fetch_entry(
        &self,
        id: &ObjectId,
        size: u64,
        fetch: impl FnOnce(&mut dyn Write) -> Result<()>,
    ) -> Result<CachedObject> {
        let temp = temp_path(&self.dir.join("tmp"), "fetch");
        let result = (|| {
            let file = create_new(&temp)?;
            let mut out = Bounded {
                inner: HashingWriter::new(BufWriter::with_capacity(1 << 20, file)),
                left: size,
                offered: 0,
            };
            let fetched = fetch(&mut out);
            let too_long = out.offered > size;
            if too_long || fetched.is_ok() {
                out.flush().map_err(|e| Error::io(&temp, e))?;
            }
            let (buffered, hash, written) = out.inner.finish();
            if too_long || (fetched.is_ok() && written != size) {
                return Err(Error::SizeMismatch {
                    id: id.to_hex(),
                    kind: "fetched".into(),
                    expected: size,
                    actual: out.offered,
                });
            }
            fetched?;
            let file = buffered
                .into_inner()
                .map_err(|e| Error::io(&temp, e.into_error()))?;
            let actual = ObjectId::from_hash(hash);
            if actual != *id {
                return Err(Error::HashMismatch {
                    id: id.to_hex(),
                    kind: "fetched".into(),
                    actual: actual.to_hex(),
                });
            }
            fsutil::sync_file(&file, &temp)?;
            // Pinned before it is visible, so no evictor can take it between rename and use.
            file.lock_shared().map_err(|e| Error::io(&temp, e))?;
            let path = self.entry_path(id);
            fsutil::publish(&temp, &path)?;
            Ok(CachedObject {
                path,
                len: size,
                file,
            })
        })();
        if result.is_err() {
            remove_if_present(&temp)?;
        }
        result
    }

    /// Every entry file: named by its id exactly at [`Cache::entry_path`] (a file elsewhere in
    /// the fan-out, even one whose path spells an id, is not an entry and is never removed).
    fn entries(&self) -> Result<Vec<(ObjectId, PathBuf)>> {
        let (found, _) = list_fanout(&self.dir.join("objects"))?;
        Ok(found
            .into_iter()
            .filter(|(id, path)| *path == self.entry_path(id))
            .collect())
    }

    /// Entries and bytes held now.
    pub fn usage(&self) -> Result<CacheUsage> {
        let mut usage = CacheUsage::default();
        for (_, path) in self.entries()? {
            match fs::metadata(&path) {
                Ok(m) => {
                    usage.entries += 1;
                    usage.bytes = usage.bytes.saturating_add(m.len());
                }
                Err(e) if is_not_found(&e) => {}
                Err(e) => return Err(Error::io(&path, e)),
            }
        }
        Ok(usage)
    }

    /// Removes least recently used entries that nobody has pinned until usage is at most the
    /// limit (or only pinned entries are left). Returns the bytes removed.
    pub fn evict_above_limit(&self) -> Result<u64> {
        self.evict_to_make_room(0)
    }

    /// Removes least recently used unpinned entries until usage + `incoming` is at most the
    /// limit (or only pinned entries are left). Returns the bytes removed.
    fn evict_to_make_room(&self, incoming: u64) -> Result<u64> {
        let Some(limit) = self.limit else {
            return Ok(0);
        };
        let limit = limit.saturating_sub(incoming);
        let evict_path = self.dir.join("evict.lock");
        let evict = lock_file(&evict_path)?;
        evict.lock().map_err(|e| Error::io(&evict_path, e))?;
        let entries = self.entries()?;
        let mut aged = Vec::with_capacity(entries.len());
        let mut total = 0u64;
        for (id, path) in entries {
            let meta = match fs::metadata(&path) {
                Ok(m) => m,
                Err(e) if is_not_found(&e) => continue,
                Err(e) => return Err(Error::io(&path, e)),
            };
            total = total.saturating_add(meta.len());
            let stamp = meta.modified().unwrap_or(SystemTime::UNIX_EPOCH);
            aged.push((stamp, id, path, meta.len()));
        }
        aged.sort();
        let mut removed = 0u64;
        for (_, id, path, len) in aged {
            if total <= limit {
                break;
            }
            if self.remove_unpinned(&id, &path)? {
                total -= len;
                removed += len;
            }
        }
        Ok(removed)
    }

    /// Removes an entry (and its fetch lock file) unless a reader holds it.
    fn remove_unpinned(&self, id: &ObjectId, path: &Path) -> Result<bool> {
        let file = match File::open(path) {
            Ok(f) => f,
            Err(e) if is_not_found(&e) => return Ok(false),
            Err(e) => return Err(Error::io(path, e)),
        };
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => return Ok(false),
            Err(TryLockError::Error(e)) => return Err(Error::io(path, e)),
        }
        if !remove_if_same(path, &file)? {
            return Ok(false);
        }
        // A fetcher waiting on this lock file then fetches again: a second download at worst,
        // never a torn entry (fetches publish by rename).
        remove_if_present(&self.dir.join("locks").join(format!("{}.lock", id.to_hex())))?;
        Ok(true)
    }
}

/// Removes `path` if it still names the file `held` (not a fresh entry that replaced it since it
/// was opened); true when removed.
fn remove_if_same(path: &Path, held: &File) -> Result<bool> {
    let current = match fs::metadata(path) {
        Ok(m) => m,
        Err(e) if is_not_found(&e) => return Ok(false),
        Err(e) => return Err(Error::io(path, e)),
    };
    let held = held.metadata().map_err(|e| Error::io(path, e))?;
    if !same_inode(&current, &held) {
        return Ok(false);
    }
    remove_if_present(path)?;
    Ok(true)
}

#[cfg(unix)]
fn same_inode(a: &fs::Metadata, b: &fs::Metadata) -> bool {
    use std::os::unix::fs::MetadataExt;
    (a.dev(), a.ino()) == (b.dev(), b.ino())
}

#[cfg(not(unix))]
fn same_inode(a: &fs::Metadata, b: &fs::Metadata) -> bool {
    a.len() == b.len() && a.modified().ok() == b.modified().ok()
}

fn remove_if_present(path: &Path) -> Result<()> {
    match fsutil::remove_file(path) {
        Err(e) if !is_not_found(&e) => Err(Error::io(path, e)),
        _ => Ok(()),
    }
}

/// A writer that refuses bytes beyond the declared size, so a source that sends more than it
/// declared fills neither the disk nor memory; `offered` counts what the source tried to send.
struct Bounded<W: Write> {
    inner: W,
    left: u64,
    offered: u64,
}

impl<W: Write> Write for Bounded<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.offered = self.offered.saturating_add(buf.len() as u64);
        if buf.len() as u64 > self.left {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "the source sent more bytes than the object's declared size",
            ));
        }
        let n = self.inner.write(buf)?;
        // A short write offered the rest again in the next call.
        self.offered -= (buf.len() - n) as u64;
        self.left -= n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

#[cfg(test)]
mod tests;
