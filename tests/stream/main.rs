//! `porepatch::stream` in one test binary (one link instead of three): the epoch order's
//! properties (`order`), the loader on a local store (`loader`) and from the S3 server through
//! faults with a small cache (`remote`).

mod loader;
mod order;
mod remote;
#[path = "../remote_common/mod.rs"]
mod remote_common;
