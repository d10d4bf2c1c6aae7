//! Crash-safe file primitives: temp file + fsync + rename, directory fsync, advisory locks.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::failpoint::{self, Step};
use crate::error::{Error, Result};

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A unique temp path inside `dir`: process id, a per-process counter and the clock, so two
/// writers (threads or processes) never collide.
pub fn temp_path(dir: &Path, suffix: &str) -> PathBuf {
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    dir.join(format!("{}-{n}-{nanos:09}.{suffix}", std::process::id()))
}

/// Removes the temp files in `dir` named by [`temp_path`] with `suffix` whose process no longer
/// runs: a crashed writer's leftovers (the cache's fetches, a remote store's staged uploads).
/// Only such names are touched; where liveness cannot be told, nothing is removed.
pub fn remove_dead_temps(dir: &Path, suffix: &str) -> Result<()> {
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if is_not_found(&e) => return Ok(()),
        Err(e) => return Err(Error::io(dir, e)),
    };
    let dot_suffix = format!(".{suffix}");
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name();
        let pid = name
            .to_str()
            .and_then(|n| n.strip_suffix(&dot_suffix))
            .and_then(|n| n.split_once('-'))
            .and_then(|(pid, _)| pid.parse::<u32>().ok());
        // Cleanup, not a step of the command's own: not counted by the failpoints.
        if pid.is_some_and(process_is_gone) && entry.path().is_file() {
            match fs::remove_file(entry.path()) {
                // Another process swept it first.
                Err(e) if !is_not_found(&e) => return Err(Error::io(entry.path(), e)),
                _ => {}
            }
        }
    }
    Ok(())
}

/// Creates a new file for writing (fails if it exists).
pub fn create_new(path: &Path) -> Result<File> {
    failpoint::hit(Step::TempCreate, &path.display()).map_err(|e| Error::io(path, e))?;
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| Error::io(path, e))
}

/// Flushes a file's data and metadata to disk.
pub fn sync_file(file: &File, path: &Path) -> Result<()> {
    failpoint::hit_fsync(file, &path.display())
        .and_then(|()| file.sync_all())
        .map_err(|e| Error::io(path, e))
}

/// Flushes a directory entry list, so a rename into it survives a crash.
pub fn sync_dir(dir: &Path) -> Result<()> {
    failpoint::hit(Step::DirFsync, &dir.display()).map_err(|e| Error::io(dir, e))?;
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| Error::io(dir, e))
}

/// Moves a complete, synced temp file into place and syncs the target directory.
pub fn publish(temp: &Path, target: &Path) -> Result<()> {
    let parent = target.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    rename(temp, target)?;
    sync_dir(parent)
}

/// Renames `from` to `to` (a durable step: counted by the test failpoints).
pub fn rename(from: &Path, to: &Path) -> Result<()> {
    failpoint::hit(Step::Rename, &to.display())
        .and_then(|()| fs::rename(from, to))
        .map_err(|e| Error::io(to, e))
}

/// Removes a file (a durable step: counted by the test failpoints). Not-found is an error, as
/// with [`fs::remove_file`].
pub fn remove_file(path: &Path) -> io::Result<()> {
    failpoint::hit(Step::Remove, &path.display())?;
    fs::remove_file(path)
}

/// Removes a directory tree (a durable step: counted by the test failpoints).
pub fn remove_dir_all(path: &Path) -> io::Result<()> {
    failpoint::hit(Step::Remove, &path.display())?;
    fs::remove_dir_all(path)
}

/// Writes `bytes` to `target` atomically: readers see the old file or the complete new one.
pub fn write_atomic(tmp_dir: &Path, target: &Path, bytes: &[u8]) -> Result<()> {
    let temp = temp_path(tmp_dir, "tmp");
    let result = (|| {
        let mut file = create_new(&temp)?;
        file.write_all(bytes).map_err(|e| Error::io(&temp, e))?;
        sync_file(&file, &temp)?;
        drop(file);
        publish(&temp, target)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&temp);
    }
    result
}

/// Reads at most `limit` bytes of a file (for small files whose size must not be trusted).
pub fn read_at_most(path: &Path, limit: usize) -> io::Result<Vec<u8>> {
    use std::io::Read;
    let mut out = Vec::new();
    File::open(path)?.take(limit as u64).read_to_end(&mut out)?;
    Ok(out)
}

/// Opens (creating) a lock file.
pub fn lock_file(path: &Path) -> Result<File> {
    OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(|e| Error::io(path, e))
}

/// True when process `pid` is known not to run: Linux's `/proc` is there and has no entry for
/// it. Where liveness cannot be told, false, so a live writer's files are never taken for a dead
/// one's leftovers.
pub fn process_is_gone(pid: u32) -> bool {
    let proc = Path::new("/proc");
    proc.join("self").exists() && !proc.join(pid.to_string()).exists()
}

/// True when an I/O error means "does not exist".
pub fn is_not_found(e: &io::Error) -> bool {
    e.kind() == io::ErrorKind::NotFound
}

/// A writer that hashes every byte it forwards and counts them.
pub struct HashingWriter<W: Write> {
    inner: W,
    hasher: blake3::Hasher,
    written: u64,
}

impl<W: Write> HashingWriter<W> {
    /// Wraps `inner`.
    pub fn new(inner: W) -> Self {
        HashingWriter {
            inner,
            hasher: blake3::Hasher::new(),
            written: 0,
        }
    }

    /// Returns the inner writer, the hash and the byte count.
    pub fn finish(self) -> (W, blake3::Hash, u64) {
        (self.inner, self.hasher.finalize(), self.written)
    }
}

impl<W: Write> Write for HashingWriter<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.written += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

/// A byte buffer whose growth fails with [`io::ErrorKind::OutOfMemory`] instead of aborting the
/// process, for reads whose size comes from a file.
pub struct FallibleVec(Vec<u8>);

impl FallibleVec {
    /// An empty buffer with room for `capacity` bytes (allocated fallibly).
    pub fn with_capacity(capacity: usize) -> io::Result<Self> {
        let mut v = Vec::new();
        v.try_reserve_exact(capacity).map_err(out_of_memory)?;
        Ok(FallibleVec(v))
    }

    /// The bytes written.
    pub fn into_inner(self) -> Vec<u8> {
        self.0
    }
}

fn out_of_memory(e: std::collections::TryReserveError) -> io::Error {
    io::Error::new(io::ErrorKind::OutOfMemory, format!("cannot allocate: {e}"))
}

impl Write for FallibleVec {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.0.try_reserve(buf.len()).map_err(out_of_memory)?;
        self.0.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}
