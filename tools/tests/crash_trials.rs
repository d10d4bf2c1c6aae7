//! Crash trials of every writing command (issue 24 §4): `demo --procedural` (a commit),
//! `build`, `build --unit` / `--commit`, `mine`, `import ubc`, `export ubc`, `gc`, and
//! `push` / `pull` / `clone` between local stores.
//!
//! **Enumerated crash points** (deterministic): the binary is built with the `failpoints`
//! feature, so each command is run once to count its K durable steps (temp-file create, fsync,
//! rename, directory fsync, removal, ref swap, remote put), then K times with
//! `POREPATCH_FAILPOINT=n`, which aborts the process just before step n (a torn temp file
//! before an fsync). **Random SIGKILLs** (seeded; `POREPATCH_KILL_TRIALS=N`, default 3) are a
//! supplement: how many land mid-run depends on the machine's load and is only reported.
//!
//! After every crash: the store verifies, every ref holds its old or its new value; re-running
//! the command completes with the same version id (or output tree) as an uninterrupted run; and
//! `gc` then leaves no stray file.

mod common;
mod crash;
#[path = "../../tests/common/mod.rs"]
mod lib_common;

use std::path::{Path, PathBuf};

use common::{ok, s};
use crash::*;
use porepatch::{NoProgress, Store, VersionId};

/// A store with a procedural version at `p` (the old value of every moved ref) and a UBC export
/// of it; returns (temp dir, store path).
fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    ok(&[
        "demo",
        "--procedural",
        "--out",
        s(&store),
        "--ref",
        "p",
        "--subjects",
        "3",
        "--labels",
        "120",
        "--views",
        "4",
        "--seed",
        "2",
    ]);
    (dir, store)
}

#[test]
fn crashed_commits_builds_and_mines_recover() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (dir, path) = setup();
    let store = Store::open(&path).unwrap();
    let p = store.read_ref("p").unwrap().unwrap();
    // A commit: a procedural version written over ref `c` (old value: p).
    let commit = [
        "demo",
        "--procedural",
        "--out",
        s(&path),
        "--ref",
        "c",
        "--subjects",
        "3",
        "--labels",
        "150",
        "--views",
        "4",
    ];
    ref_trials(
        &store,
        p,
        "commit (demo --procedural)",
        "c",
        &commit,
        9_000,
        &|| {},
    );

    // A build of one small synthetic subject over ref `b`, with its cache cleared each time.
    let ws = dir.path().join("ws");
    common::small_workspace(&ws);
    let clear_cache = || {
        let _ = std::fs::remove_dir_all(path.join("build-cache"));
    };
    let build = [
        "build",
        "--workspace",
        s(&ws),
        "--store",
        s(&path),
        "--ref",
        "b",
    ];
    ref_trials(&store, p, "build", "b", &build, 10_000, &clear_cache);

    // Mining the train split of `p` into ref `m`.
    let mine = [
        "mine",
        s(&path),
        "p",
        "--descriptor",
        "raw",
        "--split",
        "train",
        "--ref",
        "m",
    ];
    ref_trials(&store, p, "mine", "m", &mine, 11_000, &|| {});
}

#[test]
fn crashed_imports_exports_and_gcs_recover() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (dir, path) = setup();
    let store = Store::open(&path).unwrap();
    let p = store.read_ref("p").unwrap().unwrap();

    // Export: the output directory is complete (old or new) or absent, never partial; after a
    // re-run it is exactly the uninterrupted export and nothing else is left beside it.
    let parent = dir.path().join("exports");
    let out = parent.join("ubc");
    let export = [
        "export",
        "ubc",
        s(&path),
        "p",
        "--out",
        s(&out),
        "--pairs",
        "200",
        "--force",
    ];
    ok(&export);
    let want = files(&out);
    let reset_e = || {};
    let check_e = |context: &str, finished: bool| {
        let have = files(&out);
        assert!(
            have.is_empty() || have == want,
            "{context}: a partial export at {out:?}"
        );
        if finished {
            assert!(have == want, "{context}: another export");
            let names: Vec<_> = std::fs::read_dir(&parent)
                .unwrap()
                .map(|e| e.unwrap().file_name())
                .collect();
            assert_eq!(names, ["ubc"], "{context}: stray entries beside the export");
        }
    };
    run_trials(
        &Subject {
            name: "export ubc",
            args: strings(&export),
            store: &store,
            moves: None,
            reset: &reset_e,
            check: &check_e,
        },
        12_000,
    );

    // Import of that export over ref `u` (old value: p).
    let import = ["import", "ubc", s(&out), "--store", s(&path), "--ref", "u"];
    ref_trials(&store, p, "import ubc", "u", &import, 13_000, &|| {});

    // gc with garbage: a version committed at ref `g`, then `g` moved back to p.
    let garbage = || {
        ok(&[
            "demo",
            "--procedural",
            "--out",
            s(&path),
            "--ref",
            "g",
            "--subjects",
            "2",
            "--labels",
            "300",
            "--views",
            "4",
            "--seed",
            "5",
        ]);
        set(&store, "g", p);
    };
    let check_gc = |context: &str, finished: bool| {
        if finished {
            let left = store.gc().unwrap();
            assert_eq!(left.removed, 0, "{context}: the re-run gc left garbage");
        }
    };
    run_trials(
        &Subject {
            name: "gc",
            args: strings(&["gc", s(&path)]),
            store: &store,
            moves: None,
            reset: &garbage,
            check: &check_gc,
        },
        14_000,
    );
}

#[test]
fn crashed_units_commits_and_transfers_recover() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (dir, path) = setup();
    let store = Store::open(&path).unwrap();
    let p = store.read_ref("p").unwrap().unwrap();

    // `build --unit 0 --units 2`: the unit's shards and its record (build-cache/), no ref.
    let ws = dir.path().join("ws2");
    common::small_workspaces(&ws, 2);
    let build = |extra: &[&str]| {
        let mut args = strings(&["build", "--workspace", s(&ws), "--store", s(&path)]);
        args.extend(strings(&["--units", "2"]));
        args.extend(strings(extra));
        args
    };
    let records = path.join("build-cache");
    let forget_units = || {
        let _ = std::fs::remove_dir_all(&records);
        store.gc().expect("gc between trials");
    };
    forget_units();
    run_timed(&build(&["--unit", "0"]));
    // A record holds the unit's timings, so runs differ in bytes: compared by name (the key
    // of the subject's inputs); `verify` and the commit below check what they name.
    let names = |dir: &Path| files(dir).into_keys().collect::<Vec<_>>();
    let want = names(&records);
    let check_unit = |context: &str, finished: bool| {
        let have = names(&records);
        assert!(
            have.iter().all(|n| want.contains(n)),
            "{context}: records {have:?}"
        );
        if finished {
            assert_eq!(have, want, "{context}: records");
        }
    };
    run_trials(
        &Subject {
            name: "build --unit",
            args: build(&["--unit", "0"]),
            store: &store,
            moves: None,
            reset: &forget_units,
            check: &check_unit,
        },
        15_000,
    );

    // `build --commit` over ref `b2` (old value: p), both units' results in place before each.
    set(&store, "b2", p);
    let units_done = || {
        set(&store, "b2", p);
        forget_units();
        run_timed(&build(&["--unit", "0"]));
        run_timed(&build(&["--unit", "1"]));
    };
    run_trials(
        &Subject {
            name: "build --commit",
            args: build(&["--commit", "--ref", "b2"]),
            store: &store,
            moves: Some("b2"),
            reset: &units_done,
            check: &|_, _| {},
        },
        16_000,
    );

    transfer_trials(&dir, &path, &store, p);
}

/// `push` between local stores (a forced move of ref `b2` from p to the built version) and
/// `clone` into a new directory.
fn transfer_trials(dir: &tempfile::TempDir, path: &Path, store: &Store, p: VersionId) {
    let dst_path = dir.path().join("dst");
    let dst = porepatch::store::transfer::clone_store(
        store,
        &dst_path,
        &["p".to_string()],
        &Default::default(),
        &NoProgress,
    )
    .unwrap()
    .0;
    let push = [
        "push",
        s(path),
        s(&dst_path),
        "b2",
        "--force",
        "--jobs",
        "1",
    ];
    ref_trials(&dst, p, "push (local)", "b2", &push, 17_000, &|| {});

    let cloned = dir.path().join("cloned");
    let clone = strings(&["clone", s(path), s(&cloned), "--jobs", "1"]);
    clone_trials("clone (local)", &clone, &cloned, store, &|| {});

    // A store that is not an interrupted clone of the source is never cloned into.
    let other = common::procedural_demo(&dir.path().join("other"), 1, 20, 4);
    let said = common::fails(2, &["clone", s(path), s(&other)]);
    assert!(said.contains("is not the source's"), "{said}");
}
