//! The remote half of [`Store`] (SPEC.md §2.8): the same layout under a URL prefix, objects read
//! through the verified [`Cache`], refs moved by the backend's conditional writes.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::location::StoreOptions;
use super::remote::{connect, retried, Meta, Remote, Written, FETCH_ATTEMPTS};
use super::{check_content, RefExpect, MAX_CONFIG_BYTES};
use super::{
    config_bytes, fsutil, parse_config, Cache, CachedObject, Encoding, Store, CONFIG_FILE,
};
use crate::error::{Error, Result};
use crate::format::{ObjectId, ObjectKind, VersionId};

/// A remote store's connection and the local cache it reads through.
#[derive(Debug)]
pub(crate) struct RemoteParts {
    pub(crate) remote: Remote,
    pub(crate) cache: Cache,
}

/// The key of object `id`: `objects/<2 hex>/<62 hex>`.
pub(crate) fn object_key(id: &ObjectId) -> String {
    let hex = id.to_hex();
    format!("objects/{}/{}", &hex[..2], &hex[2..])
}

/// Most bytes a well-formed stored object of `raw_size` raw bytes can take: the raw size, or
/// zstd's worst-case bound for incompressible data (so a hostile server cannot stream forever).
pub(crate) fn stored_bound(encoding: Encoding, raw_size: u64) -> u64 {
    match encoding {
        Encoding::Raw => raw_size,
        Encoding::Zstd => raw_size
            .saturating_add(raw_size / 128)
            .saturating_add(1 << 16),
    }
}

/// The most keys a remote listing of `prefix` may hold (SPEC.md §2.8): refs 2^16, build records
/// 2^20, objects 2^22 (a 64 TiB store of 16 MiB objects). Beyond that, a listing is refused
/// rather than held: a hostile server could page it for ever.
pub(super) fn listing_limit(prefix: &str) -> usize {
    match prefix {
        "refs" => 1 << 16,
        "objects" => 1 << 22,
        _ => 1 << 20,
    }
}

impl Store {
    /// Connects to the store at `url`; with `create`, writes its configuration when absent (and
    /// with `exact`, refuses an existing store of another encoding). `None`: no store there.
    pub(super) fn open_remote(
        url: &url::Url,
        options: &StoreOptions,
        create: Option<Encoding>,
        exact: bool,
    ) -> Result<Option<Store>> {
        let remote = connect(url, &options.settings)?;
        let cache_dir = options.resolved_cache_dir()?;
        let cache = Cache::open(&cache_dir, options.cache_limit)?;
        // The local work directory: temp files of uploads, the build cache, the writers' lock.
        let tag = &ObjectId::of(remote.location().as_bytes()).to_hex()[..16];
        let root = cache_dir.join("stores").join(tag);
        let tmp = root.join("tmp");
        std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
        // Uploads stage their objects here (`Store::put_inner`); a crashed upload's file would
        // stay for ever.
        fsutil::remove_dead_temps(&tmp, "obj")?;
        let origin = PathBuf::from(format!("{}/{CONFIG_FILE}", remote.location()));
        let read_config = || remote.get_small(CONFIG_FILE, MAX_CONFIG_BYTES as u64);
        let mut config = read_config()?;
        if let (None, Some(encoding)) = (&config, create) {
            if remote.backend.read_only() {
                return Err(Error::Unsupported {
                    store: remote.location().into(),
                    op: "create a store",
                    reason: "http(s):// stores are read-only".into(),
                });
            }
            // Two creators racing: one writes, the other reads what the winner wrote. A
            // conditional write is not retried by the backend: one that failed in flight is
            // settled by reading the file again.
            let mut attempt = 0;
            while config.is_none() {
                attempt += 1;
                match remote.put_if(CONFIG_FILE, config_bytes(encoding).into_bytes(), None) {
                    Err(Error::Remote { .. }) if attempt < FETCH_ATTEMPTS => {}
                    Err(e) => return Err(e),
                    Ok(_) => {}
                }
                config = read_config()?;
            }
        }
        let Some((bytes, _)) = config else {
            return Ok(None);
        };
        let encoding = parse_config(&bytes, &origin)?;
        if let Some(asked) = create.filter(|&e| exact && e != encoding) {
            return Err(Error::InvalidStore {
                path: PathBuf::from(remote.location()),
                reason: format!(
                    "already a store with encoding {:?}, asked for {:?}",
                    encoding.as_str(),
                    asked.as_str()
                ),
            });
        }
        Ok(Some(Store {
            root,
            encoding,
            remote: Some(Arc::new(RemoteParts { remote, cache })),
        }))
    }

    pub(super) fn remote_parts(&self) -> Option<&RemoteParts> {
        self.remote.as_deref()
    }

    /// Lists keys under `prefix` (at most [`listing_limit`] of them); a plain HTTP server has no
    /// listing, which is said plainly.
    pub(super) fn remote_list(&self, r: &RemoteParts, prefix: &str) -> Result<Vec<Meta>> {
        if r.remote.backend.read_only() {
            return Err(Error::Unsupported {
                store: r.remote.location().into(),
                op: "list keys",
                reason: format!(
                    "an http(s):// server has no listing of {prefix}/: name the refs (e.g. `info URL REF`, `clone URL DIR REF`)"
                ),
            });
        }
        r.remote.list(prefix, listing_limit(prefix))
    }

    pub(super) fn writable(&self, r: &RemoteParts, op: &'static str) -> Result<()> {
        if r.remote.backend.read_only() {
            return Err(Error::Unsupported {
                store: r.remote.location().into(),
                op,
                reason: "http(s):// stores are read-only (publish to the bucket behind them)"
                    .into(),
            });
        }
        Ok(())
    }

    /// Streams the raw bytes of remote object `id` into `out` (decoding a zstd store's frame),
    /// reading at most what a well-formed object of `raw_size` can take.
    pub(super) fn fetch_raw(
        &self,
        r: &RemoteParts,
        id: &ObjectId,
        kind: &str,
        raw_size: u64,
        out: &mut dyn Write,
    ) -> Result<()> {
        let key = object_key(id);
        let limit = stored_bound(self.encoding, raw_size);
        let found = match self.encoding {
            Encoding::Raw => r.remote.download(&key, limit, out)?,
            Encoding::Zstd => {
                let decoder_error = |e| Error::io(format!("<zstd decoder for {key}>"), e);
                let mut decoder = zstd::stream::write::Decoder::new(out).map_err(decoder_error)?;
                decoder
                    .window_log_max(super::zstd_window_log(raw_size))
                    .map_err(decoder_error)?;
                let found = r.remote.download(&key, limit, &mut decoder)?;
                decoder.flush().map_err(|e| Error::BadCompression {
                    id: id.to_hex(),
                    path: PathBuf::from(format!("{}/{key}", r.remote.location())),
                    reason: e.to_string(),
                })?;
                found
            }
        };
        match found {
            Some(_) => Ok(()),
            None => Err(Error::ObjectMissing {
                id: id.to_hex(),
                kind: kind.to_string(),
                store: PathBuf::from(r.remote.location()),
            }),
        }
    }

    /// The cache entry of remote object `obj` (fetched and verified on a miss), pinned.
    pub(super) fn remote_cached(
        &self,
        r: &RemoteParts,
        id: &ObjectId,
        kind: &str,
        raw_size: u64,
        verify: bool,
    ) -> Result<CachedObject> {
        let mut attempt = 0;
        loop {
            attempt += 1;
            let result = r.cache.get_or_fetch(id, raw_size, verify, |w| {
                self.fetch_raw(r, id, kind, raw_size, w)
            });
            match result {
                Err(
                    Error::Remote { .. } | Error::SizeMismatch { .. } | Error::HashMismatch { .. },
                ) if attempt < FETCH_ATTEMPTS => {}
                other => return other,
            }
        }
    }

    /// A small object of unknown size (a manifest), at most `limit` bytes, through the cache.
    pub(super) fn remote_get_unsized(
        &self,
        r: &RemoteParts,
        id: &ObjectId,
        kind: ObjectKind,
        limit: u64,
    ) -> Result<Vec<u8>> {
        r.cache.get_or_fetch_small(id, limit, || {
            retried(|| self.download_unsized(r, id, kind, limit))
        })
    }

    /// Downloads a small object whole, bounded by `limit`, and checks its hash.
    fn download_unsized(
        &self,
        r: &RemoteParts,
        id: &ObjectId,
        kind: ObjectKind,
        limit: u64,
    ) -> Result<Vec<u8>> {
        let mut bytes =
            fsutil::FallibleVec::with_capacity(0).map_err(|e| Error::io("<manifest buffer>", e))?;
        let mut capped = Capped {
            out: &mut bytes,
            left: limit,
        };
        self.fetch_raw(r, id, kind.as_str(), limit, &mut capped)?;
        let bytes = bytes.into_inner();
        let size = bytes.len() as u64;
        check_content(id, kind.as_str(), None, size, ObjectId::of(&bytes))?;
        Ok(bytes)
    }

    /// Streams remote object `id` through BLAKE3 (never into memory or the cache) and checks
    /// it; returns its raw size. `expected` is the declared raw size, else `limit` bounds it.
    pub(super) fn remote_rehash(
        &self,
        r: &RemoteParts,
        id: &ObjectId,
        kind: &str,
        expected: Option<u64>,
        limit: u64,
    ) -> Result<u64> {
        retried(|| self.rehash_once(r, id, kind, expected, limit))
    }

    fn rehash_once(
        &self,
        r: &RemoteParts,
        id: &ObjectId,
        kind: &str,
        expected: Option<u64>,
        limit: u64,
    ) -> Result<u64> {
        let bound = expected.unwrap_or(limit);
        let mut hashing = fsutil::HashingWriter::new(Capped {
            out: std::io::sink(),
            left: bound,
        });
        self.fetch_raw(r, id, kind, bound, &mut hashing)?;
        let (_, hash, size) = hashing.finish();
        check_content(id, kind, expected, size, ObjectId::from_hash(hash))?;
        Ok(size)
    }

    /// True if the remote holds object `id` (a `HEAD`).
    pub(super) fn remote_contains(&self, r: &RemoteParts, id: &ObjectId) -> Result<bool> {
        Ok(r.remote.head(&object_key(id))?.is_some())
    }

    /// Uploads a complete temp object file unless the remote already holds the object (asked
    /// only with `ask_first`), then checks that the remote holds exactly the bytes sent.
    /// Returns the bytes sent (0 when the object was already there).
    pub(super) fn remote_publish(
        &self,
        r: &RemoteParts,
        temp: &Path,
        id: &ObjectId,
        ask_first: bool,
    ) -> Result<u64> {
        self.writable(r, "write objects")?;
        let key = object_key(id);
        let size = std::fs::metadata(temp)
            .map_err(|e| Error::io(temp, e))?
            .len();
        if let Some(m) = ask_first
            .then(|| r.remote.head(&key))
            .transpose()?
            .flatten()
        {
            // The same key always holds the same bytes; a wrong size is a damaged copy.
            if m.size == size || self.encoding == Encoding::Zstd {
                return Ok(0);
            }
        }
        r.remote.upload_file(&key, temp, size)?;
        match r.remote.head(&key)? {
            Some(m) if m.size == size => Ok(size),
            found => Err(Error::Remote {
                store: r.remote.location().into(),
                op: "verify upload",
                key,
                source: format!(
                    "sent {size} bytes, the store holds {}",
                    found.map_or("nothing".to_string(), |m| format!("{} bytes", m.size))
                )
                .into(),
            }),
        }
    }

    fn remote_ref(&self, r: &RemoteParts, name: &str) -> Result<Option<(VersionId, Meta)>> {
        let key = format!("refs/{name}");
        let Some((bytes, meta)) = r
            .remote
            .get_small(&key, super::refs::REF_BYTES as u64 + 1)?
        else {
            return Ok(None);
        };
        let origin = PathBuf::from(format!("{}/{key}", r.remote.location()));
        Ok(Some((super::refs::parse_ref(&bytes, &origin)?, meta)))
    }

    pub(super) fn remote_read_ref(&self, r: &RemoteParts, name: &str) -> Result<Option<VersionId>> {
        Ok(self.remote_ref(r, name)?.map(|(id, _)| id))
    }

    pub(super) fn remote_refs(&self, r: &RemoteParts) -> Result<Vec<(String, VersionId)>> {
        let mut out = Vec::new();
        for meta in self.remote_list(r, "refs")? {
            let Some(name) = meta.key.strip_prefix("refs/") else {
                continue;
            };
            if super::check_ref_name(name).is_err() {
                continue;
            }
            if let Some(id) = self.remote_read_ref(r, name)? {
                out.push((name.to_string(), id));
            }
        }
        out.sort();
        Ok(out)
    }

    /// Compare-and-swap on a remote ref: read it with its version token, check `expect`, then
    /// write conditionally on that token (create-if-absent when it was absent). A writer that
    /// lost the race gets [`Error::RefConflict`] naming the value that won.
    pub(super) fn remote_set_ref(
        &self,
        r: &RemoteParts,
        name: &str,
        version: &VersionId,
        expect: RefExpect,
    ) -> Result<()> {
        self.writable(r, "move refs")?;
        let key = format!("refs/{name}");
        let show = |v: Option<VersionId>| v.map_or("<absent>".to_string(), |v| v.to_hex());
        let expected = match expect {
            RefExpect::Is(v) => v.to_hex(),
            _ => "<absent>".into(),
        };
        // `Any` retries a lost race (it overwrites whatever is there); the others report it. A
        // write whose outcome is unknown (the connection failed after sending it) is settled by
        // reading the ref again: holding `version` means it went through.
        let mut last_error = None;
        for _ in 0..16 {
            let current = self.remote_ref(r, name)?;
            let value = current.as_ref().map(|(v, _)| *v);
            if last_error.is_some() && value == Some(*version) {
                return Ok(());
            }
            let ok = match expect {
                RefExpect::Any => true,
                RefExpect::Absent => value.is_none(),
                RefExpect::Is(v) => value == Some(v),
            };
            if !ok {
                return Err(Error::RefConflict {
                    name: name.into(),
                    expected,
                    found: show(value),
                });
            }
            let token = current.as_ref().map(|(_, m)| &m.version);
            if token.is_some_and(|t| t.e_tag.is_none() && t.version.is_none()) {
                return Err(Error::Unsupported {
                    store: r.remote.location().into(),
                    op: "move refs",
                    reason: "the backend returned no ETag or version for the ref, so it cannot be swapped safely".into(),
                });
            }
            let bytes = format!("{version}\n").into_bytes();
            match r.remote.put_if(&key, bytes, token) {
                Ok(Written::Done) => return Ok(()),
                Ok(Written::Conflict) => {
                    let now = self.remote_read_ref(r, name)?;
                    if now == Some(*version) && last_error.is_some() {
                        return Ok(()); // our earlier, unconfirmed write won
                    }
                    if expect == RefExpect::Any {
                        continue;
                    }
                    return Err(Error::RefConflict {
                        name: name.into(),
                        expected,
                        found: format!("{} (another writer moved it first)", show(now)),
                    });
                }
                Err(e @ Error::Remote { .. }) => last_error = Some(e),
                Err(e) => return Err(e),
            }
        }
        if let Some(e) = last_error {
            return Err(e);
        }
        Err(Error::RefConflict {
            name: name.into(),
            expected,
            found: "a value that kept changing (16 attempts)".into(),
        })
    }
}

/// Passes at most `left` bytes on to `out` and refuses more (a decompression bound).
pub(super) struct Capped<W: Write> {
    pub(super) out: W,
    pub(super) left: u64,
}

impl<W: Write> Write for Capped<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if buf.len() as u64 > self.left {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "object larger than the limit for its kind",
            ));
        }
        self.left -= buf.len() as u64;
        self.out.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}
