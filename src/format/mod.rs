//! The PorePatch format 2 (SPEC.md): object ids, the manifest, patch shards and metadata tables.

pub mod id;
pub mod jcs;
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
