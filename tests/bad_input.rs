//! Bad input gives typed errors naming what is wrong, never a panic.

mod common;

use common::{hand_made, options, subject, temp_store, write_ref, Input};
use porepatch::format::{ObjectKind, PairRow, Split, PATCH_BYTES};
use porepatch::{
    Dataset, Encoding, Error, NoProgress, Normalize, ObjectId, PairSource, RefExpect, Store,
    SubjectInput, VersionWriter,
};
use serde_json::Value;

/// A store with a good version at `main`, and that version's manifest as JSON.
fn good_store() -> (tempfile::TempDir, Store, Value) {
    let (dir, store) = temp_store(Encoding::Raw);
    let id = write_ref(&store, "main", &hand_made(), PairSource::None);
    let bytes = std::fs::read(store.object_path(&id)).unwrap();
    (dir, store, serde_json::from_slice(&bytes).unwrap())
}

/// Stores `manifest` as a manifest object, points `ref_name` at it and opens it.
fn open_crafted(store: &Store, ref_name: &str, manifest: &Value) -> porepatch::Result<Dataset> {
    let bytes = porepatch::format::jcs::to_canonical(manifest).unwrap();
    let obj = store.put(ObjectKind::Manifest, &bytes).unwrap();
    store.set_ref(ref_name, &obj.id, RefExpect::Any).unwrap();
    Dataset::open(store, ref_name)
}

fn invalid_manifest_reason(result: porepatch::Result<Dataset>) -> String {
    match result {
        Err(Error::InvalidManifest { reason, .. }) => reason,
        other => panic!("expected InvalidManifest, got {other:?}"),
    }
}

#[test]
fn manifest_missing_field_is_named() {
    let (_d, store, good) = good_store();
    assert!(
        open_crafted(&store, "same", &good).is_ok(),
        "the untouched manifest opens"
    );
    for (path, field) in [
        (&[][..], "label"),
        (&[][..], "shards"),
        (&["provenance"][..], "source"),
        (&["provenance", "generator"][..], "architecture"),
        (&["stats"][..], "patches_total"),
        (&["tables", "points"][..], "raw_size"),
    ] {
        let mut m = good.clone();
        let mut obj = &mut m;
        for p in path {
            obj = obj.get_mut(*p).unwrap();
        }
        assert!(obj.as_object_mut().unwrap().remove(field).is_some());
        let reason = invalid_manifest_reason(open_crafted(&store, "bad", &m));
        assert!(reason.contains(field), "missing {path:?}.{field}: {reason}");
    }
}

#[test]
fn manifest_wrong_type_is_named() {
    let (_d, store, good) = good_store();
    let mut unnamed = Vec::new();
    for (path, value) in [
        (&["label"][..], Value::from(5)),
        (&["parents"][..], Value::from("none")),
        (&["created"][..], Value::Null),
        (&["required_features"][..], Value::from(7)),
        (&["stats", "patches_train"][..], Value::from("many")),
        (
            &["provenance", "anchor_threshold_px"][..],
            Value::from("five"),
        ),
    ] {
        let mut m = good.clone();
        let mut slot = &mut m;
        for p in path {
            slot = slot.get_mut(*p).unwrap();
        }
        *slot = value.clone();
        let reason = invalid_manifest_reason(open_crafted(&store, "bad", &m));
        let field = path.last().unwrap();
        if !reason.contains(field) {
            unnamed.push(format!("{} = {value}: {reason:?}", path.join(".")));
        }
    }
    assert!(
        unnamed.is_empty(),
        "InvalidManifest must name the offending field:\n{}",
        unnamed.join("\n")
    );
}

#[test]
fn manifest_broken_rules_are_invalid() {
    let (_d, store, good) = good_store();
    let mut m = good.clone();
    m["stats"]["patches_total"] = Value::from(1);
    let reason = invalid_manifest_reason(open_crafted(&store, "bad", &m));
    assert!(reason.contains("patches_total"), "{reason}");
    let mut m = good.clone();
    m["provenance"]["patch_size"] = Value::from(32);
    let reason = invalid_manifest_reason(open_crafted(&store, "bad", &m));
    assert!(reason.contains("patch_size"), "{reason}");
    let mut m = good.clone();
    m["shards"][1]["first_label"] = Value::from(0);
    let reason = invalid_manifest_reason(open_crafted(&store, "bad", &m));
    assert!(reason.contains("first_label"), "{reason}");
    let mut m = good.clone();
    m["tables"]["points"]["kind"] = Value::from("table:pairs");
    let reason = invalid_manifest_reason(open_crafted(&store, "bad", &m));
    assert!(reason.contains("tables.points.kind"), "{reason}");
    for format in ["porepatch", "other/1", "porepatch/x"] {
        let mut m = good.clone();
        m["format"] = Value::from(format);
        let reason = invalid_manifest_reason(open_crafted(&store, "bad", &m));
        assert!(reason.contains("format"), "{format}: {reason}");
    }
    // Not JSON at all.
    let obj = store.put(ObjectKind::Manifest, b"{not json").unwrap();
    store.set_ref("bad", &obj.id, RefExpect::Any).unwrap();
    assert!(matches!(
        Dataset::open(&store, "bad"),
        Err(Error::InvalidManifest { .. })
    ));
}

#[test]
fn newer_format_and_unknown_features_are_refused() {
    let (_d, store, good) = good_store();
    let mut m = good.clone();
    m["format"] = Value::from("porepatch/3");
    // A newer manifest may not match this reader's schema at all: still "newer".
    m.as_object_mut().unwrap().remove("stats");
    match open_crafted(&store, "new", &m) {
        Err(e @ Error::UnsupportedFormat { .. }) => {
            assert!(
                e.to_string().contains("newer data: upgrade porepatch"),
                "{e}"
            )
        }
        other => panic!("{other:?}"),
    }
    // Format 1 (before canonical tables and RFC 8785 numbers) is older data.
    let mut m = good.clone();
    m["format"] = Value::from("porepatch/1");
    match open_crafted(&store, "old", &m) {
        Err(e @ Error::UnsupportedFormat { .. }) => {
            assert!(
                e.to_string().contains("\"porepatch/1\"") && e.to_string().contains("older data"),
                "{e}"
            )
        }
        other => panic!("{other:?}"),
    }
    let mut m = good.clone();
    m["required_features"] = serde_json::json!(["x-new"]);
    match open_crafted(&store, "new", &m) {
        Err(Error::UnknownFeature { feature, .. }) => assert_eq!(feature, "x-new"),
        other => panic!("{other:?}"),
    }
    // A newer minor version of format 2 with an extra member still opens.
    let mut m = good.clone();
    m["format"] = Value::from("porepatch/2.3");
    m["x_future_member"] = Value::from(1);
    assert!(open_crafted(&store, "minor", &m).is_ok());
}

#[test]
fn bad_ref_names_and_object_ids() {
    let (_d, store, _) = good_store();
    let id = store.read_ref("main").unwrap().unwrap();
    for name in [
        "../x",
        "a/b",
        ".hidden",
        "",
        "-dash",
        "x y",
        "a\\b",
        &"r".repeat(129),
    ] {
        for result in [
            store.set_ref(name, &id, RefExpect::Any).err(),
            store.read_ref(name).err(),
        ] {
            match result {
                Some(Error::InvalidName { what, .. }) => assert_eq!(what, "ref name"),
                other => panic!("ref name {name:?}: {other:?}"),
            }
        }
        assert!(Dataset::open(&store, name).is_err());
    }
    assert!(!store.root().join("x").exists());
    assert!(!store.root().parent().unwrap().join("x").exists());
    store
        .set_ref(&"r".repeat(128), &id, RefExpect::Any)
        .unwrap();
    store.set_ref("ok.name_1-2", &id, RefExpect::Any).unwrap();

    let hex = id.to_hex();
    for text in [
        "../../etc/passwd".to_string(),
        format!("../{}", &hex[3..]),
        format!("{}/{}", &hex[..2], &hex[3..]),
        hex.to_uppercase(),
        hex[..63].to_string(),
        format!("{hex}0"),
        String::new(),
    ] {
        match ObjectId::parse(&text) {
            Err(Error::InvalidName { what, .. }) => assert_eq!(what, "object id"),
            other => panic!("{text:?}: {other:?}"),
        }
    }
    // A ref may only point at an object the store holds.
    let absent = ObjectId::of(b"no such manifest");
    match store.set_ref("dangling", &absent, RefExpect::Any) {
        Err(Error::ObjectMissing { id, .. }) => assert_eq!(id, absent.to_hex()),
        other => panic!("{other:?}"),
    }
    assert_eq!(store.read_ref("dangling").unwrap(), None);
    assert!(matches!(
        Dataset::open(&store, "nope"),
        Err(Error::RefNotFound { .. })
    ));
    // A ref file holding garbage is reported, not trusted.
    std::fs::write(store.root().join("refs").join("junk"), "../../etc\n").unwrap();
    assert!(matches!(
        store.read_ref("junk"),
        Err(Error::InvalidStore { .. })
    ));
}

#[test]
fn out_of_range_indices() {
    let (_d, store, _) = good_store();
    let ds = Dataset::open(&store, "main").unwrap();
    let n = ds.len();
    let oob = |r: porepatch::Result<()>, what: &str, want: u64| match r {
        Err(Error::IndexOutOfRange { index, .. }) => assert_eq!(index, want, "{what}"),
        other => panic!("{what}: {other:?}"),
    };
    for i in [n, n + 1, usize::MAX / 2] {
        oob(ds.patch(i).map(drop), "patch", i as u64);
        oob(ds.meta(i).map(drop), "meta", i as u64);
        oob(ds.label_of(i).map(drop), "label_of", i as u64);
    }
    let labels = ds.num_labels() as u32;
    oob(ds.patches_of(labels).map(drop), "patches_of", labels.into());
    oob(
        ds.patches_of(u32::MAX).map(drop),
        "patches_of",
        u32::MAX.into(),
    );
    oob(
        ds.shard_pixels(ds.num_shards()).map(drop),
        "shard_pixels",
        ds.num_shards() as u64,
    );
    let train = ds.train();
    oob(
        train.global(train.len()).map(drop),
        "View::global",
        train.len() as u64,
    );
    oob(
        train.patch(train.len()).map(drop),
        "View::patch",
        train.len() as u64,
    );
    let failed = ds.subject("delta").unwrap();
    oob(failed.global(0).map(drop), "empty view", 0);
    // Gathers with an index past the end.
    let mut out = vec![0u8; 2 * PATCH_BYTES];
    oob(ds.gather(&[0, n as u32], &mut out), "gather", n as u64);
    let mut f = vec![0f32; 2 * 32 * 32];
    oob(
        ds.gather_f32(&[n as u32, 0], 32, Normalize::Unit, &mut f),
        "gather_f32",
        n as u64,
    );
    oob(
        train.gather(&[train.len() as u32], &mut out[..PATCH_BYTES]),
        "View::gather",
        train.len() as u64,
    );
    // The last valid indices work.
    ds.patch(n - 1).unwrap();
    ds.patches_of(labels - 1).unwrap();
}

#[test]
fn gather_buffer_and_size_are_checked() {
    let (_d, store, _) = good_store();
    let ds = Dataset::open(&store, "main").unwrap();
    let idx = [0u32, 1, 2];
    let invalid = |r: porepatch::Result<()>, what: &str| match r {
        Err(Error::InvalidInput { .. }) => {}
        other => panic!("{what}: {other:?}"),
    };
    for len in [0, 3 * PATCH_BYTES - 1, 3 * PATCH_BYTES + 1, 4 * PATCH_BYTES] {
        let mut out = vec![0u8; len];
        invalid(ds.gather(&idx, &mut out), "gather buffer");
    }
    for len in [0, 3 * 1024 - 1, 3 * 4096] {
        let mut out = vec![0f32; len];
        invalid(
            ds.gather_f32(&idx, 32, Normalize::None, &mut out),
            "gather_f32 buffer",
        );
    }
    for size in [0, 16, 48, 63, 65, 128] {
        let mut out = vec![0f32; 3 * size * size];
        invalid(
            ds.gather_f32(&idx, size, Normalize::None, &mut out),
            "gather_f32 size",
        );
    }
    let mut out = vec![0f32; 3 * 48 * 48];
    invalid(
        ds.train()
            .gather_f32(&idx, 48, Normalize::PerPatch, &mut out),
        "View size 48",
    );
}

fn add_err(store: &Store, first: Option<SubjectInput>, bad: SubjectInput) -> Error {
    let mut w = VersionWriter::new(store).unwrap();
    if let Some(s) = first {
        w.add_subject(s).unwrap();
    }
    w.add_subject(bad).expect_err("bad subject accepted")
}

fn base() -> SubjectInput {
    match hand_made().remove(1) {
        Input::Ok(s) => s, // alpha: cameras 2, 5, 10; points 3, 17, 42, 900
        Input::Failed { .. } => unreachable!(),
    }
}

fn assert_input(e: Error, needle: &str) {
    match e {
        Error::InvalidInput { what, value, rule } => {
            let all = format!("{what} {value} {rule}");
            assert!(all.contains(needle), "{all:?} should mention {needle:?}");
        }
        other => panic!("expected InvalidInput mentioning {needle:?}, got {other:?}"),
    }
}

#[test]
fn writer_rejects_bad_subjects() {
    let (_d, store) = temp_store(Encoding::Raw);
    // Duplicate subject, also across add_subject / add_failed.
    assert_input(add_err(&store, Some(base()), base()), "alpha");
    let mut w = VersionWriter::new(&store).unwrap();
    w.add_failed("f", Split::Test, "gone").unwrap();
    assert!(matches!(
        w.add_failed("f", Split::Test, "gone"),
        Err(Error::InvalidInput { .. })
    ));
    let mut b = base();
    b.id = "f".into();
    assert!(matches!(w.add_subject(b), Err(Error::InvalidInput { .. })));
    drop(w);
    // Bad subject ids.
    for id in ["", ".dot", "a/b", "../up", "sp ace", &"x".repeat(65)] {
        let mut s = base();
        s.id = id.to_string();
        match add_err(&store, None, s) {
            Error::InvalidName { what, .. } => assert_eq!(what, "subject id"),
            other => panic!("subject id {id:?}: {other:?}"),
        }
        let mut w = VersionWriter::new(&store).unwrap();
        assert!(matches!(
            w.add_failed(id, Split::Train, "x"),
            Err(Error::InvalidName { .. })
        ));
    }
    // A point without patches.
    let mut s = base();
    s.points.push(common::point(12345));
    assert_input(add_err(&store, None, s), "12345");
    // No points at all.
    let mut s = base();
    s.points.clear();
    s.patches.clear();
    s.pixels.clear();
    assert_input(add_err(&store, None, s), "points");
    // A patch naming an unknown point.
    let mut s = base();
    s.patches[4].point_id = 777;
    assert_input(add_err(&store, None, s), "777");
    // A patch naming an unknown image id (the subject has cameras).
    let mut s = base();
    s.patches[3].image_id = 99;
    assert_input(add_err(&store, None, s), "99");
    // Non-finite coordinates.
    for k in 0..5 {
        let mut s = base();
        match k {
            0 => s.patches[0].x = f32::NAN,
            1 => s.patches[0].y = f32::INFINITY,
            2 => s.points[1].xyz[2] = f64::NAN,
            3 => s.points[1].normal[0] = f32::NEG_INFINITY,
            _ => s.points[1].anchor_dist_px = f32::NAN,
        }
        assert!(
            matches!(add_err(&store, None, s), Error::InvalidInput { .. }),
            "case {k}"
        );
    }
    // Pixel length mismatch.
    for delta in [-1i64, 1, -(PATCH_BYTES as i64), PATCH_BYTES as i64] {
        let mut s = base();
        let len = (s.pixels.len() as i64 + delta) as usize;
        s.pixels.resize(len, 0);
        assert_input(add_err(&store, None, s), "pixels");
    }
    // Duplicate point ids and duplicate image ids.
    let mut s = base();
    s.points.push(common::point(3));
    assert!(matches!(
        add_err(&store, None, s),
        Error::InvalidInput { .. }
    ));
    let mut s = base();
    s.cameras
        .push(common::camera(5, 1, "PINHOLE", &[1.0, 1.0, 1.0, 1.0]));
    assert!(matches!(
        add_err(&store, None, s),
        Error::InvalidInput { .. }
    ));
    // Nothing was committed, nothing staged is left behind.
    assert!(store.refs().unwrap().is_empty());
    assert!(common::tree(&store.root().join("objects")).is_empty());
    assert!(common::tree(&store.root().join("tmp")).is_empty());
    // A rejected subject can be fixed and added again.
    let mut w = VersionWriter::new(&store).unwrap();
    let mut s = base();
    s.patches[3].image_id = 99;
    assert!(w.add_subject(s).is_err());
    w.add_subject(base()).unwrap();
    w.commit(options("v1", PairSource::None), &NoProgress)
        .unwrap();
}

#[test]
fn explicit_pairs_are_checked_against_the_layout() {
    let (_d, store) = temp_store(Encoding::Raw);
    let n = 33; // patches of the hand-made set
    for (a, b) in [(0, n), (n, 0), (u32::MAX, 1)] {
        let mut w = VersionWriter::new(&store).unwrap();
        common::add_all(&mut w, &hand_made());
        let pairs = PairSource::Explicit(vec![PairRow {
            patch_a: a,
            patch_b: b,
            is_match: false,
        }]);
        match w.commit(options("v1", pairs), &NoProgress) {
            Err(Error::InvalidInput { what, .. }) => assert!(what.contains("pairs"), "{what}"),
            other => panic!("pair ({a}, {b}): {other:?}"),
        }
    }
    let mut w = VersionWriter::new(&store).unwrap();
    common::add_all(&mut w, &hand_made());
    let ok = PairSource::Explicit(vec![PairRow {
        patch_a: n - 1,
        patch_b: 0,
        is_match: false,
    }]);
    w.commit(options("v1", ok), &NoProgress).unwrap();
}

#[test]
fn bad_store_locations() {
    let dir = tempfile::tempdir().unwrap();
    for path in [dir.path().to_path_buf(), dir.path().join("missing")] {
        match Store::open(&path) {
            Err(Error::InvalidStore { path: p, .. }) => assert_eq!(p, path),
            other => panic!("{path:?}: {other:?}"),
        }
    }
    // An unknown scheme is refused, never taken for a directory name.
    for url in ["ftp://host/x", "s4://bucket/x", "s3://bucket/x?versionId=1"] {
        assert!(
            matches!(Store::open(url), Err(Error::InvalidInput { .. })),
            "{url}"
        );
    }
    // A server that is not there: an environment error naming the store, after no retries.
    let options = porepatch::StoreOptions::default()
        .cache_dir(dir.path().join("cache"))
        .setting("allow_http", "true")
        .setting("retries", "0");
    match Store::open_with("http://127.0.0.1:1/store", &options) {
        Err(e @ Error::Remote { .. }) => assert!(e.to_string().contains("127.0.0.1:1"), "{e}"),
        other => panic!("{other:?}"),
    }
    // A typo in a backend setting is an error, not silently ignored.
    let typo = porepatch::StoreOptions::default()
        .cache_dir(dir.path().join("cache"))
        .setting("endpiont", "http://127.0.0.1:1");
    assert!(matches!(
        Store::open_with("s3://bucket/x", &typo),
        Err(Error::InvalidInput { .. })
    ));
    // A broken config file.
    std::fs::write(
        dir.path().join("porepatch-store.json"),
        "{\"format\":\"porepatch-store/9\",\"encoding\":\"raw\"}",
    )
    .unwrap();
    assert!(matches!(
        Store::open(dir.path()),
        Err(Error::InvalidStore { .. })
    ));
    std::fs::write(dir.path().join("porepatch-store.json"), "not json").unwrap();
    assert!(matches!(
        Store::open(dir.path()),
        Err(Error::InvalidStore { .. })
    ));
    std::fs::write(
        dir.path().join("porepatch-store.json"),
        "{\"format\":\"porepatch-store/1\",\"encoding\":\"lz4\"}",
    )
    .unwrap();
    assert!(matches!(
        Store::open(dir.path()),
        Err(Error::InvalidStore { .. })
    ));
    // The right ways in work: a path, a file:// URL, re-creating with the same encoding.
    let root = dir.path().join("s");
    Store::create(&root, Encoding::Zstd).unwrap();
    let url = format!("file://{}", root.display());
    assert_eq!(Store::open(&url).unwrap().encoding(), Encoding::Zstd);
    assert_eq!(
        Store::create(&root, Encoding::Zstd).unwrap().encoding(),
        Encoding::Zstd
    );
    assert!(matches!(
        Store::create(&root, Encoding::Raw),
        Err(Error::InvalidStore { .. })
    ));
}

#[test]
fn gc_refuses_while_a_writer_is_alive() {
    let (_d, store) = temp_store(Encoding::Raw);
    let main = write_ref(&store, "main", &hand_made(), PairSource::None);
    let mut w = VersionWriter::new(&store).unwrap();
    w.add_subject(subject("s", None, Vec::new(), &[1], &[(1, 1)], 5))
        .unwrap();
    // Another handle, as another process would have.
    let other = Store::open(store.root()).unwrap();
    for s in [&store, &other] {
        match s.gc() {
            Err(Error::StoreBusy { path, .. }) => assert_eq!(path, store.root()),
            other => panic!("gc with a writer alive: {other:?}"),
        }
    }
    let id = w
        .commit(options("v2", PairSource::None), &NoProgress)
        .unwrap();
    // With the writer gone gc runs; the unreferenced new version is collected.
    let report = store.gc().unwrap();
    assert!(report.removed > 0);
    assert!(!store.contains(&id));
    assert!(store.contains(&main));
    assert!(Dataset::open(&store, "main").is_ok());
}

/// Commits the hand-made subjects with `edit` applied to the options.
fn commit_with(
    store: &Store,
    edit: impl FnOnce(&mut porepatch::CommitOptions),
) -> porepatch::Result<porepatch::VersionId> {
    let mut o = options("v1", PairSource::None);
    edit(&mut o);
    let mut w = VersionWriter::new(store).unwrap();
    common::add_all(&mut w, &hand_made());
    w.commit(o, &NoProgress)
}

#[test]
fn commit_never_writes_an_unreadable_manifest() {
    // A non-finite float has no JSON form: the writer must refuse it rather than commit a
    // version no reader (itself included) can open.
    let (_d, store) = temp_store(Encoding::Raw);
    for value in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        match commit_with(&store, |o| o.provenance.anchor_threshold_px = value) {
            Err(Error::InvalidInput { .. } | Error::InvalidManifest { .. }) => {}
            Err(e) => panic!("anchor_threshold_px = {value}: unexpected error {e}"),
            Ok(id) => {
                let read = store.manifest(&id);
                assert!(
                    read.is_ok(),
                    "anchor_threshold_px = {value}: commit succeeded but its manifest does not \
                     read back: {:?}",
                    read.err()
                );
            }
        }
    }
}

#[test]
fn commit_refuses_options_breaking_the_manifest_rules() {
    // SPEC.md §5.3 / schema/manifest.schema.json: created is YYYY-MM-DDTHH:MM:SSZ, dataset and
    // label are non-empty, anchor_threshold_px >= 0, generator.name non-empty.
    let (_d, store) = temp_store(Encoding::Raw);
    type Edit = fn(&mut porepatch::CommitOptions);
    let cases: [(&str, Edit); 6] = [
        ("created = yesterday", |o| {
            o.created = Some("yesterday".into())
        }),
        ("created with offset", |o| {
            o.created = Some("2024-05-06T07:08:09+02:00".into())
        }),
        ("dataset empty", |o| o.dataset = String::new()),
        ("label empty", |o| o.label = String::new()),
        ("negative anchor threshold", |o| {
            o.provenance.anchor_threshold_px = -1.0
        }),
        ("generator name empty", |o| {
            o.provenance.generator.name = String::new()
        }),
    ];
    let mut accepted = Vec::new();
    for (what, edit) in cases {
        match commit_with(&store, edit) {
            Err(Error::InvalidInput { .. } | Error::InvalidManifest { .. }) => {}
            Err(e) => panic!("{what}: unexpected error {e}"),
            Ok(id) => accepted.push(format!("{what} (version {})", id.short())),
        }
    }
    assert!(
        accepted.is_empty(),
        "commit wrote manifests violating SPEC.md §5.3: {accepted:?}"
    );
    // The valid options commit.
    commit_with(&store, |_| {}).unwrap();
}
