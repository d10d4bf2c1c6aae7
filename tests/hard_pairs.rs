//! `table:pairs_hard` (SPEC §4.5): derived versions, reader checks, and the mining kernel
//! against a brute-force reference.

use porepatch::eval::mine::mine_from_descriptors;
use porepatch::eval::{derive_with_hard_pairs, DeriveOptions};
use porepatch::format::{PairRow, Split};
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::{Dataset, Error, NoProgress, Store};

fn procedural_store(subjects: usize) -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::create(dir.path().join("s"), porepatch::Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects,
        labels_per_subject: 20,
        views: 3,
        test_every: 2,
        seed: 5,
    };
    write_procedural_version(&store, &spec, "base", &NoProgress).unwrap();
    (dir, store)
}

/// Deterministic pseudo-random descriptors quantized to few values, so ties are common.
fn descriptors(n: usize, dim: usize, levels: u32) -> Vec<f32> {
    let mut rng = porepatch::rng::SplitMix64::new(11);
    (0..n * dim)
        .map(|_| rng.below(u64::from(levels)) as f32 / levels as f32)
        .collect()
}

/// The definition of SPEC §4.5, written as plainly as possible.
fn brute_force(
    ds: &Dataset,
    ranges: &[std::ops::Range<u32>],
    x: &[f32],
    dim: usize,
    k: usize,
) -> Vec<PairRow> {
    let mut out = Vec::new();
    let mut offset = 0usize;
    for r in ranges {
        let n = r.len();
        let row = |i: usize| &x[(offset + i) * dim..(offset + i + 1) * dim];
        let d = |i: usize, j: usize| -> f32 {
            let mut acc = [0f32; 8];
            for (c, (a, b)) in row(i).iter().zip(row(j)).enumerate() {
                acc[c % 8] += (a - b) * (a - b);
            }
            acc.iter().sum()
        };
        let label = |i: usize| ds.label_of(r.start as usize + i).unwrap();
        for a in 0..n {
            let mut neg: Vec<(f32, usize)> = (0..n)
                .filter(|&j| label(j) != label(a))
                .map(|j| (d(a, j), j))
                .collect();
            neg.sort_by(|p, q| p.0.total_cmp(&q.0).then(p.1.cmp(&q.1)));
            // The next patch of the label, cyclically.
            let same: Vec<usize> = (0..n).filter(|&j| label(j) == label(a)).collect();
            let at = same.iter().position(|&j| j == a).unwrap();
            let pos: Vec<(f32, usize)> = (same.len() > 1)
                .then(|| (0.0, same[(at + 1) % same.len()]))
                .into_iter()
                .collect();
            let ga = r.start + a as u32;
            let canon = |j: usize, m: bool| {
                let b = r.start + j as u32;
                PairRow {
                    patch_a: ga.min(b),
                    patch_b: ga.max(b),
                    is_match: m,
                }
            };
            out.extend(pos.first().map(|&(_, j)| canon(j, true)));
            out.extend(neg.iter().take(k).map(|&(_, j)| canon(j, false)));
        }
        offset += n;
    }
    out.sort_by_key(|p| (p.patch_a, p.patch_b));
    out.dedup();
    out
}

#[test]
fn mining_kernel_equals_brute_force_with_ties() {
    let (_dir, store) = procedural_store(4);
    let ds = Dataset::open(&store, "base").unwrap();
    let view = ds.split(Split::Test);
    let ranges = view.ranges().to_vec();
    assert!(ranges.len() >= 2, "two test subjects, mined separately");
    let n = view.len();
    for (dim, levels, k) in [(16, 3, 4), (13, 2, 1), (8, 50, 7)] {
        let x = descriptors(n, dim, levels);
        let got = mine_from_descriptors(&ds, &ranges, &x, dim, k).unwrap();
        assert_eq!(
            got,
            brute_force(&ds, &ranges, &x, dim, k),
            "dim {dim} levels {levels} k {k}"
        );
        // Thread count does not change the result.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let single = pool.install(|| mine_from_descriptors(&ds, &ranges, &x, dim, k).unwrap());
        assert_eq!(got, single);
    }
}

#[test]
fn mining_rejects_a_wrong_descriptor_count() {
    let (_dir, store) = procedural_store(2);
    let ds = Dataset::open(&store, "base").unwrap();
    let ranges = ds.split(Split::Test).ranges().to_vec();
    let err = mine_from_descriptors(&ds, &ranges, &[0.0; 7], 4, 2).unwrap_err();
    assert!(err.to_string().contains("descriptors"), "{err}");
}

#[test]
fn derived_version_shares_objects_and_round_trips_pairs_hard() {
    let (_dir, store) = procedural_store(2);
    let base = Dataset::open(&store, "base").unwrap();
    assert_eq!(base.pairs_hard().unwrap(), None);
    let ranges = base.split(Split::Test).ranges().to_vec();
    let x = descriptors(base.split(Split::Test).len(), 8, 4);
    let pairs = mine_from_descriptors(&base, &ranges, &x, 8, 3).unwrap();
    assert!(pairs.iter().any(|p| p.is_match) && pairs.iter().any(|p| !p.is_match));
    let id = derive_with_hard_pairs(&store, &base, &pairs, &DeriveOptions::default()).unwrap();
    store
        .set_ref("hard", &id, porepatch::RefExpect::Absent)
        .unwrap();
    let derived = Dataset::open(&store, "hard").unwrap();
    let m = derived.manifest();
    assert_eq!(m.format, "porepatch/2.1");
    assert_eq!(m.provenance.builder.name, porepatch::eval::DERIVE_BUILDER);
    assert_eq!(m.parents, vec![base.id()]);
    assert_eq!(m.shards, base.manifest().shards, "shards are shared by id");
    assert_eq!(m.tables.pairs, base.manifest().tables.pairs);
    assert_eq!(derived.pairs_hard().unwrap(), Some(pairs.clone()));
    assert_eq!(derived.pairs().unwrap(), base.pairs().unwrap());
    assert_eq!(derived.len(), base.len());
    let report = store.verify(&NoProgress).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    // gc keeps the new table: the derived version reaches it.
    store.gc().unwrap();
    assert_eq!(
        Dataset::open(&store, "hard").unwrap().pairs_hard().unwrap(),
        Some(pairs)
    );
    // The 2.1 manifest names the table with its kind.
    let json = String::from_utf8(m.to_canonical_json().unwrap()).unwrap();
    assert!(json.contains("\"pairs_hard\":{\"id\":"), "{json}");
    assert!(json.contains("\"kind\":\"table:pairs_hard\""));
}

#[test]
fn derive_checks_every_pair() {
    let (_dir, store) = procedural_store(2);
    let base = Dataset::open(&store, "base").unwrap();
    let n = base.len() as u32;
    let out_of_range = [PairRow {
        patch_a: 0,
        patch_b: n,
        is_match: false,
    }];
    let err = derive_with_hard_pairs(&store, &base, &out_of_range, &DeriveOptions::default())
        .unwrap_err();
    assert!(matches!(err, Error::InvalidInput { .. }), "{err}");
    assert!(err.to_string().contains("pairs_hard[0]"), "{err}");
    // Patches 0 and 1 share label 0 (3 views per label): claiming a non-match is refused.
    assert_eq!(base.label_of(0).unwrap(), base.label_of(1).unwrap());
    let wrong = [
        PairRow {
            patch_a: 0,
            patch_b: 1,
            is_match: true,
        },
        PairRow {
            patch_a: 0,
            patch_b: 2,
            is_match: false,
        },
    ];
    let err = derive_with_hard_pairs(&store, &base, &wrong, &DeriveOptions::default()).unwrap_err();
    assert!(
        err.to_string().contains("pairs_hard[1]") && err.to_string().contains("is_match"),
        "{err}"
    );
    // Rows out of the canonical order are refused before they are written.
    for rows in [[(3, 0), (4, 5)], [(0, 3), (0, 3)], [(0, 4), (0, 3)]] {
        let pairs: Vec<PairRow> = rows
            .iter()
            .map(|&(a, b)| PairRow {
                patch_a: a,
                patch_b: b,
                is_match: false,
            })
            .collect();
        let err =
            derive_with_hard_pairs(&store, &base, &pairs, &DeriveOptions::default()).unwrap_err();
        assert!(err.to_string().contains("canonical"), "{rows:?}: {err}");
    }
}

#[test]
fn reader_checks_a_pairs_hard_table_written_by_someone_else() {
    use porepatch::format::manifest::TableRef;
    use porepatch::format::tables::encode_pairs;
    use porepatch::format::{ObjectKind, TableKind};
    let (_dir, store) = procedural_store(2);
    let base = Dataset::open(&store, "base").unwrap();
    // A hostile writer stores an is_match flag that contradicts the labels.
    let rows = [PairRow {
        patch_a: 0,
        patch_b: 1,
        is_match: false,
    }];
    let bytes = encode_pairs(TableKind::PairsHard, &rows).unwrap();
    let obj = store
        .put(ObjectKind::Table(TableKind::PairsHard), &bytes)
        .unwrap();
    let mut m = base.manifest().clone();
    m.format = "porepatch/2.1".into();
    m.tables.pairs_hard = Some(TableRef {
        id: obj.id,
        kind: obj.kind,
        raw_size: obj.raw_size,
        rows: 1,
    });
    let id = store.put_manifest(&m).unwrap();
    let ds = Dataset::open(&store, &id.to_hex()).unwrap();
    let err = ds.pairs_hard().unwrap_err();
    assert!(
        err.to_string().contains("row 0") && err.to_string().contains("is_match"),
        "{err}"
    );
    // Rows that break the table's canonical order (a < b, sorted, unique) are refused by the
    // reader too: each table is checked alone, before its labels.
    for rows in [[(3u32, 0u32), (4, 5)], [(0, 3), (0, 3)], [(0, 4), (0, 3)]] {
        let rows: Vec<PairRow> = rows
            .iter()
            .map(|&(a, b)| PairRow {
                patch_a: a,
                patch_b: b,
                is_match: base.label_of(a as usize).unwrap() == base.label_of(b as usize).unwrap(),
            })
            .collect();
        let bytes = encode_pairs(TableKind::PairsHard, &rows).unwrap();
        let obj = store
            .put(ObjectKind::Table(TableKind::PairsHard), &bytes)
            .unwrap();
        let mut m = m.clone();
        m.tables.pairs_hard = Some(TableRef {
            id: obj.id,
            kind: obj.kind,
            raw_size: obj.raw_size,
            rows: 2,
        });
        let id = store.put_manifest(&m).unwrap();
        let err = Dataset::open(&store, &id.to_hex())
            .unwrap()
            .pairs_hard()
            .unwrap_err();
        assert!(
            err.to_string().contains("canonical rows"),
            "{rows:?}: {err}"
        );
    }
    // A wrong kind for the member is refused when the manifest is read.
    let mut bad = m.clone();
    bad.tables.pairs_hard.as_mut().unwrap().kind = ObjectKind::Table(TableKind::Pairs);
    let id = store.put_manifest(&bad).unwrap();
    let err = Dataset::open(&store, &id.to_hex()).unwrap_err();
    assert!(err.to_string().contains("tables.pairs_hard.kind"), "{err}");
}
