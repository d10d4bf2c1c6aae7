//! A bounds-checked little-endian cursor over untrusted bytes. Every read checks the remaining
//! length first; every count is checked against the bytes left before anything is allocated
//! for it, so a hostile count can never cause a large allocation.

use std::fmt;
use std::path::Path;

use crate::error::{Error, Result};

/// The record being read, for error messages: `image 7` once the id is known, `image record 3`
/// before.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Rec {
    /// What kind of record (`camera`, `image`, `point3D`, …).
    pub kind: &'static str,
    /// Zero-based position of the record in its file.
    pub index: u64,
    /// The record's id, once read.
    pub id: Option<u64>,
    /// Display `kind` alone (for `header`, `end of file`).
    pub plain: bool,
}

impl Rec {
    /// The file header (record counts).
    pub const HEADER: Rec = Rec {
        kind: "header",
        index: 0,
        id: None,
        plain: true,
    };
    /// After the last record.
    pub const END: Rec = Rec {
        kind: "end of file",
        index: 0,
        id: None,
        plain: true,
    };

    /// Record `index` (zero-based) of kind `kind`, id not yet read.
    pub fn new(kind: &'static str, index: u64) -> Rec {
        Rec {
            kind,
            index,
            id: None,
            plain: false,
        }
    }
}

impl fmt::Display for Rec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.plain, self.id) {
            (true, _) => f.write_str(self.kind),
            (false, Some(id)) => write!(f, "{} {id}", self.kind),
            (false, None) => write!(
                f,
                "{} #{} (id unreadable)",
                self.kind,
                self.index.saturating_add(1)
            ),
        }
    }
}

/// The cursor.
pub(crate) struct Reader<'a> {
    file: &'a Path,
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// A cursor at the start of `data`, which came from `file`.
    pub fn new(file: &'a Path, data: &'a [u8]) -> Self {
        Reader { file, data, pos: 0 }
    }

    /// Bytes not yet read.
    pub fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    /// An error about record `rec` in this file.
    pub fn err(&self, rec: &Rec, reason: impl fmt::Display) -> Error {
        Error::parse(self.file, rec, reason)
    }

    /// The next `n` bytes.
    pub fn take(&mut self, n: usize, rec: &Rec, what: fmt::Arguments<'_>) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        match end.and_then(|e| self.data.get(self.pos..e).map(|s| (s, e))) {
            Some((slice, e)) => {
                self.pos = e;
                Ok(slice)
            }
            None => Err(self.err(
                rec,
                format_args!(
                    "file truncated: {what} needs {n} bytes at byte {}, but the file has {} bytes",
                    self.pos,
                    self.data.len()
                ),
            )),
        }
    }

    fn array<const N: usize>(&mut self, rec: &Rec, what: fmt::Arguments<'_>) -> Result<[u8; N]> {
        let slice = self.take(N, rec, what)?;
        let mut out = [0u8; N];
        out.copy_from_slice(slice);
        Ok(out)
    }

    /// A `u8`.
    pub fn u8(&mut self, rec: &Rec, what: fmt::Arguments<'_>) -> Result<u8> {
        Ok(self.array::<1>(rec, what)?[0])
    }

    /// A little-endian `u32`.
    pub fn u32(&mut self, rec: &Rec, what: fmt::Arguments<'_>) -> Result<u32> {
        self.array(rec, what).map(u32::from_le_bytes)
    }

    /// A little-endian `i32`.
    pub fn i32(&mut self, rec: &Rec, what: fmt::Arguments<'_>) -> Result<i32> {
        self.array(rec, what).map(i32::from_le_bytes)
    }

    /// A little-endian `u64`.
    pub fn u64(&mut self, rec: &Rec, what: fmt::Arguments<'_>) -> Result<u64> {
        self.array(rec, what).map(u64::from_le_bytes)
    }

    /// A little-endian `f64` (any bit pattern; callers check finiteness where it matters).
    pub fn f64(&mut self, rec: &Rec, what: fmt::Arguments<'_>) -> Result<f64> {
        self.array(rec, what).map(f64::from_le_bytes)
    }

    /// A count of items, each at least `min_item_bytes` long, checked against what is left of
    /// the file before the caller allocates anything for it.
    pub fn count(
        &mut self,
        rec: &Rec,
        what: &str,
        raw: u64,
        min_item_bytes: usize,
    ) -> Result<usize> {
        let left = self.remaining();
        let fits = usize::try_from(raw).ok().filter(|&n| {
            n.checked_mul(min_item_bytes.max(1))
                .is_some_and(|b| b <= left)
        });
        fits.ok_or_else(|| {
            self.err(
                rec,
                format_args!(
                    "{what} = {raw} cannot fit: each takes at least {min_item_bytes} bytes and only \
                     {left} bytes are left at byte {} (truncated or corrupt file)",
                    self.pos
                ),
            )
        })
    }

    /// A NUL-terminated UTF-8 string (the NUL is consumed, not returned).
    pub fn c_string(&mut self, rec: &Rec, what: &str) -> Result<String> {
        let rest = self.data.get(self.pos..).unwrap_or(&[]);
        let Some(len) = rest.iter().position(|&b| b == 0) else {
            return Err(self.err(
                rec,
                format_args!(
                    "file truncated: {what} starting at byte {} has no terminating NUL",
                    self.pos
                ),
            ));
        };
        let bytes = rest.get(..len).unwrap_or(&[]);
        let text = std::str::from_utf8(bytes).map_err(|e| {
            self.err(
                rec,
                format_args!("{what} at byte {} is not valid UTF-8: {e}", self.pos),
            )
        })?;
        let out = text.to_string();
        self.pos = self.pos.saturating_add(len).saturating_add(1);
        Ok(out)
    }

    /// Fails if any byte is left unread.
    pub fn finish(&self, what: &str) -> Result<()> {
        match self.remaining() {
            0 => Ok(()),
            n => Err(self.err(
                &Rec::END,
                format_args!(
                    "{n} trailing bytes after the last {what} (byte {} of {}): corrupt file or \
                     wrong record count",
                    self.pos,
                    self.data.len()
                ),
            )),
        }
    }
}
