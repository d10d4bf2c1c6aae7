//! Refs (SPEC.md §2.5): named pointers to versions, updated by atomic compare-and-swap.

use std::fs;
use std::path::{Path, PathBuf};

use super::{fsutil, is_not_found, RefExpect, Store};
use crate::error::{Error, Result};
use crate::format::{ObjectId, ObjectKind, VersionId};

/// Bytes of a ref file: 64 hex digits and `\n`.
pub(super) const REF_BYTES: usize = 65;

/// Checks a ref name: 1–128 characters of `A–Z a–z 0–9 . _ -`, not starting with `.` or `-`.
pub fn check_ref_name(name: &str) -> Result<()> {
    if crate::format::is_safe_name(name, 128, &['.', '-']) {
        Ok(())
    } else {
        Err(Error::InvalidName {
            what: "ref name",
            value: name.chars().take(200).collect(),
            rule: "1-128 characters of A-Z a-z 0-9 . _ -, not starting with '.' or '-'",
        })
    }
}

/// Parses the bytes of a ref (`origin` names it in errors).
pub(super) fn parse_ref(bytes: &[u8], origin: &Path) -> Result<VersionId> {
    let id = (bytes.len() == REF_BYTES && bytes.last() == Some(&b'\n'))
        .then(|| std::str::from_utf8(&bytes[..REF_BYTES - 1]).ok())
        .flatten()
        .and_then(|hex| ObjectId::parse(hex).ok());
    id.ok_or_else(|| Error::InvalidStore {
        path: origin.to_path_buf(),
        reason: format!(
            "ref file holds {:?}{}: a ref is 64 lowercase hex digits and one \\n (SPEC.md §2.5)",
            String::from_utf8_lossy(&bytes[..bytes.len().min(80)]),
            if bytes.len() > REF_BYTES {
                " and more"
            } else {
                ""
            }
        ),
    })
}

impl Store {
    fn ref_path(&self, name: &str) -> Result<PathBuf> {
        check_ref_name(name)?;
        Ok(self.root.join("refs").join(name))
    }

    /// The version a ref holds, or `None` if the ref does not exist.
    pub fn read_ref(&self, name: &str) -> Result<Option<VersionId>> {
        if let Some(r) = self.remote_parts() {
            check_ref_name(name)?;
            return self.remote_read_ref(r, name);
        }
        let path = self.ref_path(name)?;
        // A ref is exactly 65 bytes; read one more so a longer file is refused, not loaded.
        let bytes = match fsutil::read_at_most(&path, REF_BYTES + 1) {
            Ok(b) => b,
            Err(e) if is_not_found(&e) => return Ok(None),
            Err(e) => return Err(Error::io(&path, e)),
        };
        parse_ref(&bytes, &path).map(Some)
    }

    /// Resolves a ref name or a full 64-hex version id to a version id held in this store.
    pub fn resolve(&self, name_or_id: &str) -> Result<VersionId> {
        if let Ok(id) = ObjectId::parse(name_or_id) {
            if self.contains(&id) {
                return Ok(id);
            }
        }
        match self.read_ref(name_or_id)? {
            Some(id) => Ok(id),
            None => Err(Error::RefNotFound {
                name: name_or_id.to_string(),
                store: self.origin(),
            }),
        }
    }

    /// All refs, sorted by name.
    pub fn refs(&self) -> Result<Vec<(String, VersionId)>> {
        if let Some(r) = self.remote_parts() {
            return self.remote_refs(r);
        }
        let dir = self.root.join("refs");
        let entries = fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))?;
        let mut out = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| Error::io(&dir, e))?;
            let name = entry.file_name().to_string_lossy().to_string();
            if check_ref_name(&name).is_err() {
                continue; // lock file and temp names are not refs
            }
            if let Some(id) = self.read_ref(&name)? {
                out.push((name, id));
            }
        }
        out.sort();
        Ok(out)
    }

    /// Points ref `name` at `version` if it currently satisfies `expect` (compare-and-swap under
    /// a lock on `refs/.lock`, then temp + fsync + rename). The version's manifest must exist.
    ///
    /// On a remote store the swap is the backend's conditional write (SPEC.md §2.8).
    pub fn set_ref(&self, name: &str, version: &VersionId, expect: RefExpect) -> Result<()> {
        check_ref_name(name)?;
        if !self.has(version)? {
            return Err(Error::ObjectMissing {
                id: version.to_hex(),
                kind: ObjectKind::Manifest.to_string(),
                store: self.origin(),
            });
        }
        if let Some(r) = self.remote_parts() {
            return self.remote_set_ref(r, name, version, expect);
        }
        let path = self.ref_path(name)?;
        let _store_lock = self.lock_shared()?;
        let lock_path = self.root.join("refs").join(".lock");
        let lock = fsutil::lock_file(&lock_path)?;
        lock.lock().map_err(|e| Error::io(&lock_path, e))?;
        let current = self.read_ref(name)?;
        let ok = match expect {
            RefExpect::Any => true,
            RefExpect::Absent => current.is_none(),
            RefExpect::Is(v) => current == Some(v),
        };
        if !ok {
            let show = |v: Option<VersionId>| v.map_or("<absent>".to_string(), |v| v.to_hex());
            return Err(Error::RefConflict {
                name: name.to_string(),
                expected: match expect {
                    RefExpect::Is(v) => v.to_hex(),
                    _ => "<absent>".into(),
                },
                found: show(current),
            });
        }
        super::failpoint::hit(super::failpoint::Step::RefSwap, &name)
            .map_err(|e| Error::io(&path, e))?;
        fsutil::write_atomic(&self.tmp_dir(), &path, format!("{version}\n").as_bytes())
    }
}
