//! Object ids (BLAKE3-256 of an object's raw bytes) and object kinds.

use std::fmt;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{Error, Result};

/// The address of an object: the BLAKE3-256 hash of its canonical (uncompressed) bytes.
///
/// Rendered as 64 lowercase hex digits; a version id is the id of its manifest object.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ObjectId([u8; 32]);

/// A version is named by the id of its manifest.
pub type VersionId = ObjectId;

impl ObjectId {
    /// Hashes `bytes` to their object id.
    pub fn of(bytes: &[u8]) -> Self {
        ObjectId(*blake3::hash(bytes).as_bytes())
    }

    /// Wraps a finished incremental hash.
    pub(crate) fn from_hash(hash: blake3::Hash) -> Self {
        ObjectId(*hash.as_bytes())
    }

    /// Parses 64 lowercase hex digits. Anything else (upper case, a path separator, a
    /// different length) is rejected, which also makes ids safe to join onto paths.
    pub fn parse(text: &str) -> Result<Self> {
        let invalid = || Error::InvalidName {
            what: "object id",
            value: text.chars().take(100).collect(),
            rule: "must be exactly 64 lowercase hex digits (BLAKE3-256)",
        };
        let bytes = text.as_bytes();
        if bytes.len() != 64 {
            return Err(invalid());
        }
        let mut out = [0u8; 32];
        for (i, pair) in bytes.chunks_exact(2).enumerate() {
            let hi = hex_value(pair[0]).ok_or_else(invalid)?;
            let lo = hex_value(pair[1]).ok_or_else(invalid)?;
            out[i] = (hi << 4) | lo;
        }
        Ok(ObjectId(out))
    }

    /// The raw 32 hash bytes.
    pub fn as_bytes(&self) -> &[u8; 32] {
        &self.0
    }

    /// 64-digit lowercase hex.
    pub fn to_hex(&self) -> String {
        self.to_string()
    }

    /// The first 12 hex digits, for display.
    pub fn short(&self) -> String {
        self.to_string()[..12].to_string()
    }
}

fn hex_value(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        _ => None,
    }
}

impl fmt::Display for ObjectId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for b in self.0 {
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}

impl fmt::Debug for ObjectId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ObjectId({self})")
    }
}

impl Serialize for ObjectId {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for ObjectId {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        ObjectId::parse(&text).map_err(serde::de::Error::custom)
    }
}

/// What an object is; recorded in the manifest next to each object reference.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub enum ObjectKind {
    /// A version manifest (canonical JSON).
    Manifest,
    /// A patch shard (Arrow IPC file).
    Shard,
    /// A metadata table (Parquet).
    Table(TableKind),
}

/// The metadata tables of a version (SPEC.md §4).
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub enum TableKind {
    /// One row per subject: status, split, counts.
    Subjects,
    /// One row per registered image: COLMAP intrinsics and pose.
    Cameras,
    /// One row per label (keypoint-anchored 3D point).
    Points,
    /// Verification pairs of the test split.
    Pairs,
    /// Mined hard verification pairs (optional; format 2.1).
    PairsHard,
}

impl TableKind {
    /// All table kinds, in manifest order.
    pub const ALL: [TableKind; 5] = [
        TableKind::Subjects,
        TableKind::Cameras,
        TableKind::Points,
        TableKind::Pairs,
        TableKind::PairsHard,
    ];

    /// The tables every version has (format 2.0); the others are optional members.
    pub const REQUIRED: [TableKind; 4] = [
        TableKind::Subjects,
        TableKind::Cameras,
        TableKind::Points,
        TableKind::Pairs,
    ];

    /// The table's name, as used in the manifest's `tables` object.
    pub fn name(self) -> &'static str {
        match self {
            TableKind::Subjects => "subjects",
            TableKind::Cameras => "cameras",
            TableKind::Points => "points",
            TableKind::Pairs => "pairs",
            TableKind::PairsHard => "pairs_hard",
        }
    }
}

impl ObjectKind {
    /// The kind string used in manifests: `manifest`, `shard`, `table:<name>`.
    pub fn as_str(self) -> &'static str {
        match self {
            ObjectKind::Manifest => "manifest",
            ObjectKind::Shard => "shard",
            ObjectKind::Table(TableKind::Subjects) => "table:subjects",
            ObjectKind::Table(TableKind::Cameras) => "table:cameras",
            ObjectKind::Table(TableKind::Points) => "table:points",
            ObjectKind::Table(TableKind::Pairs) => "table:pairs",
            ObjectKind::Table(TableKind::PairsHard) => "table:pairs_hard",
        }
    }

    /// Parses a kind string; `None` for an unknown kind.
    pub fn parse(text: &str) -> Option<Self> {
        let all = [
            ObjectKind::Manifest,
            ObjectKind::Shard,
            ObjectKind::Table(TableKind::Subjects),
            ObjectKind::Table(TableKind::Cameras),
            ObjectKind::Table(TableKind::Points),
            ObjectKind::Table(TableKind::Pairs),
            ObjectKind::Table(TableKind::PairsHard),
        ];
        all.into_iter().find(|k| k.as_str() == text)
    }
}

impl fmt::Display for ObjectKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl Serialize for ObjectKind {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for ObjectKind {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        ObjectKind::parse(&text)
            .ok_or_else(|| serde::de::Error::custom(format!("unknown object kind {text:?}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_round_trip_and_rejects() {
        let id = ObjectId::of(b"porepatch");
        assert_eq!(ObjectId::parse(&id.to_hex()).unwrap(), id);
        assert!(ObjectId::parse(&id.to_hex().to_uppercase()).is_err());
        assert!(ObjectId::parse("../../etc/passwd").is_err());
        assert!(ObjectId::parse(&format!("{}/", &id.to_hex()[..63])).is_err());
    }
}
