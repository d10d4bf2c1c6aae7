//! The content-addressed object store (SPEC.md §2): objects under `objects/<2 hex>/<62 hex>`,
//! refs under `refs/<name>`, every write crash-safe.
//!
//! A store directory looks like this:
//!
//! ```text
//! STORE/
//!   porepatch-store.json    {"encoding":"raw"|"zstd","format":"porepatch-store/1"}
//!   objects/ab/cdef…        one file per object, raw bytes or one zstd frame
//!   refs/<name>             a version id (64 hex + "\n")
//!   cache/ab/cdef…          materialized raw copies of zstd objects (zstd stores only)
//!   tmp/                    temp files; anything here is incomplete and ignored by readers
//!   lock                    advisory lock: writers share it, gc takes it exclusively
//! ```
//!
//! The local backend is written on `std::fs` rather than `object_store`'s `LocalFileSystem`
//! because refs need a conditional update (compare-and-swap), which that backend does not
//! implement (`PutMode::Update`), and the loader needs a plain file to memory-map. Remote
//! stores (`s3://`, `gs://`, `az://`, `http(s)://`, `memory://`; SPEC.md §2.8) keep the same
//! layout under a URL prefix behind this same API: objects are read through a verified local
//! [`Cache`], refs are swapped with the backend's conditional writes, and [`transfer`] copies
//! versions between any two stores.

mod cache;
pub mod failpoint;
pub(crate) mod fsutil;
mod gc;
mod location;
mod reach;
mod records;
mod refs;
mod remote;
mod remote_maint;
mod remote_ops;
pub mod transfer;
mod verify;

use std::fs::{self, File};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use cache::{Cache, CacheUsage, CachedObject};
pub use gc::{GcOptions, GcReport};
pub use location::{parse_bytes, Location, StoreOptions};
pub use refs::check_ref_name;
pub use remote_maint::DEFAULT_GC_GRACE;
use remote_ops::RemoteParts;
pub use verify::{Problem, VerifyReport};

use crate::error::{Error, Result};
use crate::format::manifest::Manifest;
use crate::format::manifest::ObjectRef;
use crate::format::{ObjectId, ObjectKind, VersionId};
pub(crate) use fsutil::{create_new as create_file, is_not_found, process_is_gone, temp_path};

/// The path an object writer names in an I/O error on the stream [`Store::put_with`] hands it;
/// `put_with` reports such errors on the temp file being written.
pub const OBJECT_STREAM: &str = "<object being written>";
/// The store-format string written to `porepatch-store.json`.
pub const STORE_FORMAT: &str = "porepatch-store/1";
/// Largest manifest a reader accepts (decompression and allocation guard).
pub const MAX_MANIFEST_BYTES: u64 = 64 << 20;
/// Largest table a reader loads into memory (4 GiB: about 50 million points-table rows).
pub const MAX_TABLE_BYTES: u64 = 4 << 30;
const CONFIG_FILE: &str = "porepatch-store.json";
/// The zstd level objects are written at. Patches are camera noise over skin texture, which
/// compresses little at any level: on 32 MiB of patches level 1 takes a quarter of level 3's
/// time for 3 % more bytes, and the encoder is what bounds a push.
const ZSTD_LEVEL: i32 = 1;
/// Bytes of the store configuration read at most (it is about 50).
const MAX_CONFIG_BYTES: usize = 4096;

/// How a store keeps object bytes. A property of the store, never of a version: the same
/// version has the same object ids and raw sizes in every store.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    /// Objects stored as their raw bytes; shards are memory-mapped in place.
    Raw,
    /// Objects stored as one zstd frame each; shards are materialized once into `cache/`.
    Zstd,
}

impl Encoding {
    /// `raw` or `zstd`.
    pub fn as_str(self) -> &'static str {
        match self {
            Encoding::Raw => "raw",
            Encoding::Zstd => "zstd",
        }
    }

    /// Parses `raw` or `zstd`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "raw" => Some(Encoding::Raw),
            "zstd" => Some(Encoding::Zstd),
            _ => None,
        }
    }
}

/// The largest zstd window (log2) a decoder accepts for an object of at most `bound` bytes
/// (SPEC.md §7): a frame may declare a window of up to 2^31 bytes whatever its content, and the
/// decoder allocates it. No object needs a window beyond its own size; small ones may use up to
/// 2^23 (what a streaming encoder at a high level picks; this store's writer, level 1, uses 2^19).
pub(crate) fn zstd_window_log(bound: u64) -> u32 {
    // ceil(log2(bound)), as u32 (at most 64).
    let needed = u64::BITS - bound.saturating_sub(1).leading_zeros();
    needed.clamp(23, 27)
}

/// The exact bytes of `porepatch-store.json` for a store of `encoding` (SPEC.md §2.2).
fn config_bytes(encoding: Encoding) -> String {
    format!(
        "{{\"encoding\":\"{}\",\"format\":\"{STORE_FORMAT}\"}}\n",
        encoding.as_str()
    )
}

/// What a ref must hold for an update to go ahead (compare-and-swap).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RefExpect {
    /// Overwrite whatever is there.
    Any,
    /// The ref must not exist yet.
    Absent,
    /// The ref must currently hold this version.
    Is(VersionId),
}

/// Parses and checks the bytes of `porepatch-store.json` (SPEC.md §2.2); `origin` names the file
/// in errors.
fn parse_config(bytes: &[u8], origin: &Path) -> Result<Encoding> {
    let bad = |reason: String| Error::InvalidStore {
        path: origin.parent().unwrap_or(origin).to_path_buf(),
        reason,
    };
    let value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| bad(format!("{CONFIG_FILE}: {e}")))?;
    let format = value.get("format").and_then(|v| v.as_str()).unwrap_or("");
    if format != STORE_FORMAT {
        return Err(bad(format!(
            "{CONFIG_FILE}: format {format:?}, this reader supports {STORE_FORMAT:?}"
        )));
    }
    let enc_text = value.get("encoding").and_then(|v| v.as_str()).unwrap_or("");
    let encoding = Encoding::parse(enc_text).ok_or_else(|| {
        bad(format!(
            "{CONFIG_FILE}: encoding {enc_text:?} is not raw|zstd"
        ))
    })?;
    let expected = config_bytes(encoding);
    if bytes != expected.as_bytes() {
        return Err(bad(format!(
            "{CONFIG_FILE} must be exactly {expected:?} (SPEC.md §2.2: no other members, no whitespace, one newline)"
        )));
    }
    Ok(encoding)
}

/// Checks bytes read for object `id`: `size` against the declared size (when there is one),
/// then `actual`, their hash, against the id.
fn check_content(
    id: &ObjectId,
    kind: &str,
    expected: Option<u64>,
    size: u64,
    actual: ObjectId,
) -> Result<()> {
    if let Some(e) = expected.filter(|&e| e != size) {
        return Err(Error::SizeMismatch {
            id: id.to_hex(),
            kind: kind.to_string(),
            expected: e,
            actual: size,
        });
    }
    if actual != *id {
        return Err(Error::HashMismatch {
            id: id.to_hex(),
            kind: kind.to_string(),
            actual: actual.to_hex(),
        });
    }
    Ok(())
}

/// A PorePatch store: a local directory, or a remote object store read through a local cache.
#[derive(Debug, Clone)]
pub struct Store {
    /// The store directory; for a remote store, its local work directory (temp files of
    /// uploads, the build cache, the writers' lock) under the cache directory.
    root: PathBuf,
    encoding: Encoding,
    remote: Option<Arc<RemoteParts>>,
}

/// A local file holding an object's raw bytes, for memory mapping: the object file of a local
/// raw store, or a cache entry, pinned against eviction for as long as this value lives.
#[derive(Debug)]
pub struct LocalObject {
    path: PathBuf,
    pin: Option<CachedObject>,
}

impl LocalObject {
    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// True when the file is a cache entry this value pins (a remote store's object).
    pub fn is_pinned(&self) -> bool {
        self.pin.is_some()
    }
}

impl Store {
    /// Creates a store at `path` (the directory may exist but must not hold another store with a
    /// different encoding). Re-creating an existing store with the same encoding opens it. A
    /// remote URL is created with the default [`StoreOptions`].
    pub fn create(path: impl AsRef<Path>, encoding: Encoding) -> Result<Store> {
        Store::create_with(path, encoding, &StoreOptions::default())
    }

    /// [`Store::create`] with options (for remote stores: backend settings and the cache).
    pub fn create_with(
        path: impl AsRef<Path>,
        encoding: Encoding,
        options: &StoreOptions,
    ) -> Result<Store> {
        let root = match Location::from_path(path.as_ref())? {
            Location::Remote(url) => {
                let store = Store::open_remote(&url, options, Some(encoding), true)?;
                // Invariant: with `create`, open_remote writes the configuration when absent.
                return Ok(store.expect("open_remote creates a missing store"));
            }
            Location::Local(root) => root,
        };
        if root.join(CONFIG_FILE).exists() {
            let store = Store::open(&root)?;
            if store.encoding != encoding {
                return Err(Error::InvalidStore {
                    path: root,
                    reason: format!(
                        "already a store with encoding {:?}, asked for {:?}",
                        store.encoding.as_str(),
                        encoding.as_str()
                    ),
                });
            }
            return Ok(store);
        }
        for dir in ["objects", "refs", "tmp", "cache"] {
            let d = root.join(dir);
            fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
        }
        let config = config_bytes(encoding);
        fsutil::write_atomic(
            &root.join("tmp"),
            &root.join(CONFIG_FILE),
            config.as_bytes(),
        )?;
        Ok(Store {
            root,
            encoding,
            remote: None,
        })
    }

    /// Opens an existing store: a directory path, a `file://` URL, or a remote URL (`s3://`,
    /// `gs://`, `az://`, `http(s)://`, `memory://`) with the default [`StoreOptions`] (backend
    /// settings from the environment, cache under `$XDG_CACHE_HOME/porepatch`).
    pub fn open(path_or_url: impl AsRef<Path>) -> Result<Store> {
        Store::open_with(path_or_url, &StoreOptions::default())
    }

    /// [`Store::open`] with options.
    pub fn open_with(path_or_url: impl AsRef<Path>, options: &StoreOptions) -> Result<Store> {
        let given = path_or_url.as_ref();
        Store::open_if_exists(given, options)?.ok_or_else(|| Error::InvalidStore {
            path: given.to_path_buf(),
            reason: format!("{CONFIG_FILE} not found (create the store first, e.g. by a push)"),
        })
    }

    /// Opens the store at a path or URL, or `None` when there is no store there (no
    /// `porepatch-store.json`; anything else wrong with it is an error).
    pub fn open_if_exists(
        path_or_url: impl AsRef<Path>,
        options: &StoreOptions,
    ) -> Result<Option<Store>> {
        let root = match Location::from_path(path_or_url.as_ref())? {
            Location::Remote(url) => return Store::open_remote(&url, options, None, false),
            Location::Local(root) => root,
        };
        let config_path = root.join(CONFIG_FILE);
        let bytes = match fsutil::read_at_most(&config_path, MAX_CONFIG_BYTES) {
            Ok(b) => b,
            Err(e) if is_not_found(&e) => return Ok(None),
            Err(e) => return Err(Error::io(&config_path, e)),
        };
        let encoding = parse_config(&bytes, &config_path)?;
        Ok(Some(Store {
            root,
            encoding,
            remote: None,
        }))
    }

    /// Opens the store at a path or URL, creating it when absent: `raw` for a directory
    /// (readers map it in place), `zstd` for a remote store (objects cross the network
    /// compressed). An existing store keeps its encoding.
    pub fn open_or_create_with(
        path_or_url: impl AsRef<Path>,
        options: &StoreOptions,
    ) -> Result<Store> {
        let given = path_or_url.as_ref();
        match Location::from_path(given)? {
            Location::Remote(url) => {
                let store = Store::open_remote(&url, options, Some(Encoding::Zstd), false)?;
                // Invariant: with `create`, open_remote writes the configuration when absent.
                Ok(store.expect("open_remote creates a missing store"))
            }
            Location::Local(_) => match Store::open_if_exists(given, options)? {
                Some(store) => Ok(store),
                None => Store::create_with(given, Encoding::Raw, options),
            },
        }
    }

    /// Opens the store at `path`, creating it if none exists ([`Store::open_or_create_with`]
    /// with the default options).
    pub fn open_or_create(path: impl AsRef<Path>) -> Result<Store> {
        Store::open_or_create_with(path, &StoreOptions::default())
    }

    /// The store's directory; for a remote store, its local work directory (under the cache
    /// directory).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Where the store is, as a user would type it: its directory or its URL.
    pub fn location(&self) -> String {
        match self.remote_parts() {
            Some(r) => r.remote.location().to_string(),
            None => self.root.display().to_string(),
        }
    }

    /// Requests this handle (and its clones) made to a remote store so far: a multipart upload
    /// counts once. `None` for a local store.
    pub fn remote_requests(&self) -> Option<u64> {
        self.remote_parts()
            .map(|r| r.remote.requests.load(std::sync::atomic::Ordering::Relaxed))
    }

    /// True for a remote store.
    pub fn is_remote(&self) -> bool {
        self.remote.is_some()
    }

    /// The object cache a remote store reads through (`None` for a local store).
    pub fn cache(&self) -> Option<&Cache> {
        self.remote_parts().map(|r| &r.cache)
    }

    /// The store as named in errors (its directory or URL).
    pub(crate) fn origin(&self) -> PathBuf {
        PathBuf::from(self.location())
    }

    /// How objects are kept.
    pub fn encoding(&self) -> Encoding {
        self.encoding
    }

    pub(crate) fn tmp_dir(&self) -> PathBuf {
        self.root.join("tmp")
    }

    /// Where object `id` lives (whether or not it exists).
    pub fn object_path(&self, id: &ObjectId) -> PathBuf {
        let hex = id.to_hex();
        self.root.join("objects").join(&hex[..2]).join(&hex[2..])
    }

    fn cache_path(&self, id: &ObjectId) -> PathBuf {
        let hex = id.to_hex();
        self.root.join("cache").join(&hex[..2]).join(&hex[2..])
    }

    /// True if the store holds object `id`. A remote store that cannot be reached answers
    /// false; [`Store::has`] returns the error instead.
    pub fn contains(&self, id: &ObjectId) -> bool {
        self.has(id).unwrap_or(false)
    }

    /// True if the store holds object `id` (a `HEAD` request on a remote store).
    pub fn has(&self, id: &ObjectId) -> Result<bool> {
        match self.remote_parts() {
            Some(r) => self.remote_contains(r, id),
            None => Ok(self.object_path(id).is_file()),
        }
    }

    /// Takes the store lock shared, waiting while `gc` runs. Everything that writes into `tmp/`
    /// or leaves objects unreferenced for a while holds it, so `gc` never deletes a temp file in
    /// use or a version about to get its ref. Released when the file drops.
    pub(crate) fn lock_shared(&self) -> Result<File> {
        let path = self.root.join("lock");
        let file = fsutil::lock_file(&path)?;
        file.lock_shared().map_err(|e| Error::io(&path, e))?;
        Ok(file)
    }

    /// Takes the store lock exclusively without waiting (for `gc`).
    pub(crate) fn lock_exclusive(&self) -> Result<File> {
        let path = self.root.join("lock");
        let file = fsutil::lock_file(&path)?;
        match file.try_lock() {
            Ok(()) => Ok(file),
            Err(std::fs::TryLockError::WouldBlock) => Err(Error::StoreBusy {
                path: self.root.clone(),
                reason: "a writer or reader holds the store lock (gc needs the store to itself)"
                    .into(),
            }),
            Err(std::fs::TryLockError::Error(e)) => Err(Error::io(path, e)),
        }
    }

    /// Stores `bytes` as an object of `kind`. Re-putting an existing object is a no-op.
    pub fn put(&self, kind: ObjectKind, bytes: &[u8]) -> Result<ObjectRef> {
        self.put_with(kind, &mut |w: &mut dyn Write| {
            w.write_all(bytes).map_err(|e| Error::io(OBJECT_STREAM, e))
        })
    }

    /// Stores the bytes `write` produces, streamed to a temp file (hashed on the way, compressed
    /// in a zstd store), then renamed into place once complete and synced. An I/O error `write`
    /// reports on the path [`OBJECT_STREAM`] is reported on the temp file instead.
    pub fn put_with(
        &self,
        kind: ObjectKind,
        write: &mut dyn FnMut(&mut dyn Write) -> Result<()>,
    ) -> Result<ObjectRef> {
        self.put_inner(kind, None, write)
    }

    /// [`Store::put_with`] for bytes that must hash to `expected` (a copy from another store
    /// that found this store without the object): bytes that do not are refused before
    /// anything is published, and a remote store is not asked again whether it holds it.
    pub fn put_expecting(
        &self,
        kind: ObjectKind,
        expected: &ObjectId,
        write: &mut dyn FnMut(&mut dyn Write) -> Result<()>,
    ) -> Result<ObjectRef> {
        self.put_inner(kind, Some(expected), write)
    }

    fn put_inner(
        &self,
        kind: ObjectKind,
        expected: Option<&ObjectId>,
        write: &mut dyn FnMut(&mut dyn Write) -> Result<()>,
    ) -> Result<ObjectRef> {
        let _lock = self.lock_shared()?;
        let temp = temp_path(&self.tmp_dir(), "obj");
        let result = self.write_temp_object(&temp, write).map_err(|e| match e {
            Error::Io { path, source } if path == Path::new(OBJECT_STREAM) => {
                Error::io(&temp, source)
            }
            other => other,
        });
        let (hash, raw_size) = match result {
            Ok(v) => v,
            Err(e) => {
                let _ = fs::remove_file(&temp);
                return Err(e);
            }
        };
        let id = ObjectId::from_hash(hash);
        if let Some(want) = expected.filter(|&want| *want != id) {
            let _ = fs::remove_file(&temp);
            return Err(Error::HashMismatch {
                id: want.to_hex(),
                kind: kind.to_string(),
                actual: id.to_hex(),
            });
        }
        if let Some(r) = self.remote_parts() {
            let sent = self.remote_publish(r, &temp, &id, expected.is_none());
            let _ = fs::remove_file(&temp);
            sent?;
            return Ok(ObjectRef { id, kind, raw_size });
        }
        let target = self.object_path(&id);
        let already = match (self.encoding, fs::metadata(&target)) {
            // A raw object of the wrong size is damaged: replace it with the good bytes.
            (Encoding::Raw, Ok(m)) => m.len() == raw_size,
            (Encoding::Zstd, Ok(_)) => true,
            (_, Err(_)) => false,
        };
        if already {
            let _ = fs::remove_file(&temp);
        } else {
            fsutil::publish(&temp, &target)?;
        }
        Ok(ObjectRef { id, kind, raw_size })
    }

    fn write_temp_object(
        &self,
        temp: &Path,
        write: &mut dyn FnMut(&mut dyn Write) -> Result<()>,
    ) -> Result<(blake3::Hash, u64)> {
        let file = fsutil::create_new(temp)?;
        let buffered = BufWriter::with_capacity(1 << 20, file);
        let io = |e| Error::io(temp, e);
        let (file, hash, size) = match self.encoding {
            Encoding::Raw => {
                let mut w = fsutil::HashingWriter::new(buffered);
                write(&mut w)?;
                let (buffered, hash, size) = w.finish();
                (
                    buffered.into_inner().map_err(|e| io(e.into_error()))?,
                    hash,
                    size,
                )
            }
            Encoding::Zstd => {
                let encoder = zstd::Encoder::new(buffered, ZSTD_LEVEL).map_err(io)?;
                let mut w = fsutil::HashingWriter::new(encoder);
                write(&mut w)?;
                let (encoder, hash, size) = w.finish();
                let buffered = encoder.finish().map_err(io)?;
                (
                    buffered.into_inner().map_err(|e| io(e.into_error()))?,
                    hash,
                    size,
                )
            }
        };
        // A remote store's temp file only feeds an upload and is deleted after it: durability
        // is the backend's. A local one becomes the object by rename, so it must be on disk.
        if !self.is_remote() {
            fsutil::sync_file(&file, temp)?;
        }
        Ok((hash, size))
    }

    /// Opens a reader over the decoded bytes of object `id`, of at most `bound` bytes (which
    /// caps the zstd window the decoder may allocate).
    fn raw_reader(
        &self,
        id: &ObjectId,
        kind: &str,
        bound: u64,
    ) -> Result<(Box<dyn Read>, PathBuf)> {
        let path = self.object_path(id);
        let file = File::open(&path).map_err(|e| {
            if is_not_found(&e) {
                Error::ObjectMissing {
                    id: id.to_hex(),
                    kind: kind.to_string(),
                    store: self.origin(),
                }
            } else {
                Error::io(&path, e)
            }
        })?;
        let reader: Box<dyn Read> = match self.encoding {
            Encoding::Raw => Box::new(file),
            Encoding::Zstd => {
                let mut decoder = zstd::Decoder::new(file).map_err(|e| Error::io(&path, e))?;
                decoder
                    .window_log_max(zstd_window_log(bound))
                    .map_err(|e| Error::io(&path, e))?;
                Box::new(decoder)
            }
        };
        Ok((reader, path))
    }

    /// Copies object `id` into `out`, never decoding more than `expected` (or `limit` when the
    /// size is unknown) bytes, and checks size and hash. Returns the raw size.
    fn copy_verified(
        &self,
        id: &ObjectId,
        kind: &str,
        expected: Option<u64>,
        limit: u64,
        out: &mut dyn Write,
    ) -> Result<u64> {
        let bound = expected.unwrap_or(limit);
        let (reader, path) = self.raw_reader(id, kind, bound)?;
        let mut limited = reader.take(bound.saturating_add(1));
        let mut hashing = fsutil::HashingWriter::new(out);
        let copied =
            std::io::copy(&mut limited, &mut hashing).map_err(|e| match self.encoding {
                _ if e.kind() == std::io::ErrorKind::OutOfMemory => Error::io(&path, e),
                Encoding::Zstd => Error::BadCompression {
                    id: id.to_hex(),
                    path: path.clone(),
                    reason: format!("not a valid zstd frame: {e}"),
                },
                Encoding::Raw => Error::io(&path, e),
            })?;
        let (_, hash, _) = hashing.finish();
        if copied > bound {
            return Err(match (self.encoding, expected) {
                (Encoding::Zstd, _) => Error::BadCompression {
                    id: id.to_hex(),
                    path,
                    reason: format!(
                        "decodes to more than the declared {bound} bytes (stopped there)"
                    ),
                },
                (Encoding::Raw, Some(e)) => Error::SizeMismatch {
                    id: id.to_hex(),
                    kind: kind.to_string(),
                    expected: e,
                    actual: copied,
                },
                (Encoding::Raw, None) => Error::input(
                    format!("{kind} object {id}"),
                    format!("more than {bound} bytes"),
                    "exceeds the size limit for this kind",
                ),
            });
        }
        check_content(id, kind, expected, copied, ObjectId::from_hash(hash))?;
        Ok(copied)
    }

    /// Streams object `id`'s raw bytes (`raw_size` of them) into `out`, checking the size and,
    /// for a local store, the hash on the way (a remote object's hash is checked by whoever
    /// consumes the stream: the cache, or the destination of a transfer).
    pub fn copy_raw(
        &self,
        id: &ObjectId,
        kind: ObjectKind,
        raw_size: u64,
        out: &mut dyn Write,
    ) -> Result<()> {
        match self.remote_parts() {
            Some(r) => self.fetch_raw(r, id, kind.as_str(), raw_size, out),
            None => self
                .copy_verified(id, kind.as_str(), Some(raw_size), raw_size, out)
                .map(|_| ()),
        }
    }

    /// Checks what the store now holds for object `id`: a local store re-reads and re-hashes
    /// it; a remote store checked the uploaded size when the object was written.
    pub fn check_stored(&self, id: &ObjectId, kind: ObjectKind, raw_size: u64) -> Result<()> {
        if self.is_remote() {
            return Ok(());
        }
        match self.encoding {
            Encoding::Raw => self
                .check_raw_file(
                    &self.object_path(id),
                    id,
                    kind.as_str(),
                    Some(raw_size),
                    true,
                )
                .map(|_| ()),
            Encoding::Zstd => self
                .copy_verified(
                    id,
                    kind.as_str(),
                    Some(raw_size),
                    raw_size,
                    &mut std::io::sink(),
                )
                .map(|_| ()),
        }
    }

    /// Reads an object's raw bytes, hash-verified. `expected_size` is the manifest's raw size
    /// (also the decompression bound); without it the bound is `limit`. A declared size above
    /// `limit`, or one the object file contradicts (raw store), is refused before anything is
    /// allocated; memory then grows only with bytes actually read, fallibly.
    pub fn get(
        &self,
        id: &ObjectId,
        kind: ObjectKind,
        expected_size: Option<u64>,
        limit: u64,
    ) -> Result<Vec<u8>> {
        if let Some(declared) = expected_size.filter(|&e| e > limit) {
            return Err(Error::LimitExceeded {
                what: format!("{kind} object {id}: declared raw_size"),
                value: declared,
                limit,
            });
        }
        if let Some(r) = self.remote_parts() {
            // Small objects are hashed on every read: cheap next to decoding them.
            return match expected_size {
                Some(size) => {
                    let entry = self.remote_cached(r, id, kind.as_str(), size, true)?;
                    entry.read_all()
                }
                None => self.remote_get_unsized(r, id, kind, limit),
            };
        }
        let bound = expected_size.unwrap_or(limit);
        let first = match self.encoding {
            Encoding::Raw => {
                let path = self.object_path(id);
                let len = self.check_raw_file(&path, id, kind.as_str(), expected_size, false)?;
                if len > bound {
                    return Err(Error::LimitExceeded {
                        what: format!("{kind} object {id} ({})", path.display()),
                        value: len,
                        limit: bound,
                    });
                }
                len
            }
            // The decoded size is only known by decoding; start small.
            Encoding::Zstd => bound.min(1 << 20),
        };
        let mut out = fsutil::FallibleVec::with_capacity(first as usize)
            .map_err(|e| Error::io(self.object_path(id), e))?;
        self.copy_verified(id, kind.as_str(), expected_size, limit, &mut out)?;
        Ok(out.into_inner())
    }

    /// A local file holding the raw bytes of `obj`, for memory mapping.
    ///
    /// Raw store: the object file itself, size-checked; with `verify`, also hash-checked.
    /// Zstd store: a copy materialized into `cache/` (hash-verified when made, re-hashed on every
    /// call, and rebuilt from the object when damaged).
    /// Remote store: an entry of the [`Cache`], fetched and hash-verified on a miss, size-checked
    /// (with `verify`, hash-checked) on a hit, and pinned against eviction while the returned
    /// value lives.
    pub fn raw_file(&self, obj: &ObjectRef, verify: bool) -> Result<LocalObject> {
        if let Some(r) = self.remote_parts() {
            let entry = self.remote_cached(r, &obj.id, obj.kind.as_str(), obj.raw_size, verify)?;
            return Ok(LocalObject {
                path: entry.path().to_path_buf(),
                pin: Some(entry),
            });
        }
        let path = match self.encoding {
            Encoding::Raw => self.object_path(&obj.id),
            Encoding::Zstd => {
                return Ok(LocalObject {
                    path: self.cached_copy(obj)?,
                    pin: None,
                })
            }
        };
        self.check_raw_file(
            &path,
            &obj.id,
            obj.kind.as_str(),
            Some(obj.raw_size),
            verify,
        )?;
        Ok(LocalObject { path, pin: None })
    }

    /// The `cache/` copy of a zstd store's object: a cache entry is derived data that anything
    /// may have damaged since it was written, so it is re-hashed before use, and a bad one is
    /// rebuilt from the object, never served (SPEC.md §2.3).
    fn cached_copy(&self, obj: &ObjectRef) -> Result<PathBuf> {
        let cached = self.cache_path(&obj.id);
        if cached.is_file() {
            let kind = obj.kind.as_str();
            match self.check_raw_file(&cached, &obj.id, kind, Some(obj.raw_size), true) {
                Ok(_) => return Ok(cached),
                Err(Error::HashMismatch { .. } | Error::SizeMismatch { .. }) => {
                    // Another reader may have removed it first.
                    match fs::remove_file(&cached) {
                        Err(e) if !fsutil::is_not_found(&e) => return Err(Error::io(&cached, e)),
                        _ => {}
                    }
                }
                Err(other) => return Err(other),
            }
        }
        // Materializing verifies the hash of every byte it writes.
        self.materialize(obj, &cached)?;
        Ok(cached)
    }

    fn materialize(&self, obj: &ObjectRef, target: &Path) -> Result<()> {
        let _lock = self.lock_shared()?;
        let temp = temp_path(&self.tmp_dir(), "cache");
        let result = (|| {
            let file = fsutil::create_new(&temp)?;
            let mut w = BufWriter::with_capacity(1 << 20, file);
            self.copy_verified(
                &obj.id,
                obj.kind.as_str(),
                Some(obj.raw_size),
                obj.raw_size,
                &mut w,
            )?;
            let file = w
                .into_inner()
                .map_err(|e| Error::io(&temp, e.into_error()))?;
            fsutil::sync_file(&file, &temp)?;
            fsutil::publish(&temp, target)
        })();
        if result.is_err() {
            let _ = fs::remove_file(&temp);
        }
        result
    }

    /// Loads and validates a manifest.
    pub fn manifest(&self, id: &VersionId) -> Result<Manifest> {
        let bytes = self.get(id, ObjectKind::Manifest, None, MAX_MANIFEST_BYTES)?;
        Manifest::from_json(&id.to_hex(), &bytes)
    }

    /// Stores a manifest in canonical form; its id is the version id.
    pub fn put_manifest(&self, manifest: &Manifest) -> Result<VersionId> {
        let bytes = manifest.to_canonical_json()?;
        Ok(self.put(ObjectKind::Manifest, &bytes)?.id)
    }
}
