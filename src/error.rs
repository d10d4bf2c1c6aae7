//! Typed errors. Every variant names the file or object involved, the offending value and the
//! rule it broke, so a message alone tells a user what to fix.

use std::path::PathBuf;

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong reading or writing a PorePatch store.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An operating-system I/O error on a named path.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file or directory being accessed.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A name (ref, object id, subject id, …) that breaks the naming rule.
    #[error("invalid {what} {value:?}: {rule}")]
    InvalidName {
        /// What kind of name (`ref name`, `object id`, `subject id`).
        what: &'static str,
        /// The offending value.
        value: String,
        /// The rule it broke.
        rule: &'static str,
    },
    /// Caller-supplied data that breaks a rule of the format.
    #[error("invalid input: {what} = {value}: {rule}")]
    InvalidInput {
        /// Which field or argument.
        what: String,
        /// The offending value, rendered.
        value: String,
        /// The rule it broke.
        rule: String,
    },
    /// A ref that does not exist.
    #[error("ref {name:?} not found in store {store}")]
    RefNotFound {
        /// Ref name.
        name: String,
        /// Store root.
        store: PathBuf,
    },
    /// An object that does not exist in the store.
    #[error("{kind} object {id} is missing from store {store}")]
    ObjectMissing {
        /// Object id (hex).
        id: String,
        /// What the object was expected to be (`manifest`, `shard`, `table:points`, …).
        kind: String,
        /// Store root.
        store: PathBuf,
    },
    /// An object whose bytes do not hash to its id (bit rot, truncation, tampering).
    #[error("{kind} object {id} is corrupt: content hashes to {actual}")]
    HashMismatch {
        /// Object id (hex) = expected hash.
        id: String,
        /// Object kind.
        kind: String,
        /// The hash of the bytes actually found.
        actual: String,
    },
    /// An object whose size differs from the size the manifest declares.
    #[error("{kind} object {id} has {actual} bytes, manifest declares {expected}")]
    SizeMismatch {
        /// Object id.
        id: String,
        /// Object kind.
        kind: String,
        /// Declared raw size.
        expected: u64,
        /// Size found.
        actual: u64,
    },
    /// A compressed object that decompresses to more bytes than declared (decompression bomb
    /// guard) or is not a valid zstd frame.
    #[error("compressed object {id} ({path}): {reason}")]
    BadCompression {
        /// Object id.
        id: String,
        /// File holding the compressed bytes.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// A manifest that does not parse or breaks a rule of SPEC.md §5.
    #[error("manifest {id}: {reason}")]
    InvalidManifest {
        /// Manifest object id (or a path when not yet addressed).
        id: String,
        /// Which rule was broken (field, value).
        reason: String,
    },
    /// A manifest whose format version is newer than this reader understands.
    #[error("manifest {id} has format {found:?}; this reader understands porepatch/1 (upgrade porepatch)")]
    UnsupportedFormat {
        /// Manifest id.
        id: String,
        /// The format string found.
        found: String,
    },
    /// A manifest that requires a feature this reader does not implement.
    #[error("manifest {id} requires feature {feature:?}, which this reader does not implement (known: {known})")]
    UnknownFeature {
        /// Manifest id.
        id: String,
        /// The required feature.
        feature: String,
        /// The features this reader knows, comma separated.
        known: String,
    },
    /// A patch shard that is not a valid PorePatch shard (SPEC.md §3).
    #[error("shard {id}: {reason}")]
    InvalidShard {
        /// Shard object id.
        id: String,
        /// The rule broken.
        reason: String,
    },
    /// A Parquet table that is not valid for its kind (SPEC.md §4).
    #[error("{kind} {id}: {reason}")]
    InvalidTable {
        /// Table object id.
        id: String,
        /// Table kind (`table:points`, …).
        kind: String,
        /// The rule broken.
        reason: String,
    },
    /// An input file (COLMAP model, PLY, depth map, subject list, image) that breaks its format.
    #[error("{file}: {record}: {reason}")]
    Parse {
        /// The file.
        file: PathBuf,
        /// The record or position (e.g. `camera 3`, `byte 1024`, `line 17`).
        record: String,
        /// The rule broken, with the offending value.
        reason: String,
    },
    /// A patch index outside the dataset or view.
    #[error("patch index {index} out of range (len {len})")]
    IndexOutOfRange {
        /// The index asked for.
        index: u64,
        /// Number of patches available.
        len: u64,
    },
    /// A compare-and-swap ref update that found another value.
    #[error("ref {name:?} changed concurrently: expected {expected}, found {found}")]
    RefConflict {
        /// Ref name.
        name: String,
        /// What the caller required.
        expected: String,
        /// What the ref held.
        found: String,
    },
    /// A store that is not a PorePatch store, or of an unsupported store format.
    #[error("{path} is not a usable PorePatch store: {reason}")]
    InvalidStore {
        /// Store root.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// Another process holds the store lock needed for this operation.
    #[error("store {path} is busy: {reason}")]
    StoreBusy {
        /// Store root.
        path: PathBuf,
        /// Who holds it.
        reason: String,
    },
}

impl Error {
    /// Wraps an I/O error with the path it happened on.
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// An [`Error::Parse`] from displayable parts.
    pub(crate) fn parse(
        file: impl Into<PathBuf>,
        record: impl std::fmt::Display,
        reason: impl std::fmt::Display,
    ) -> Self {
        Error::Parse {
            file: file.into(),
            record: record.to_string(),
            reason: reason.to_string(),
        }
    }

    /// An [`Error::InvalidInput`] from displayable parts.
    pub fn input(
        what: impl Into<String>,
        value: impl std::fmt::Display,
        rule: impl Into<String>,
    ) -> Self {
        Error::InvalidInput {
            what: what.into(),
            value: value.to_string(),
            rule: rule.into(),
        }
    }
}
