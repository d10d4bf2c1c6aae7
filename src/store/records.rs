//! Builder records: small named files under `build-cache/` (SPEC.md §2.1: builder-private, not
//! part of the format), in a local directory or under the remote store's prefix. The builder
//! keeps one per subject result there, so the units of a distributed build and its reducer meet
//! in the store they all write to.

use std::fs;

use super::fsutil::{read_at_most, write_atomic};
use super::remote::Written;
use super::Store;
use crate::error::{Error, Result};

/// The directory (local) or key prefix (remote) of builder records.
const RECORDS: &str = "build-cache";

/// A record name: 1-128 characters of `a-z 0-9 . _ -`, not starting with `.` (the builder's
/// names are hex keys with a suffix; nothing read from data becomes one).
fn check_record_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 128
        && !name.starts_with('.')
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b"._-".contains(&b));
    if ok {
        Ok(())
    } else {
        Err(Error::InvalidName {
            what: "record name",
            value: name.to_string(),
            rule: "1-128 characters of a-z 0-9 . _ -, not starting with .",
        })
    }
}

impl Store {
    /// Writes record `name` if it is absent (create-if-absent: the first writer wins, so two
    /// processes writing the same record keep one complete copy). Readers see the whole record
    /// or none: a temp file renamed into place, or a single PUT.
    pub fn put_record(&self, name: &str, bytes: &[u8]) -> Result<()> {
        check_record_name(name)?;
        match self.remote_parts() {
            Some(r) => {
                self.writable(r, "write a build record")?;
                let rel = format!("{RECORDS}/{name}");
                match r.remote.put_if(&rel, bytes.to_vec(), None)? {
                    Written::Done | Written::Conflict => Ok(()),
                }
            }
            None => {
                let target = self.root.join(RECORDS).join(name);
                if target.is_file() {
                    return Ok(());
                }
                let _lock = self.lock_shared()?;
                write_atomic(&self.tmp_dir(), &target, bytes)
            }
        }
    }

    /// Writes record `name`, replacing what is there (a record found damaged, or naming shards
    /// the store no longer holds). Readers see the old record or the new one.
    pub fn replace_record(&self, name: &str, bytes: &[u8]) -> Result<()> {
        check_record_name(name)?;
        match self.remote_parts() {
            Some(r) => {
                self.writable(r, "write a build record")?;
                r.remote.put(&format!("{RECORDS}/{name}"), bytes.to_vec())
            }
            None => {
                let _lock = self.lock_shared()?;
                write_atomic(&self.tmp_dir(), &self.root.join(RECORDS).join(name), bytes)
            }
        }
    }

    /// Reads record `name` (at most `limit` bytes; a larger one is an error), or `None` when
    /// there is none.
    pub fn get_record(&self, name: &str, limit: u64) -> Result<Option<Vec<u8>>> {
        check_record_name(name)?;
        match self.remote_parts() {
            Some(r) => Ok(r
                .remote
                .get_small(&format!("{RECORDS}/{name}"), limit)?
                .map(|(bytes, _)| bytes)),
            None => {
                let path = self.root.join(RECORDS).join(name);
                let cap = usize::try_from(limit.saturating_add(1)).unwrap_or(usize::MAX);
                match read_at_most(&path, cap) {
                    Ok(bytes) if bytes.len() as u64 > limit => Err(Error::LimitExceeded {
                        what: format!("build record {}", path.display()),
                        value: bytes.len() as u64,
                        limit,
                    }),
                    Ok(bytes) => Ok(Some(bytes)),
                    Err(e) if super::is_not_found(&e) => Ok(None),
                    Err(e) => Err(Error::io(&path, e)),
                }
            }
        }
    }

    /// The names of all records (one listing; names that break the rule are skipped).
    pub fn list_records(&self) -> Result<Vec<String>> {
        let mut names: Vec<String> = match self.remote_parts() {
            Some(r) => self
                .remote_list(r, RECORDS)?
                .into_iter()
                .filter_map(|m| m.key.strip_prefix("build-cache/").map(str::to_string))
                .collect(),
            None => {
                let dir = self.root.join(RECORDS);
                match fs::read_dir(&dir) {
                    Ok(entries) => entries
                        .filter_map(|e| e.ok())
                        .filter_map(|e| e.file_name().into_string().ok())
                        .collect(),
                    Err(e) if super::is_not_found(&e) => Vec::new(),
                    Err(e) => return Err(Error::io(&dir, e)),
                }
            }
        };
        names.retain(|n| check_record_name(n).is_ok());
        names.sort();
        Ok(names)
    }
}
