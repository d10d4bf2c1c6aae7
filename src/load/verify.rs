//! [`verify_store`]: everything [`Store::verify`] checks (every object re-hashed, refs, manifests)
//! plus the rules only a reader of the tables and shards can check (SPEC.md §3.3, §4, §5.4):
//! table row counts and schemas, the points table's `n_views` against every shard's rows and
//! labels, the subjects table against the manifest's `stats`, and the pairs tables' indices and
//! `is_match`.

use super::{Dataset, OpenOptions};
use crate::error::Result;
use crate::progress::Progress;
use crate::store::{Encoding, Problem, Store, VerifyReport};

/// Verifies a store completely; problems are collected, never returned as errors, so one report
/// names them all. Never modifies the store.
pub fn verify_store(store: &Store, progress: &dyn Progress) -> Result<VerifyReport> {
    let mut report = store.verify(progress)?;
    let versions = store.readable_versions()?;
    progress.stage("verify versions", versions.len() as u64);
    for id in versions {
        if let Err(e) = check_version(store, &id.to_hex()) {
            report.problems.push(Problem {
                object: id.to_hex(),
                kind: "version".into(),
                problem: e.to_string(),
            });
        }
        progress.advance(1);
    }
    Ok(report)
}

/// Opens a version (tables and their cross-checks) and decodes every shard and pairs table.
fn check_version(store: &Store, id: &str) -> Result<()> {
    // Objects were hashed by Store::verify; this pass checks structure and agreement.
    let ds = Dataset::open_with(store, id, OpenOptions::default())?;
    // Shards of a raw store are mapped in place. A zstd store would materialize them into
    // `cache/`, and verify never writes: there the shard rows are checked against the tables
    // through the manifest only (Dataset::open), and every object was hashed above.
    if store.encoding() == Encoding::Raw {
        for s in 0..ds.num_shards() {
            ds.shard_pixels(s)?;
        }
    }
    ds.cameras()?;
    ds.pairs()?;
    ds.pairs_hard()?;
    Ok(())
}
