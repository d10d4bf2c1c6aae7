//! The exit-code table of the README, one case per row: 0 ok, 1 check failed, 2 bad input or
//! data, 3 I/O error, 4 conflict or busy store, 5 an incomplete distributed build. A hostile
//! store is an error exit (2) naming the object, never an abort (134) or a panic (101).

mod common;

use std::path::Path;

use common::{fails as exits, s};
use porepatch::format::ObjectKind;
use porepatch::{RefExpect, Store};
use serde_json::Value;

/// A small procedural demo store at `dir/store`, ref `demo`.
fn demo(dir: &Path) -> std::path::PathBuf {
    let store = dir.join("store");
    let args = [
        "demo",
        "--procedural",
        "--out",
        s(&store),
        "--subjects",
        "4",
    ];
    exits(
        0,
        &[&args[..], &["--labels", "20", "--views", "3"]].concat(),
    );
    store
}

#[test]
fn a_forged_table_size_exits_2_naming_the_object() {
    let dir = tempfile::tempdir().unwrap();
    let path = demo(dir.path());
    let store = Store::open(&path).unwrap();
    let id = store.resolve("demo").unwrap();
    let bytes = store.get(&id, ObjectKind::Manifest, None, 1 << 20).unwrap();
    let mut m: Value = serde_json::from_slice(&bytes).unwrap();
    m["tables"]["points"]["raw_size"] = Value::from(1u64 << 52);
    let forged = store
        .put(
            ObjectKind::Manifest,
            &porepatch::format::jcs::to_canonical(&m).unwrap(),
        )
        .unwrap();
    store.set_ref("forged", &forged.id, RefExpect::Any).unwrap();
    let err = exits(2, &["eval", s(&path), "forged", "--descriptor", "raw"]);
    let table = m["tables"]["points"]["id"].as_str().unwrap();
    assert!(err.contains(table) && err.contains("raw_size"), "{err}");
    exits(2, &["info", s(&path), "no-such-ref"]);
}

#[test]
fn verify_exits_1_on_problems_and_on_an_unusable_config() {
    let dir = tempfile::tempdir().unwrap();
    let path = demo(dir.path());
    exits(0, &["verify", s(&path)]);
    std::fs::write(path.join("porepatch-store.json"), "{\"format\":\"x\"}\n").unwrap();
    exits(1, &["verify", s(&path)]);
    // Not a store at all: bad input.
    exits(2, &["verify", s(dir.path())]);
}

#[test]
fn io_errors_exit_3_and_a_busy_store_exits_4() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"not a directory").unwrap();
    let err = exits(
        3,
        &["demo", "--procedural", "--out", s(&file.join("store"))],
    );
    assert!(err.contains("I/O error"), "{err}");
    let path = demo(dir.path());
    // A writer (any process holding the store lock shared) makes gc refuse: retry later.
    let lock = std::fs::File::open(path.join("lock")).unwrap();
    lock.lock_shared().unwrap();
    let err = exits(4, &["gc", s(&path)]);
    assert!(err.contains("busy"), "{err}");
    drop(lock);
    exits(0, &["gc", s(&path)]);
}

#[test]
fn a_build_commit_without_every_result_exits_5_naming_subjects_and_units() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    let store = dir.path().join("store");
    exits(
        0,
        &[
            "synth",
            "--out",
            s(&ws),
            "--subjects",
            "3",
            "--width",
            "160",
            "--height",
            "200",
            "--dense-points",
            "300",
        ],
    );
    let build = |extra: &[&str]| -> Vec<String> {
        let base = ["build", "--workspace", s(&ws), "--store", s(&store)];
        base.iter().chain(extra).map(|a| a.to_string()).collect()
    };
    let run = |code: i32, extra: &[&str]| {
        let args = build(extra);
        exits(code, &args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    run(0, &["--unit", "1", "--units", "3"]);
    let err = run(5, &["--ref", "v", "--commit", "--units", "3"]);
    assert!(
        err.contains("s000") && err.contains("s002") && !err.contains("s001 ("),
        "{err}"
    );
    assert!(err.contains("re-run units 0,2 of 3"), "{err}");
    // A unit index outside the count is bad usage, and so is a unit asked to set a ref.
    run(2, &["--unit", "3", "--units", "3"]);
    run(2, &["--unit", "0", "--units", "3", "--ref", "v"]);
    run(0, &["--unit", "0", "--units", "3"]);
    run(0, &["--unit", "2", "--units", "3"]);
    run(0, &["--ref", "v", "--commit"]);
}
