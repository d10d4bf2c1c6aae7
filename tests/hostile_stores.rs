//! Crafted stores (correctly hashed, so every object is "valid" by its id) that once reached a
//! panic, an abort or a write outside the target: each is now a typed error naming the object.

mod common;

use common::{hand_made, temp_store, tree, write_ref};
use porepatch::convert::ubc::{export_ubc, ExportOptions, IMPORT_BUILDER};
use porepatch::format::manifest::LabelLayout;
use porepatch::format::shard::ShardPlace;
use porepatch::format::{ObjectKind, TableKind};
use porepatch::store::Problem;
use porepatch::{Dataset, Encoding, Error, NoProgress, PairSource, RefExpect, Store};
use serde_json::{json, Value};

/// A raw store with the hand-made version (with 40 random test pairs) at `main`, and its
/// manifest as JSON.
fn good(encoding: Encoding) -> (tempfile::TempDir, Store, Value) {
    let (dir, store) = temp_store(encoding);
    let pairs = PairSource::Random { count: 40, seed: 3 };
    let id = write_ref(&store, "main", &hand_made(), pairs);
    let bytes = store.get(&id, ObjectKind::Manifest, None, 1 << 20).unwrap();
    (dir, store, serde_json::from_slice(&bytes).unwrap())
}

/// Stores a forged manifest (hashed, so its id is right) under ref `bad`.
fn forge(store: &Store, manifest: &Value) {
    let obj = store
        .put(
            ObjectKind::Manifest,
            &porepatch::format::jcs::to_canonical(manifest)
                // A number beyond 2^53 has no canonical form: a hostile writer stores it anyway.
                .unwrap_or_else(|_| serde_json::to_vec(manifest).unwrap()),
        )
        .unwrap();
    store.set_ref("bad", &obj.id, RefExpect::Any).unwrap();
}

#[test]
fn export_never_writes_a_path_taken_from_the_manifest() {
    let (dir, store, mut m) = good(Encoding::Raw);
    m["provenance"]["builder"]["name"] = Value::from(IMPORT_BUILDER);
    for file in [
        "../../escaped_m50.txt",
        "/tmp/porepatch-escaped_m50.txt",
        "m50_4_4_0.txt/../../escaped",
    ] {
        options_with_segment(&mut m, file);
        forge(&store, &m);
        let ds = Dataset::open(&store, "bad").unwrap();
        let out = dir.path().join("out").join("x").join("y");
        let err = export_ubc(&ds, &out, &ExportOptions::default(), &NoProgress).unwrap_err();
        let text = err.to_string();
        assert!(
            matches!(err, Error::InvalidInput { .. })
                && text.contains("m50_segments")
                && text.contains(file),
            "{file}: {text}"
        );
        let escaped: Vec<_> = tree(dir.path())
            .into_keys()
            .filter(|p| p.to_string_lossy().contains("escaped"))
            .collect();
        assert!(escaped.is_empty(), "{file}: wrote {escaped:?}");
        assert!(!std::path::Path::new("/tmp/porepatch-escaped_m50.txt").exists());
    }
    // A well-formed recorded name of the right size is written under that name (rebuilt from
    // its numbers), inside the output directory.
    options_with_segment(&mut m, "m50_4_7_1.txt");
    forge(&store, &m);
    let ds = Dataset::open(&store, "bad").unwrap();
    let out = dir.path().join("ok").join("liberty");
    let report = export_ubc(&ds, &out, &ExportOptions::default(), &NoProgress).unwrap();
    assert_eq!(report.m50[0].file, "m50_4_7_1.txt");
    assert!(out.join("m50_4_7_1.txt").is_file());
}

fn options_with_segment(m: &mut Value, file: &str) {
    m["provenance"]["builder"]["options"] = json!({
        "m50_sizes": [4],
        "m50_segments": [{"file": file, "size": 4, "start": 0, "end": 4}],
    });
}

#[test]
fn forged_m50_sizes_are_refused_before_they_size_anything() {
    let (dir, store, mut m) = good(Encoding::Raw);
    m["provenance"]["builder"]["name"] = Value::from(IMPORT_BUILDER);
    for size in [1u64 << 52, (1u64 << 53) - 1, 41] {
        m["provenance"]["builder"]["options"] = json!({ "m50_sizes": [size] });
        forge(&store, &m);
        let ds = Dataset::open(&store, "bad").unwrap();
        let out = dir.path().join(format!("out{size}"));
        match export_ubc(&ds, &out, &ExportOptions::default(), &NoProgress) {
            Err(Error::LimitExceeded { what, value, limit }) => {
                assert!(what.contains("m50_sizes"), "{what}");
                assert_eq!((value, limit), (size, 40));
            }
            other => panic!("size {size}: {other:?}"),
        }
    }
}

/// A change to a manifest's JSON.
type Edit = Box<dyn Fn(&mut Value)>;

#[test]
fn wrapping_label_and_row_sums_are_invalid_not_a_panic() {
    let (_dir, store, good) = good(Encoding::Raw);
    let cases: Vec<(&str, Edit)> = vec![
        (
            "shards[0].labels",
            Box::new(|m: &mut Value| m["shards"][0]["labels"] = Value::from(u64::MAX)),
        ),
        (
            "shards[0].labels",
            Box::new(|m: &mut Value| {
                // first_label + labels of shard 0 would wrap to shard 1's first label.
                m["shards"][0]["labels"] = Value::from(u64::MAX - 1);
                m["shards"][1]["first_label"] = Value::from(u64::MAX - 1);
            }),
        ),
        (
            "shards[0].rows",
            Box::new(|m: &mut Value| m["shards"][0]["rows"] = Value::from(1u64 << 40)),
        ),
        (
            "patches_train",
            Box::new(|m: &mut Value| {
                let total = m["stats"]["patches_total"].as_u64().unwrap();
                m["stats"]["patches_train"] = Value::from(u64::MAX);
                m["stats"]["patches_test"] = Value::from(total + 1);
                m["stats"]["patches_holdout"] = Value::from(0);
            }),
        ),
        (
            "subjects",
            Box::new(|m: &mut Value| {
                m["stats"]["subjects_ok"] = Value::from(u64::MAX);
                m["stats"]["subjects_failed"] = Value::from(6);
            }),
        ),
        (
            "tables.pairs.rows",
            Box::new(|m: &mut Value| m["tables"]["pairs"]["rows"] = Value::from(1u64 << 33)),
        ),
        (
            "raw_size",
            Box::new(|m: &mut Value| m["shards"][0]["raw_size"] = Value::from(100)),
        ),
    ];
    for (needle, edit) in cases {
        let mut m = good.clone();
        edit(&mut m);
        forge(&store, &m);
        match Dataset::open(&store, "bad") {
            Err(Error::InvalidManifest { reason, .. }) => {
                assert!(reason.contains(needle), "{needle}: {reason}")
            }
            other => panic!("{needle}: expected InvalidManifest, got {other:?}"),
        }
    }
}

#[test]
fn declared_table_sizes_are_checked_before_allocating() {
    for encoding in [Encoding::Raw, Encoding::Zstd] {
        let (_dir, store, good) = good(encoding);
        let real = good["tables"]["points"]["raw_size"].as_u64().unwrap();
        for declared in [1u64 << 52, real + 1] {
            let mut m = good.clone();
            m["tables"]["points"]["raw_size"] = Value::from(declared);
            forge(&store, &m);
            let err = Dataset::open(&store, "bad").unwrap_err();
            let id = good["tables"]["points"]["id"].as_str().unwrap();
            let text = err.to_string();
            assert!(text.contains(id), "{encoding:?} {declared}: {text}");
            match (&err, declared) {
                (Error::LimitExceeded { value, .. }, d) if d == 1 << 52 => {
                    assert_eq!(*value, d)
                }
                (Error::SizeMismatch { expected, .. }, d) if d == real + 1 => {
                    assert_eq!(*expected, d)
                }
                // A zstd store finds out by decoding at most `declared` bytes.
                (Error::BadCompression { .. }, d)
                    if encoding == Encoding::Zstd && d == real + 1 => {}
                other => panic!("{encoding:?} {declared}: {other:?}"),
            }
        }
    }
}

#[test]
fn a_1_1_member_under_format_1_is_invalid() {
    let (_dir, store, good) = good(Encoding::Raw);
    let mut m = good.clone();
    m["tables"]["pairs_hard"] = m["tables"]["pairs"].clone();
    m["tables"]["pairs_hard"]["kind"] = Value::from("table:pairs_hard");
    forge(&store, &m);
    match Dataset::open(&store, "bad") {
        Err(Error::InvalidManifest { reason, .. }) => {
            assert!(
                reason.contains("pairs_hard") && reason.contains("2.1"),
                "{reason}"
            )
        }
        other => panic!("{other:?}"),
    }
    m["format"] = Value::from("porepatch/2.1");
    forge(&store, &m);
    Dataset::open(&store, "bad").expect("the same member under 2.1 is fine");
    for format in [
        "porepatch/2.x",
        "porepatch/2.",
        "porepatch/+1",
        "porepatch/2.1.1",
    ] {
        m["format"] = Value::from(format);
        forge(&store, &m);
        match Dataset::open(&store, "bad") {
            Err(Error::InvalidManifest { reason, .. }) => assert!(reason.contains("format")),
            other => panic!("{format}: {other:?}"),
        }
    }
}

#[test]
fn decode_shard_refuses_label_ranges_past_u32() {
    let (_dir, store, good) = good(Encoding::Raw);
    let shard = &good["shards"][0];
    let id = porepatch::ObjectId::parse(shard["id"].as_str().unwrap()).unwrap();
    let bytes = std::fs::read(store.object_path(&id)).unwrap();
    let rows = shard["rows"].as_u64().unwrap();
    let cases = [(u64::MAX, 2), (u64::from(u32::MAX), 2), (1, u64::MAX)];
    for ((first, labels), layout) in cases
        .into_iter()
        .flat_map(|c| [(c, LabelLayout::Dataset), (c, LabelLayout::Local)])
    {
        let buffer = bytes::Bytes::from(bytes.clone());
        match porepatch::format::shard::decode_shard(
            "s",
            buffer,
            ShardPlace::new(rows, first, labels, layout),
        ) {
            Err(Error::InvalidShard { reason, .. }) => {
                assert!(reason.contains("label"), "{reason}")
            }
            other => panic!("({first}, {labels}): {other:?}"),
        }
    }
}

#[test]
fn refs_and_store_config_are_read_bounded_and_exactly() {
    let (_dir, store, _) = good(Encoding::Raw);
    let ref_path = store.root().join("refs").join("main");
    let id = std::fs::read_to_string(&ref_path).unwrap();
    for (bytes, what) in [
        (id.trim_end().as_bytes().to_vec(), "no newline"),
        (format!("{id}\n").into_bytes(), "two newlines"),
        (vec![b'a'; 10 << 20], "10 MiB"),
        (id.to_uppercase().into_bytes(), "upper case"),
    ] {
        std::fs::write(&ref_path, &bytes).unwrap();
        match store.read_ref("main") {
            Err(Error::InvalidStore { path, reason }) => {
                assert_eq!(path, ref_path, "{what}");
                assert!(
                    reason.contains("SPEC.md §2.5") && reason.len() < 400,
                    "{what}: {reason}"
                );
            }
            other => panic!("{what}: {other:?}"),
        }
    }
    std::fs::write(&ref_path, &id).unwrap();
    assert!(store.read_ref("main").unwrap().is_some());
    let config = store.root().join("porepatch-store.json");
    for text in [
        "{\"encoding\":\"raw\",\"format\":\"porepatch-store/1\",\"extra\":1}\n",
        "{\"encoding\":\"raw\",\"format\":\"porepatch-store/1\"}",
        "{ \"encoding\": \"raw\", \"format\": \"porepatch-store/1\" }\n",
    ] {
        std::fs::write(&config, text).unwrap();
        match Store::open(store.root()) {
            Err(Error::InvalidStore { reason, .. }) => {
                assert!(reason.contains("SPEC.md §2.2"), "{text}: {reason}")
            }
            other => panic!("{text}: {other:?}"),
        }
    }
    std::fs::write(&config, vec![b' '; 1 << 20]).unwrap();
    assert!(matches!(
        Store::open(store.root()),
        Err(Error::InvalidStore { .. })
    ));
}

#[test]
fn table_kinds_in_errors_name_the_table() {
    // The pairs table is validated against the dataset on read: a forged table id that points
    // at another (valid) table of the wrong kind is an InvalidTable naming the kind.
    let (_dir, store, good) = good(Encoding::Raw);
    let mut m = good.clone();
    m["tables"]["pairs"]["id"] = m["tables"]["subjects"]["id"].clone();
    m["tables"]["pairs"]["raw_size"] = m["tables"]["subjects"]["raw_size"].clone();
    m["tables"]["pairs"]["rows"] = m["tables"]["subjects"]["rows"].clone();
    m["pair_source"] = json!({ "source": "explicit" });
    forge(&store, &m);
    let ds = Dataset::open(&store, "bad").unwrap();
    match ds.pairs() {
        Err(Error::InvalidTable { kind, .. }) => {
            assert_eq!(kind, ObjectKind::Table(TableKind::Pairs).as_str())
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn verify_rejects_forged_stats_and_row_counts_naming_the_rule() {
    let cases: Vec<(&str, Edit)> = vec![
        (
            "stats.patches_train",
            Box::new(|m: &mut Value| {
                // The sum still matches the shards: only the subjects table can tell.
                let train = m["stats"]["patches_train"].as_u64().unwrap();
                let test = m["stats"]["patches_test"].as_u64().unwrap();
                m["stats"]["patches_train"] = Value::from(train + 1);
                m["stats"]["patches_test"] = Value::from(test - 1);
            }),
        ),
        (
            "pairs_hard",
            Box::new(|m: &mut Value| {
                m["tables"]["pairs_hard"] = m["tables"]["pairs"].clone();
                m["tables"]["pairs_hard"]["kind"] = Value::from("table:pairs_hard");
            }),
        ),
    ];
    for (needle, edit) in cases {
        let (_dir, store, mut m) = good(Encoding::Raw);
        assert!(porepatch::load::verify_store(&store, &NoProgress)
            .unwrap()
            .is_ok());
        edit(&mut m);
        forge(&store, &m);
        assert_verify_reports(&store, needle, |p| p.problem.contains(needle));
    }
}

#[test]
fn verify_rejects_a_points_table_that_disagrees_with_the_shards() {
    use porepatch::format::tables::encode_points;
    let (_dir, store, mut m) = good(Encoding::Raw);
    let mut points = Dataset::open(&store, "main").unwrap().points().unwrap();
    // Move one view from the last multi-view label to label 0: the n_views total is unchanged,
    // but the shards no longer hold the rows the points table says.
    let last = points.iter().rposition(|p| p.n_views >= 2).unwrap();
    points[last].n_views -= 1;
    points[0].n_views += 1;
    put_table(
        &store,
        &mut m,
        TableKind::Points,
        &encode_points(&points).unwrap(),
    );
    forge(&store, &m);
    assert_verify_reports(&store, "n_views", |p| {
        p.kind == "version" && p.problem.contains("n_views")
    });
}

/// Runs `verify` over the store and asserts that one problem it reports satisfies `found`
/// (`case` names the forged input in the failure message).
fn assert_verify_reports(store: &Store, case: &str, found: impl Fn(&Problem) -> bool) {
    let report = porepatch::load::verify_store(store, &NoProgress).unwrap();
    assert!(
        report.problems.iter().any(found),
        "{case}: {:?}",
        report.problems
    );
}

/// Stores `bytes` as the table of `kind` and points manifest `m` at it.
fn put_table(store: &Store, m: &mut Value, kind: TableKind, bytes: &[u8]) {
    let obj = store.put(ObjectKind::Table(kind), bytes).unwrap();
    m["tables"][kind.name()]["id"] = Value::from(obj.id.to_hex());
    m["tables"][kind.name()]["raw_size"] = Value::from(obj.raw_size);
}

/// Stores `bytes` as a manifest (hashed, so its id is right) under ref `bad`.
fn forge_bytes(store: &Store, bytes: &[u8]) {
    let obj = store.put(ObjectKind::Manifest, bytes).unwrap();
    store.set_ref("bad", &obj.id, RefExpect::Any).unwrap();
}

#[test]
fn verify_and_open_refuse_non_canonical_manifests() {
    let (_dir, store, m) = good(Encoding::Raw);
    let canonical = String::from_utf8(porepatch::format::jcs::to_canonical(&m).unwrap()).unwrap();
    let spaced = canonical.replacen(":", ": ", 1);
    let escaped = canonical.replacen("porepatch/2", "porepatch\\/2", 1);
    let float = canonical.replacen(
        "\"anchor_threshold_px\":5",
        "\"anchor_threshold_px\":5.0",
        1,
    );
    let newline = format!("{canonical}\n");
    assert_ne!(
        float, canonical,
        "the fixture records anchor_threshold_px 5"
    );
    for (what, text) in [
        ("space", spaced),
        ("\\/", escaped),
        ("5.0", float),
        ("newline", newline),
    ] {
        forge_bytes(&store, text.as_bytes());
        match Dataset::open(&store, "bad") {
            Err(Error::InvalidManifest { reason, .. }) => {
                assert!(reason.contains("not canonical JSON"), "{what}: {reason}")
            }
            other => panic!("{what}: {other:?}"),
        }
        assert_verify_reports(&store, what, |p| p.problem.contains("not canonical JSON"));
    }
}

#[test]
fn non_canonical_tables_and_shards_are_refused() {
    let (_dir, store, good) = good(Encoding::Raw);
    // A table with a byte appended after the trailing magic, re-hashed: valid by its id, but
    // not the canonical layout (SPEC.md §4.0).
    let id = porepatch::ObjectId::parse(good["tables"]["pairs"]["id"].as_str().unwrap()).unwrap();
    let mut bytes = std::fs::read(store.object_path(&id)).unwrap();
    let n = bytes.len();
    // Swap the created_by string for another writer's: still Parquet, no longer canonical.
    let at = bytes.windows(9).position(|w| w == b"porepatch").unwrap();
    bytes[at..at + 9].copy_from_slice(b"otherlib!");
    assert_eq!(bytes.len(), n);
    let table = store
        .put(ObjectKind::Table(TableKind::Pairs), &bytes)
        .unwrap();
    let mut m = good.clone();
    m["tables"]["pairs"]["id"] = Value::from(table.id.to_hex());
    forge(&store, &m);
    match Dataset::open(&store, "bad").and_then(|ds| ds.pairs().map(|_| ())) {
        Err(Error::InvalidTable { reason, .. }) => {
            assert!(reason.contains("canonical table layout"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    // A shard whose padding after a column is not zero, re-hashed.
    let shard = &good["shards"][0];
    let id = porepatch::ObjectId::parse(shard["id"].as_str().unwrap()).unwrap();
    let mut bytes = std::fs::read(store.object_path(&id)).unwrap();
    let rows = shard["rows"].as_u64().unwrap() as usize;
    bytes[896 + rows * 4] = 1;
    let obj = store.put(ObjectKind::Shard, &bytes).unwrap();
    let mut m = good.clone();
    m["shards"][0]["id"] = Value::from(obj.id.to_hex());
    forge(&store, &m);
    let ds = Dataset::open(&store, "bad").unwrap();
    match ds.patch(0) {
        Err(Error::InvalidShard { reason, .. }) => assert!(reason.contains("padding"), "{reason}"),
        other => panic!("{other:?}"),
    }
}

/// A forged table edit and the words verify must report for it.
type TableEdit = (
    &'static str,
    Box<
        dyn Fn(
            &mut Vec<porepatch::format::PointRow>,
            &mut Vec<porepatch::format::CameraRow>,
            &mut Vec<porepatch::format::PairRow>,
        ),
    >,
);

#[test]
fn verify_checks_the_per_row_rules() {
    use porepatch::format::tables::{encode_cameras, encode_pairs, encode_points};
    let (_dir, store, good) = good(Encoding::Raw);
    let ds = Dataset::open(&store, "main").unwrap();
    let (points, cameras, pairs) = (
        ds.points().unwrap(),
        ds.cameras().unwrap(),
        ds.pairs().unwrap(),
    );
    let cases: Vec<TableEdit> = vec![
        ("point_id", Box::new(|p, _, _| p[0].point_id += 1000)),
        (
            "anchor_dist_px",
            Box::new(|p, _, _| p[1].anchor_dist_px = 5.5),
        ),
        ("normal", Box::new(|p, _, _| p[2].normal = [0.0, 0.5, 0.5])),
        ("quaternion", Box::new(|_, c, _| c[0].qvec[0] *= 1.01)),
        (
            "outside image",
            Box::new(|_, c, _| c.iter_mut().for_each(|c| c.width = 50)),
        ),
        (
            "is not among subject",
            Box::new(|_, c, _| {
                c.remove(0);
            }),
        ),
        (
            "with itself",
            Box::new(|_, _, r| r[0].patch_b = r[0].patch_a),
        ),
    ];
    for (words, edit) in cases {
        let (mut p, mut c, mut r) = (points.clone(), cameras.clone(), pairs.clone());
        edit(&mut p, &mut c, &mut r);
        let mut m = good.clone();
        put_table(
            &store,
            &mut m,
            TableKind::Points,
            &encode_points(&p).unwrap(),
        );
        put_table(
            &store,
            &mut m,
            TableKind::Cameras,
            &encode_cameras(&c).unwrap(),
        );
        let pairs_bytes = encode_pairs(TableKind::Pairs, &r).unwrap();
        put_table(&store, &mut m, TableKind::Pairs, &pairs_bytes);
        m["tables"]["cameras"]["rows"] = Value::from(c.len());
        forge(&store, &m);
        assert_verify_reports(&store, words, |p| {
            p.problem.contains(words) && p.problem.contains("§5.4")
        });
    }
}

#[test]
fn verify_bounds_a_forged_zstd_shard_size_by_its_rows() {
    let (_dir, store, good) = good(Encoding::Zstd);
    let mut m = good.clone();
    m["shards"][0]["raw_size"] = Value::from(1u64 << 40);
    forge(&store, &m);
    assert_verify_reports(&store, "forged shard raw_size", |p| {
        p.kind == "version" && p.problem.contains("declared raw_size")
    });
}

#[test]
fn entries_of_refs_that_are_not_ref_names_are_ignored_not_errors() {
    let (_dir, store, _) = good(Encoding::Raw);
    let refs = store.root().join("refs");
    let id = std::fs::read(refs.join("main")).unwrap();
    // A hidden file, an editor backup and junk: none is a ref (SPEC.md §2.5).
    std::fs::write(refs.join(".hidden"), &id).unwrap();
    std::fs::write(refs.join("-dash"), b"junk").unwrap();
    std::fs::write(refs.join("main~"), &id).unwrap();
    let report = porepatch::load::verify_store(&store, &NoProgress).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.refs, 1);
    assert_eq!(report.ignored_ref_entries, ["-dash", ".hidden", "main~"]);
    assert_eq!(store.refs().unwrap().len(), 1);
    // gc treats them as no roots either, and keeps every file under refs/.
    store.gc().unwrap();
    assert!(refs.join(".hidden").is_file() && refs.join("-dash").is_file());
    // Asked for by name, such a name is refused.
    for name in [".hidden", "-dash", "main~"] {
        let err = store.resolve(name).unwrap_err();
        assert!(matches!(err, Error::InvalidName { .. }), "{name}: {err}");
    }
}
