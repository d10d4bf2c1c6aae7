//! A synchronous face over `object_store` (which is async only): the crate owns one tokio
//! runtime per process and blocks on it at this boundary, so the library's API stays
//! synchronous. Keys are relative to the store's prefix (`objects/ab/cd…`, `refs/main`, …).

mod connect;
mod upload;

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use bytes::Bytes;
use futures::StreamExt;
use object_store::path::Path as KeyPath;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload, UpdateVersion};

pub(crate) use connect::connect;

use super::failpoint::Step;
use crate::error::{Error, Result};

/// Objects above the part size are uploaded in parts of this size (all but the last); smaller
/// ones in one request. S3 allows 10,000 parts (156 GiB at this size) and no part under 5 MiB.
pub(crate) const DEFAULT_PART_BYTES: usize = 16 << 20;
/// The smallest part S3 accepts.
pub(crate) const MIN_PART_BYTES: usize = 5 << 20;

/// Attempts of a download (SPEC.md §2.8): within one attempt the backend retries failed
/// requests and resumes a cut body with range requests (both within the `retries` budget); an
/// attempt that still fails, or whose bytes fail the size or hash check, is run again from the
/// start, this many times in all.
pub(crate) const FETCH_ATTEMPTS: usize = 3;

/// Runs `op` again (up to [`FETCH_ATTEMPTS`] in all) while it fails with a transient remote
/// error.
pub(crate) fn retried<T>(mut op: impl FnMut() -> Result<T>) -> Result<T> {
    let mut attempt = 1;
    loop {
        match op() {
            Err(Error::Remote { .. }) if attempt < FETCH_ATTEMPTS => attempt += 1,
            other => return other,
        }
    }
}

/// Which service a remote store is on (what it can do).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Backend {
    S3,
    Gcs,
    Azure,
    Http,
    Memory,
}

impl Backend {
    /// A plain HTTP server is read-only (`object_store` sends no conditional headers there).
    pub(crate) fn read_only(self) -> bool {
        self == Backend::Http
    }
}

/// What a `HEAD` says about a key.
#[derive(Clone, Debug)]
pub(crate) struct Meta {
    /// The key relative to the store's prefix.
    pub(crate) key: String,
    pub(crate) size: u64,
    /// The compare-and-swap token of the object's current content.
    pub(crate) version: UpdateVersion,
    pub(crate) last_modified: std::time::SystemTime,
}

/// The outcome of a conditional write.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Written {
    /// The write went through.
    Done,
    /// The precondition failed: the key exists (create) or changed (update).
    Conflict,
}

/// A connected remote store.
pub(crate) struct Remote {
    store: Arc<dyn ObjectStore>,
    prefix: KeyPath,
    location: String,
    pub(crate) backend: Backend,
    /// Objects transferred in parallel by push and pull.
    pub(crate) concurrency: usize,
    /// Multipart part size (bytes); objects up to this size go in one request.
    pub(crate) part_bytes: usize,
    /// Requests made (each call to the backend, before its own retries).
    pub(crate) requests: AtomicU64,
}

impl std::fmt::Debug for Remote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Remote")
            .field("location", &self.location)
            .field("backend", &self.backend)
            .finish()
    }
}

/// The process's runtime. A child forked from a process that had one (a DataLoader worker)
/// cannot use it (its threads did not survive the fork): it gets its own, and the parent's is
/// leaked rather than dropped, since dropping would wait for threads the child does not have.
fn runtime() -> Result<Arc<tokio::runtime::Runtime>> {
    static RUNTIME: crate::process::ProcessSlot<tokio::runtime::Runtime> = Mutex::new(None);
    crate::process::per_process(&RUNTIME, || {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("porepatch-io")
            .enable_all()
            .build()
            .map_err(|e| Error::io("<tokio runtime>", e))
    })
}

/// Installs the TLS provider every HTTP client needs, before the first client is built (an
/// application may have installed its own first; that one stays). ring rather than aws-lc-rs
/// keeps a cold build minutes shorter; it lacks only the post-quantum key exchange groups,
/// which S3, GCS and Azure do not require.
pub(crate) fn install_tls_provider() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let _ = provider.install_default();
    });
}

fn version_of(meta: &object_store::ObjectMeta) -> UpdateVersion {
    UpdateVersion {
        e_tag: meta.e_tag.clone(),
        version: meta.version.clone(),
    }
}

impl Remote {
    /// The store's URL, as shown in messages.
    pub(crate) fn location(&self) -> &str {
        &self.location
    }

    fn key(&self, rel: &str) -> KeyPath {
        rel.split('/')
            .filter(|p| !p.is_empty())
            .fold(self.prefix.clone(), |k, part| k.clone().join(part))
    }

    fn error(&self, op: &'static str, rel: &str, source: object_store::Error) -> Error {
        Error::Remote {
            store: self.location.clone(),
            op,
            key: rel.to_string(),
            source: Box::new(source),
        }
    }

    fn block_on<F: std::future::Future>(&self, future: F) -> Result<F::Output> {
        self.requests.fetch_add(1, Ordering::Relaxed);
        Ok(runtime()?.block_on(future))
    }

    /// Size and version of `rel`, or `None` when absent.
    pub(crate) fn head(&self, rel: &str) -> Result<Option<Meta>> {
        let key = self.key(rel);
        match self.block_on(self.store.head(&key))? {
            Ok(m) => Ok(Some(self.meta(&m))),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(self.error("head", rel, e)),
        }
    }

    fn meta(&self, m: &object_store::ObjectMeta) -> Meta {
        let full = m.location.as_ref();
        let base = self.prefix.as_ref();
        let key = full
            .strip_prefix(base)
            .unwrap_or(full)
            .trim_start_matches('/')
            .to_string();
        Meta {
            key,
            size: m.size,
            version: version_of(m),
            last_modified: m.last_modified.into(),
        }
    }

    /// Streams `rel` into `out`, refusing more than `limit` bytes (the stream is cut there, so a
    /// hostile server fills neither memory nor disk). `None` when absent.
    pub(crate) fn download(
        &self,
        rel: &str,
        limit: u64,
        out: &mut dyn Write,
    ) -> Result<Option<Meta>> {
        let key = self.key(rel);
        self.block_on(async {
            let got = match self.store.get(&key).await {
                Ok(g) => g,
                Err(object_store::Error::NotFound { .. }) => return Ok(None),
                Err(e) => return Err(self.error("get", rel, e)),
            };
            let meta = self.meta(&got.meta);
            if meta.size > limit {
                return Err(Error::LimitExceeded {
                    what: format!("{}/{rel}: object size", self.location),
                    value: meta.size,
                    limit,
                });
            }
            let mut stream = got.into_stream();
            let mut seen = 0u64;
            while let Some(chunk) = stream.next().await {
                let chunk = chunk.map_err(|e| self.error("get", rel, e))?;
                seen = seen.saturating_add(chunk.len() as u64);
                if seen > limit {
                    return Err(Error::LimitExceeded {
                        what: format!("{}/{rel}: bytes received", self.location),
                        value: seen,
                        limit,
                    });
                }
                out.write_all(&chunk)
                    .map_err(|e| Error::io(format!("<download of {rel}>"), e))?;
            }
            if seen != meta.size {
                return Err(Error::Remote {
                    store: self.location.clone(),
                    op: "get",
                    key: rel.to_string(),
                    source: format!("body ended after {seen} of {} bytes", meta.size).into(),
                });
            }
            Ok(Some(meta))
        })?
    }

    /// Reads a small object whole (at most `limit` bytes), with its version.
    pub(crate) fn get_small(&self, rel: &str, limit: u64) -> Result<Option<(Vec<u8>, Meta)>> {
        retried(|| {
            let mut out = Vec::new();
            Ok(self.download(rel, limit, &mut out)?.map(|m| (out, m)))
        })
    }

    /// Writes `bytes` at `rel` if it is absent, or if it still holds `expect` (compare and
    /// swap); `Conflict` when the precondition failed.
    pub(crate) fn put_if(
        &self,
        rel: &str,
        bytes: Vec<u8>,
        expect: Option<&UpdateVersion>,
    ) -> Result<Written> {
        let mode = match expect {
            None => PutMode::Create,
            Some(v) => PutMode::Update(v.clone()),
        };
        let opts = PutOptions {
            mode,
            ..PutOptions::default()
        };
        self.step(Step::RemoteCondPut, rel)?;
        let key = self.key(rel);
        let payload = PutPayload::from(Bytes::from(bytes));
        match self.block_on(self.store.put_opts(&key, payload, opts))? {
            Ok(_) => Ok(Written::Done),
            Err(object_store::Error::AlreadyExists { .. })
            | Err(object_store::Error::Precondition { .. }) => Ok(Written::Conflict),
            Err(e) => Err(self.error("conditional put", rel, e)),
        }
    }

    /// Writes `bytes` at `rel` unconditionally (one PUT: readers see the old or the new value).
    pub(crate) fn put(&self, rel: &str, bytes: Vec<u8>) -> Result<()> {
        self.step(Step::RemotePut, rel)?;
        let key = self.key(rel);
        let payload = PutPayload::from(Bytes::from(bytes));
        self.block_on(self.store.put(&key, payload))?
            .map(|_| ())
            .map_err(|e| self.error("put", rel, e))
    }

    /// Every key under `rel_prefix` (relative keys, sizes, versions, times), refusing more
    /// than `max_keys`: a server's listing is paged without end if it says so, and each key is
    /// held until the listing ends.
    pub(crate) fn list(&self, rel_prefix: &str, max_keys: usize) -> Result<Vec<Meta>> {
        retried(|| self.list_once(rel_prefix, max_keys))
    }

    fn list_once(&self, rel_prefix: &str, max_keys: usize) -> Result<Vec<Meta>> {
        let key = self.key(rel_prefix);
        self.block_on(async {
            let mut out = Vec::new();
            let mut stream = self.store.list(Some(&key));
            while let Some(item) = stream.next().await {
                let m = item.map_err(|e| self.error("list", rel_prefix, e))?;
                if out.len() >= max_keys {
                    return Err(Error::LimitExceeded {
                        what: format!("{}/{rel_prefix}/: keys listed", self.location),
                        value: out.len() as u64 + 1,
                        limit: max_keys as u64,
                    });
                }
                out.push(self.meta(&m));
            }
            out.sort_by(|a, b| a.key.cmp(&b.key));
            Ok(out)
        })?
    }

    /// Passes durable step `step` on key `rel` (test failpoints; nothing otherwise).
    pub(crate) fn step(&self, step: Step, rel: &str) -> Result<()> {
        super::failpoint::hit(step, &rel).map_err(|e| Error::io(Path::new(rel), e))
    }

    /// Deletes `rel` (absent is fine).
    pub(crate) fn delete(&self, rel: &str) -> Result<()> {
        self.step(Step::RemoteDelete, rel)?;
        let key = self.key(rel);
        match self.block_on(self.store.delete(&key))? {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.error("delete", rel, e)),
        }
    }
}
