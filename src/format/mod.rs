//! The PorePatch format 2 (SPEC.md): object ids, the manifest, patch shards and metadata tables.

pub mod id;
pub mod jcs;
mod jcs_check;
pub mod manifest;
mod parquet;
pub mod shard;
pub mod tables;

pub use id::{ObjectId, ObjectKind, TableKind, VersionId};
pub use manifest::{Manifest, PATCH_BYTES, PATCH_SIZE};
pub use shard::PatchMeta;
pub use tables::{
    check_subject_id, CameraRow, PairRow, PointRow, Split, SubjectRow, SubjectStatus,
};

/// The first byte offset at which `a` and `b` differ (the shorter length when one is a prefix
/// of the other; only called on unequal inputs).
pub(crate) fn first_difference(a: &[u8], b: &[u8]) -> usize {
    a.iter()
        .zip(b)
        .position(|(x, y)| x != y)
        .unwrap_or(a.len().min(b.len()))
}

/// True when `name` is 1 to `max_len` characters of `A-Z a-z 0-9 . _ -` and does not start with
/// any of `bad_first`: the names (subject ids, refs) that are always safe as one file name.
pub(crate) fn is_safe_name(name: &str, max_len: usize, bad_first: &[char]) -> bool {
    !name.is_empty()
        && name.len() <= max_len
        && !name.starts_with(bad_first)
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}
