//! Uploads: one request up to the part size, else a multipart upload. object_store retries a
//! request that failed before its response arrived, but not one whose response body was cut,
//! and never the two non-idempotent steps of a multipart upload (create, complete): those are
//! retried here, and an outcome that is unknown (the completion may have gone through) is
//! settled by a `HEAD`. Content-addressed keys make this safe: a key always gets the same bytes.

use std::path::Path;

use futures::stream::FuturesUnordered;
use futures::StreamExt;
use object_store::path::Path as KeyPath;
use object_store::{MultipartUpload, ObjectStoreExt, PutPayload};

use super::Remote;
use crate::error::{Error, Result};

/// Attempts of each upload step (a single `PUT`, create, complete).
const STEP_ATTEMPTS: usize = 5;
/// Parts of one object in flight at once.
const PARTS_IN_FLIGHT: usize = 4;

impl Remote {
    /// Uploads the file at `path` (`size` bytes) to `rel`. A failed multipart upload is
    /// aborted, so no parts linger.
    pub(crate) fn upload_file(&self, rel: &str, path: &Path, size: u64) -> Result<()> {
        self.step(crate::store::failpoint::Step::RemotePut, rel)?;
        let key = self.key(rel);
        if size <= self.part_bytes as u64 {
            let bytes = bytes::Bytes::from(std::fs::read(path).map_err(|e| Error::io(path, e))?);
            return self.block_on(async {
                let mut attempt = 1;
                loop {
                    let sent = self.store.put(&key, PutPayload::from(bytes.clone())).await;
                    match sent {
                        Ok(_) => return Ok(()),
                        Err(_) if self.holds(&key, size).await => return Ok(()),
                        Err(_) if attempt < STEP_ATTEMPTS => attempt += 1,
                        Err(e) => return Err(self.error("put", rel, e)),
                    }
                }
            })?;
        }
        self.block_on(self.multipart(rel, &key, path, size))?
    }

    /// True when `key` exists with `size` bytes (a write whose response was lost went through).
    async fn holds(&self, key: &KeyPath, size: u64) -> bool {
        matches!(self.store.head(key).await, Ok(m) if m.size == size)
    }

    async fn multipart(&self, rel: &str, key: &KeyPath, path: &Path, size: u64) -> Result<()> {
        let mut attempt = 1;
        let mut upload = loop {
            match self.store.put_multipart(key).await {
                Ok(upload) => break upload,
                Err(_) if attempt < STEP_ATTEMPTS => attempt += 1,
                Err(e) => return Err(self.error("start multipart upload", rel, e)),
            }
        };
        if let Err(e) = self.send_parts(upload.as_mut(), rel, path).await {
            let _ = upload.abort().await;
            return Err(e);
        }
        let mut attempt = 1;
        loop {
            match upload.complete().await {
                Ok(_) => return Ok(()),
                Err(_) if self.holds(key, size).await => return Ok(()),
                Err(_) if attempt < STEP_ATTEMPTS => attempt += 1,
                Err(e) => {
                    let _ = upload.abort().await;
                    return Err(self.error("complete multipart upload", rel, e));
                }
            }
        }
    }

    /// Sends the file in parts of the part size (the last one shorter), a few at a time.
    async fn send_parts(
        &self,
        upload: &mut dyn MultipartUpload,
        rel: &str,
        path: &Path,
    ) -> Result<()> {
        let io = |e| Error::io(path, e);
        let mut file = std::fs::File::open(path).map_err(io)?;
        let mut in_flight: FuturesUnordered<object_store::UploadPart> = FuturesUnordered::new();
        loop {
            let mut part = vec![0u8; self.part_bytes];
            let n = read_full(&mut file, &mut part).map_err(io)?;
            if n == 0 {
                break;
            }
            part.truncate(n);
            if in_flight.len() >= PARTS_IN_FLIGHT {
                if let Some(done) = in_flight.next().await {
                    done.map_err(|e| self.error("upload part", rel, e))?;
                }
            }
            in_flight.push(upload.put_part(PutPayload::from(part)));
        }
        while let Some(done) = in_flight.next().await {
            done.map_err(|e| self.error("upload part", rel, e))?;
        }
        Ok(())
    }
}

/// Reads until `buf` is full or the file ends.
fn read_full(file: &mut std::fs::File, buf: &mut [u8]) -> std::io::Result<usize> {
    use std::io::Read;
    let mut n = 0;
    while n < buf.len() {
        match file.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}
