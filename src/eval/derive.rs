//! Derived versions: a new manifest over an existing version's objects plus new tables.
//!
//! Shards and tables are content-addressed, so a derived version references the base's objects
//! by id and only stores what is new (here: a `pairs_hard` table). The base becomes its parent.

use std::collections::BTreeMap;

use serde_json::Value;

use crate::error::{Error, Result};
use crate::format::manifest::{created_now, TableRef, FORMAT_2_1};
use crate::format::tables::encode_pairs;
use crate::format::{ObjectKind, PairRow, TableKind, VersionId};
use crate::load::Dataset;
use crate::store::Store;

/// The builder name a version with mined pairs records (SPEC.md §4.5).
pub const DERIVE_BUILDER: &str = "porepatch mine";

/// How a derived version describes itself.
#[derive(Clone, Debug, Default)]
pub struct DeriveOptions {
    /// Version label of the new version (default: the base's).
    pub label: Option<String>,
    /// Recorded under `provenance.builder.options.<key>` (e.g. the mining settings), next to the
    /// base's options, which are kept.
    pub record: BTreeMap<String, Value>,
}

/// Commits a version equal to `base` plus `table:pairs_hard` = `pairs`, with `base` as its only
/// parent and format `porepatch/2.1` (or the base's, when later). `store` must be the store `base` was opened from (the
/// new manifest references its objects). Every pair is checked: both patches in range, the
/// rows canonical (SPEC.md §4.5) and `is_match` equal to label equality.
pub fn derive_with_hard_pairs(
    store: &Store,
    base: &Dataset,
    pairs: &[PairRow],
    options: &DeriveOptions,
) -> Result<VersionId> {
    let n = base.len();
    for (row, p) in pairs.iter().enumerate() {
        let what = format!("pairs_hard[{row}]");
        for patch in [p.patch_a, p.patch_b] {
            if patch as usize >= n {
                return Err(Error::input(
                    &what,
                    patch,
                    format!("patch index must be < {n} (the version's patch count)"),
                ));
            }
        }
        let after_previous = row == 0 || {
            let q = &pairs[row - 1];
            (q.patch_a, q.patch_b) < (p.patch_a, p.patch_b)
        };
        if p.patch_a >= p.patch_b || !after_previous {
            return Err(Error::input(
                &what,
                format!("({}, {})", p.patch_a, p.patch_b),
                "rows must be canonical: patch_a < patch_b, sorted by (patch_a, patch_b), unique (SPEC.md §4.5)",
            ));
        }
        let same = base.label_of(p.patch_a as usize)? == base.label_of(p.patch_b as usize)?;
        if same != p.is_match {
            return Err(Error::input(
                &what,
                p.is_match,
                "is_match must equal label(patch_a) == label(patch_b)",
            ));
        }
    }
    // The base's objects must be in this store, or the new manifest would dangle.
    if !store.contains(&base.id()) {
        return Err(Error::ObjectMissing {
            id: base.id().to_hex(),
            kind: ObjectKind::Manifest.to_string(),
            store: store.origin(),
        });
    }
    let bytes = encode_pairs(TableKind::PairsHard, pairs)?;
    let object = store.put(ObjectKind::Table(TableKind::PairsHard), &bytes)?;
    let mut manifest = base.manifest().clone();
    // 2.1 for the new member, unless the base already needs a later minor (local-labels: 2.2).
    if manifest.format_minor() < 1 {
        manifest.format = FORMAT_2_1.to_string();
    }
    manifest.parents = vec![base.id()];
    manifest.created = created_now()?;
    // The tool that wrote this version; the base's builder options are kept below.
    manifest.provenance.builder.name = DERIVE_BUILDER.to_string();
    manifest.provenance.builder.version = env!("CARGO_PKG_VERSION").to_string();
    if let Some(label) = &options.label {
        manifest.label = label.clone();
    }
    manifest.tables.pairs_hard = Some(TableRef {
        id: object.id,
        kind: object.kind,
        raw_size: object.raw_size,
        rows: pairs.len() as u64,
    });
    for (key, value) in &options.record {
        manifest
            .provenance
            .builder
            .options
            .insert(key.clone(), value.clone());
    }
    manifest.validate("<derived manifest>")?;
    store.put_manifest(&manifest)
}
