//! Typed errors. Every variant names the file or object involved, the offending value and the
//! rule it broke, so a message alone tells a user what to fix.

use std::path::PathBuf;

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong reading or writing a PorePatch store.
///
/// New variants may be added in minor releases: match with a wildcard arm. The CLI maps each
/// variant to an exit code (README, "Exit codes"): [`Error::Io`] is an environment problem (disk
/// full, permissions), [`Error::RefConflict`] and [`Error::StoreBusy`] are worth retrying, every
/// other variant is bad input or bad data.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// An operating-system I/O error on a named path. A full disk or exhausted quota says so
    /// first ("disk full"), so it is never mistaken for bad input.
    #[error("{}", io_message(path, source))]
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
    /// A manifest whose major format version is not the one this reader understands.
    #[error("{}", unsupported_format(.id, .found))]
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
    #[error("shard {id}{}: {reason}", path.as_ref().map(|p| format!(" ({})", p.display())).unwrap_or_default())]
    InvalidShard {
        /// Shard object id.
        id: String,
        /// The file the shard was read from, when it was read from a file.
        path: Option<PathBuf>,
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
        /// The decoder's own error, when the bytes did not decode.
        #[source]
        source: Option<BoxError>,
    },
    /// Encoding an object failed for a reason other than I/O (an I/O failure while encoding is
    /// [`Error::Io`]).
    #[error("encoding {what}: {source}")]
    Encode {
        /// What was being encoded (`shard`, `table:points`, `manifest`, …).
        what: String,
        /// The encoder's error.
        #[source]
        source: BoxError,
    },
    /// A size or count read from a file (or asked for) that is above what this reader accepts,
    /// refused before anything is allocated for it.
    #[error("{what} = {value}: above the limit of {limit}")]
    LimitExceeded {
        /// What was declared, naming the file or object (`table:points 1f…e2 raw_size`).
        what: String,
        /// The declared value.
        value: u64,
        /// The largest value accepted.
        limit: u64,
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
    /// A COLMAP database (`database.db`, SQLite) that could not be opened or queried: not a
    /// database, corrupt, or without the tables COLMAP writes.
    #[error("COLMAP database {}: {op}: {source}", path.display())]
    Database {
        /// The database file.
        path: PathBuf,
        /// What was being done (`open`, or the SQL statement).
        op: String,
        /// SQLite's error.
        #[source]
        source: rusqlite::Error,
    },
    /// A patch index outside the dataset or view.
    #[error("patch index {index} out of range (len {len})")]
    IndexOutOfRange {
        /// The index asked for.
        index: u64,
        /// Number of patches available.
        len: u64,
    },
    /// A build's reducer found subjects without a valid result (their units have not run, ran
    /// with other inputs or options, or left a damaged record).
    #[error("build of store {} is incomplete: {} subject(s) without a result: {}", store.display(), missing.len(), list_missing(missing))]
    Incomplete {
        /// The store.
        store: PathBuf,
        /// `(subject id, why)`, in id order.
        missing: Vec<(String, String)>,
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
    /// A request to a remote store failed (after the backend's retries): network, credentials,
    /// server errors, or a response that broke the protocol.
    #[error("remote store {store}: {op} {key}: {source}")]
    Remote {
        /// The store's URL.
        store: String,
        /// The operation (`get`, `put`, `head`, `list`, …).
        op: &'static str,
        /// The key relative to the store (empty for the connection itself).
        key: String,
        /// The backend's error.
        #[source]
        source: BoxError,
    },
    /// An operation that writes to a store that cannot be written (plain HTTP), or that needs a
    /// capability the backend lacks (conditional writes for refs).
    #[error("store {store} cannot {op}: {reason}")]
    Unsupported {
        /// The store's location.
        store: String,
        /// What was asked (`set refs`, `write objects`, `gc`).
        op: &'static str,
        /// Why not.
        reason: String,
    },
    /// A helper program (the DMCE round's pycolmap mapper) could not run or failed.
    #[error("{program}: {reason}")]
    Subprocess {
        /// The program and its arguments, as run.
        program: String,
        /// What went wrong: the exit status and the end of its stderr, or the spawn error.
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

/// A boxed error from a dependency (Arrow, Parquet, serde), kept as the [`Error`]'s source
/// without putting the dependency's types into this crate's API.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// True for an I/O error that means the disk (or the user's quota) is full.
pub fn is_disk_full(e: &std::io::Error) -> bool {
    // ENOSPC = 28, EDQUOT = 122 on Linux (the kinds are unstable on older toolchains' APIs).
    e.kind() == std::io::ErrorKind::StorageFull
        || e.kind() == std::io::ErrorKind::QuotaExceeded
        || matches!(e.raw_os_error(), Some(28) | Some(122))
}

fn io_message(path: &std::path::Path, source: &std::io::Error) -> String {
    if is_disk_full(source) {
        format!(
            "disk full: writing {} failed: {source} (free space and run the command again)",
            path.display()
        )
    } else if source.kind() == std::io::ErrorKind::FileTooLarge || source.raw_os_error() == Some(27)
    {
        // EFBIG: the file system's or the process's file size limit (`ulimit -f`).
        format!(
            "file size limit: writing {} failed: {source} (raise the limit or use another file system)",
            path.display()
        )
    } else {
        format!("I/O error on {}: {source}", path.display())
    }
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

    /// An [`Error::InvalidTable`] without a source error.
    pub(crate) fn table(
        id: impl Into<String>,
        kind: impl Into<String>,
        reason: impl Into<String>,
    ) -> Self {
        Error::InvalidTable {
            id: id.into(),
            kind: kind.into(),
            reason: reason.into(),
            source: None,
        }
    }

    /// An [`Error::Encode`] wrapping a dependency's error; an I/O error inside it (a full disk
    /// while writing through the encoder) becomes [`Error::Io`] on `path`.
    pub(crate) fn encode(
        what: impl Into<String>,
        path: impl Into<PathBuf>,
        source: impl Into<BoxError>,
    ) -> Self {
        let source = source.into();
        match source.downcast::<std::io::Error>() {
            Ok(io) => Error::io(path, *io),
            Err(other) => Error::Encode {
                what: what.into(),
                source: other,
            },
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

/// The message of [`Error::UnsupportedFormat`]: says whether the data is newer or older.
fn unsupported_format(id: &str, found: &str) -> String {
    let major = found
        .strip_prefix("porepatch/")
        .and_then(|v| v.split('.').next())
        .and_then(|m| m.parse::<u32>().ok());
    let advice = match major {
        Some(m) if m < crate::format::manifest::FORMAT_MAJOR => {
            "older data: read it with the porepatch release that wrote it, or rebuild/re-import it"
        }
        _ => "newer data: upgrade porepatch",
    };
    format!(
        "manifest {id} has format {found:?}; this reader understands porepatch/{} ({advice})",
        crate::format::manifest::FORMAT_MAJOR
    )
}

/// The first missing subjects of [`Error::Incomplete`], with reasons.
fn list_missing(missing: &[(String, String)]) -> String {
    const SHOWN: usize = 8;
    let mut out: Vec<String> = missing
        .iter()
        .take(SHOWN)
        .map(|(id, why)| format!("{id} ({why})"))
        .collect();
    if missing.len() > SHOWN {
        out.push(format!("and {} more", missing.len() - SHOWN));
    }
    out.join(", ")
}
