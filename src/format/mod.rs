//! The PorePatch format 1 (SPEC.md): object ids, the manifest, patch shards and metadata tables.

pub mod id;
pub mod manifest;
pub mod shard;
pub mod tables;

pub use id::{ObjectId, ObjectKind, TableKind, VersionId};
pub use manifest::{Manifest, PATCH_BYTES, PATCH_SIZE};
pub use shard::PatchMeta;
pub use tables::{CameraRow, PairRow, PointRow, Split, SubjectRow, SubjectStatus};
