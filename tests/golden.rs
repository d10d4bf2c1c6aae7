//! The golden store: fixed inputs (`common::hand_made`, frozen) give fixed bytes. Its version
//! ids are pinned here, so any change to the bytes the format writes (shard template, canonical
//! Parquet, canonical JSON, label or pair order) fails this test, and must be a deliberate
//! decision: a format version bump (SPEC.md §5.2), with the new ids pinned in the same commit.
//! `tests/python/test_independent_writer.py` shows another implementation reproduces such ids.

mod common;

use std::collections::BTreeMap;

use common::{hand_made, options, temp_store, write_version, CREATED};
use porepatch::eval::DeriveOptions;
use porepatch::format::{PairRow, Split};
use porepatch::{Dataset, Encoding, PairSource, RefExpect};

/// The version id of `hand_made()` with 40 random pairs (seed 7), format `porepatch/2`.
const GOLDEN_BASE: &str = "4ede541cff07240292bc748fdf70777372b7f0d4390aad891637e8fb6f5daabe";
/// Its derived version with two hard pairs, format `porepatch/2.1`.
const GOLDEN_DERIVED: &str = "15726b2df934001f3cdc6947c8745c8e38053adaea22e3e37b3633db0f02113b";

#[test]
fn golden_version_ids_are_pinned_in_every_encoding() {
    // The derived version's `created` comes from SOURCE_DATE_EPOCH (the only test in this
    // binary, so no other thread reads the environment).
    std::env::set_var("SOURCE_DATE_EPOCH", "1700000000");
    for encoding in [Encoding::Raw, Encoding::Zstd] {
        let (_dir, store) = temp_store(encoding);
        let base = write_version(
            &store,
            &hand_made(),
            options("golden", PairSource::Random { count: 40, seed: 7 }),
            // Small shards: subjects split into several shards at label boundaries.
            Some(4 * 4096),
        );
        store.set_ref("golden", &base, RefExpect::Any).unwrap();
        let ds = Dataset::open(&store, "golden").unwrap();
        let m = ds.manifest();
        let ids: BTreeMap<String, String> = m
            .objects()
            .iter()
            .map(|o| (o.kind.to_string(), o.id.to_hex()))
            .collect();
        assert_eq!(
            base.to_hex(),
            GOLDEN_BASE,
            "{encoding:?}: the golden version id changed; objects now {ids:#?}"
        );
        let a = ds.split(Split::Test).ranges()[0].start;
        // Canonical rows (SPEC.md §4.5): a < b, sorted.
        let hard = [
            PairRow {
                patch_a: 0,
                patch_b: a,
                is_match: false,
            },
            PairRow {
                patch_a: a,
                patch_b: a + 1,
                is_match: ds.label_of(a as usize).unwrap() == ds.label_of(a as usize + 1).unwrap(),
            },
        ];
        let derived = porepatch::eval::derive_with_hard_pairs(
            &store,
            &ds,
            &hard,
            &DeriveOptions {
                label: Some("golden-hard".into()),
                record: BTreeMap::new(),
            },
        )
        .unwrap();
        assert_eq!(derived.to_hex(), GOLDEN_DERIVED, "{encoding:?}");
        assert_eq!(m.created, CREATED);
        let report = porepatch::load::verify_store(&store, &porepatch::NoProgress).unwrap();
        assert!(report.problems.is_empty(), "{:?}", report.problems);
    }
}
