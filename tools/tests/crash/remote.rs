//! Crash trials against remote stores: `push` to, `gc` on, `pull` and `clone` from, `build` and
//! `build --unit` into the S3 test server (moto, on loopback; the tests fail when it does not
//! answer), the verified cache a
//! reader fills from it, and — in process, since a `memory://` store dies with its process — a
//! push to a memory store failed at each of its durable steps (`Armed::Error`).

#[path = "../../../tests/remote_common/mod.rs"]
mod remote_common;

use std::path::Path;

use super::*;
use crate::common::s;
use porepatch::store::failpoint::{self, Armed};
use porepatch::store::transfer::{transfer, TransferOptions};
use porepatch::{Encoding, Store, VersionId};

/// A local store with `p` (3 subjects) and `c` (another version); returns (dir, path, p, c).
fn two_versions() -> (tempfile::TempDir, std::path::PathBuf, VersionId, VersionId) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("src");
    for (name, subjects, seed) in [("p", "3", "2"), ("c", "2", "7")] {
        run_timed(&strings(&[
            "demo",
            "--procedural",
            "--out",
            s(&path),
            "--ref",
            name,
            "--subjects",
            subjects,
            "--labels",
            "100",
            "--views",
            "4",
            "--seed",
            seed,
        ]));
    }
    let store = Store::open(&path).unwrap();
    let p = store.read_ref("p").unwrap().unwrap();
    let c = store.read_ref("c").unwrap().unwrap();
    (dir, path, p, c)
}

/// No upload temp is left in the CLI's local work directories of remote stores.
fn assert_no_upload_temps(cache: &Path, context: &str) {
    let Ok(stores) = std::fs::read_dir(cache.join("stores")) else {
        return;
    };
    for store in stores {
        let tmp = store.unwrap().path().join("tmp");
        let left = files(&tmp);
        assert!(
            left.is_empty(),
            "{context}: upload temps left: {:?}",
            left.keys()
        );
    }
}

#[test]
fn crashed_pushes_clones_and_cache_fills_on_s3_recover() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (dir, path, p, c) = two_versions();
    let cli_cache = dir.path().join("cli-cache");
    let url = format!("s3://{}/pp", remote_common::new_bucket("crash"));
    let options = remote_common::s3_options(&dir.path().join("test-cache"));
    let bucket = Store::create_with(&url, Encoding::Zstd, &options).unwrap();
    let with_cache = |args: &[&str]| {
        let mut v = strings(args);
        v.extend(strings(&["--cache-dir", s(&cli_cache)]));
        v
    };
    run_timed(&with_cache(&["push", s(&path), &url, "p", "--jobs", "1"]));

    // push: ref `c` of the bucket moved (forced) from p to c.
    set(&bucket, "c", p);
    gc_all(&bucket);
    let check = |context: &str, finished: bool| {
        if finished {
            assert_no_upload_temps(&cli_cache, context);
        }
    };
    run_trials(
        &Subject {
            name: "push (S3)",
            args: with_cache(&["push", s(&path), &url, "c", "--force", "--jobs", "1"]),
            store: &bucket,
            moves: Some("c"),
            reset: &|| {
                set(&bucket, "c", p);
                gc_all(&bucket);
            },
            check: &check,
        },
        20_000,
    );
    assert_eq!(bucket.read_ref("c").unwrap(), Some(c));

    // gc on the bucket (no grace): c's own objects made garbage again before each run, and the
    // CLI's cache (where gc's marking caches the manifests it reads) emptied.
    let src = Store::open(&path).unwrap();
    let garbage = || {
        let options = TransferOptions::default().force(true).jobs(1);
        transfer(&src, &bucket, &["c".to_string()], &options, &NoProgress).unwrap();
        set(&bucket, "c", p);
        let _ = std::fs::remove_dir_all(&cli_cache);
    };
    set(&bucket, "c", p);
    run_trials(
        &Subject {
            name: "gc (S3)",
            args: with_cache(&["gc", &url, "--grace", "0s"]),
            store: &bucket,
            moves: None,
            reset: &garbage,
            check: &|_, _| {},
        },
        23_000,
    );
    garbage();
    set(&bucket, "c", c);

    // pull: ref `c` of a local store moved (forced) from p to c, from the bucket.
    let local = dir.path().join("pulled");
    let pulled = porepatch::store::transfer::clone_store(
        &Store::open(&path).unwrap(),
        &local,
        &["p".to_string()],
        &TransferOptions::default(),
        &NoProgress,
    )
    .unwrap()
    .0;
    let pull = with_cache(&["pull", &url, s(&local), "c", "--force", "--jobs", "1"]);
    let pull: Vec<&str> = pull.iter().map(String::as_str).collect();
    // Its reads go through the CLI's cache: emptied before each run, so each takes its steps.
    let empty_cache = || {
        let _ = std::fs::remove_dir_all(&cli_cache);
    };
    ref_trials(
        &pulled,
        p,
        "pull (from S3)",
        "c",
        &pull,
        22_000,
        &empty_cache,
    );

    // clone from the bucket into a new local store.
    let cloned = dir.path().join("cloned");
    clone_trials(
        "clone (from S3)",
        &with_cache(&["clone", &url, s(&cloned), "--jobs", "1"]),
        &cloned,
        &bucket,
        &empty_cache,
    );

    // The verified cache a reader of the bucket fills: entries are whole and verified or absent.
    let reader_cache = dir.path().join("reader-cache");
    let exported = dir.path().join("exported");
    let export = strings(&[
        "export",
        "ubc",
        &url,
        "p",
        "--out",
        s(&exported),
        "--pairs",
        "100",
        "--force",
        "--cache-dir",
        s(&reader_cache),
    ]);
    let check_cache = |context: &str, finished: bool| {
        assert_cache_entries_verify(&reader_cache, context);
        if finished {
            assert!(
                files(&reader_cache.join("tmp")).is_empty(),
                "{context}: tmp"
            );
        }
    };
    run_trials(
        &Subject {
            name: "cache fill (export ubc from S3)",
            args: export,
            store: &bucket,
            moves: None,
            reset: &|| {
                let _ = std::fs::remove_dir_all(&reader_cache);
                let _ = std::fs::remove_dir_all(&exported);
            },
            check: &check_cache,
        },
        21_000,
    );
}

/// Every entry of the cache at `dir` is a whole object: its bytes hash to its name.
fn assert_cache_entries_verify(dir: &Path, context: &str) {
    for (rel, bytes) in files(&dir.join("objects")) {
        let name: String = rel.iter().map(|c| c.to_string_lossy()).collect();
        assert_eq!(
            porepatch::ObjectId::of(&bytes).to_hex(),
            name,
            "{context}: cache entry {rel:?} is not its object"
        );
    }
}

#[test]
fn failed_pushes_to_memory_stores_recover() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (_dir, path, p, c) = two_versions();
    let src = Store::open(&path).unwrap();
    let dst = Store::create("memory://crash-trials", Encoding::Zstd).unwrap();
    let options = TransferOptions::default().force(true).jobs(1);
    let push = |r: &str| transfer(&src, &dst, &[r.to_string()], &options, &NoProgress);
    push("p").unwrap();
    let reset = || {
        set(&dst, "c", p);
        gc_all(&dst);
    };
    reset();
    failpoint::arm(None);
    push("c").unwrap();
    let steps = failpoint::steps();
    assert!(steps > 0, "a push to a memory store takes durable steps");
    for n in 1..=steps {
        reset();
        failpoint::arm(Some(Armed::Error(n)));
        let failed = push("c");
        failpoint::arm(None);
        let context = format!("push (memory): failure of step {n} of {steps}");
        let err = failed.expect_err(&context).to_string();
        assert!(err.contains(&format!("failpoint {n}")), "{context}: {err}");
        assert_verifies(&dst, &context);
        let now = dst.read_ref("c").unwrap();
        assert!(now == Some(p) || now == Some(c), "{context}: c = {now:?}");
        push("c").unwrap();
        assert_eq!(dst.read_ref("c").unwrap(), Some(c), "{context}");
        assert_no_stray_files(&dst, &context);
    }
    eprintln!("crash points push (memory): {steps}");
}

/// `build` of one synthetic subject into the bucket, over ref `b` (old value: a pushed
/// procedural version): its shards, tables, manifest and per-subject records are remote puts,
/// its ref a conditional put. Then `build --unit 0 --units 1` (a cluster's unit writing its
/// shards and record to the bucket). Before each run the bucket's records (which would let the
/// re-run skip the subject) and the CLI's cache and work directory are removed.
#[test]
fn crashed_builds_into_s3_recover() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let local = dir.path().join("local");
    run_timed(&strings(&[
        "demo",
        "--procedural",
        "--out",
        s(&local),
        "--ref",
        "p",
        "--subjects",
        "1",
        "--labels",
        "40",
        "--views",
        "2",
    ]));
    let ws = dir.path().join("ws");
    crate::common::small_workspace(&ws);
    let cli_cache = dir.path().join("cli-cache");
    let bucket_name = remote_common::new_bucket("crashbuild");
    // The reset deletes records with unsigned requests.
    remote_common::allow_anyone(&bucket_name, &["s3:DeleteObject"]);
    let url = format!("s3://{bucket_name}/pp");
    let options = remote_common::s3_options(&dir.path().join("test-cache"));
    let bucket = Store::create_with(&url, Encoding::Zstd, &options).unwrap();
    let src = Store::open(&local).unwrap();
    let push = TransferOptions::default().jobs(1);
    transfer(&src, &bucket, &["p".to_string()], &push, &NoProgress).unwrap();
    let p = bucket.read_ref("p").unwrap().unwrap();
    let forget_results = || {
        for name in bucket.list_records().unwrap() {
            let key = format!("/{bucket_name}/pp/build-cache/{name}");
            let status = remote_common::http_request(remote_common::s3_endpoint(), "DELETE", &key);
            assert!(status == 204 || status == 200, "DELETE {key}: {status}");
        }
        let _ = std::fs::remove_dir_all(&cli_cache);
    };
    forget_results();
    let build = [
        "build",
        "--workspace",
        s(&ws),
        "--store",
        &url,
        "--ref",
        "b",
        "--cache-dir",
        s(&cli_cache),
    ];
    ref_trials(
        &bucket,
        p,
        "build (into S3)",
        "b",
        &build,
        24_000,
        &forget_results,
    );
    // A unit (of a one-unit build): its shards and record. Its shards are reachable from no ref
    // until the reducer commits them, so each finished run is committed, which also proves the
    // re-run's result whole: the commit gives the uninterrupted run's version id.
    let unit = [
        "build",
        "--workspace",
        s(&ws),
        "--store",
        &url,
        "--units",
        "1",
        "--unit",
        "0",
        "--cache-dir",
        s(&cli_cache),
    ];
    let commit = strings(&[
        "build",
        "--workspace",
        s(&ws),
        "--store",
        &url,
        "--commit",
        "--ref",
        "u",
        "--cache-dir",
        s(&cli_cache),
    ]);
    // Refs `b` and `u` back at p, so that gc takes the built subject's shards too.
    let reset_unit = || {
        set(&bucket, "b", p);
        set(&bucket, "u", p);
        forget_results();
        gc_all(&bucket);
    };
    reset_unit();
    run_timed(&strings(&unit));
    run_timed(&commit);
    let want = bucket.read_ref("u").unwrap();
    reset_unit();
    let check_unit = |context: &str, finished: bool| {
        if finished {
            run_timed(&commit);
            assert_eq!(bucket.read_ref("u").unwrap(), want, "{context}: commit");
        }
    };
    run_trials(
        &Subject {
            name: "build --unit (into S3)",
            args: strings(&unit),
            store: &bucket,
            moves: None,
            reset: &reset_unit,
            check: &check_unit,
        },
        25_000,
    );
}
