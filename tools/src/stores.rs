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

/// Opens a store, creating it when absent (raw for a directory, zstd for a remote store).
pub fn open_or_create(location: impl AsRef<Path>) -> porepatch::Result<Store> {
    Store::open_or_create_with(location, options())
}

/// Opens a store, or `None` when there is none at `location`.
pub fn open_if_exists(location: impl AsRef<Path>) -> porepatch::Result<Option<Store>> {
    Store::open_if_exists(location, options())
}
