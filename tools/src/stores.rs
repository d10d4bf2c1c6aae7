//! Opening the store a command names (a path or a URL) with the global `--store-option`,
//! `--cache-dir` and `--cache-limit` flags.

use std::path::Path;
use std::sync::OnceLock;

use porepatch::{Encoding, Store, StoreOptions};

static OPTIONS: OnceLock<StoreOptions> = OnceLock::new();

/// Sets the options every command opens stores with (once, from the command line).
pub fn configure(options: StoreOptions) {
    let _ = OPTIONS.set(options);
}

/// The options in effect.
pub fn options() -> &'static StoreOptions {
    OPTIONS.get_or_init(StoreOptions::default)
}

/// Opens an existing store.
pub fn open(location: impl AsRef<Path>) -> porepatch::Result<Store> {
    Store::open_with(location, options())
}

/// Creates a store (or opens it with the same encoding).
pub fn create(location: impl AsRef<Path>, encoding: Encoding) -> porepatch::Result<Store> {
    Store::create_with(location, encoding, options())
}

/// Opens a store, creating it when absent: raw for a directory (readers map it in place),
/// zstd for a remote store (objects cross the network compressed).
pub fn open_or_create(location: impl AsRef<Path>) -> porepatch::Result<Store> {
    let location = location.as_ref();
    let remote = matches!(
        porepatch::store::Location::from_path(location)?,
        porepatch::store::Location::Remote(_)
    );
    if remote {
        return match open(location) {
            Err(porepatch::Error::InvalidStore { reason, .. }) if reason.contains("not found") => {
                create(location, Encoding::Zstd)
            }
            other => other,
        };
    }
    if location.join("porepatch-store.json").exists() {
        open(location)
    } else {
        create(location, Encoding::Raw)
    }
}
