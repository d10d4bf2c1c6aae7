//! A read that fails (here a real EIO: a workspace image that is a symlink to `/proc/self/mem`)
//! fails the build: it is never recorded as a failed subject and never cached, so the same
//! build run again once the file reads gives the version an uninterrupted build gives.

use std::path::{Path, PathBuf};

use porepatch::build::pipeline::locate;
use porepatch::build::subjects::read_subjects;
use porepatch::build::version::{build_version, BuildOptions};
use porepatch::format::SubjectStatus;
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{Dataset, Error, NoProgress, RefExpect, Store};

/// A file whose every read fails with EIO (address 0 of this process is unmapped).
const EIO_FILE: &str = "/proc/self/mem";

fn synth(dir: &Path) {
    let options = SynthOptions {
        subjects: 2,
        seed: 5,
        width: 240,
        height: 300,
        dense_points: 1500,
        test_every: 2,
        ..Default::default()
    };
    generate_workspace(dir, &options, &NoProgress).unwrap();
}

fn options(use_cache: bool) -> BuildOptions {
    BuildOptions {
        pairs: 200,
        use_cache,
        created: Some("2026-01-02T03:04:05Z".into()),
        ..Default::default()
    }
}

/// Replaces every image of the first subject by a symlink to [`EIO_FILE`]; returns the
/// moved-aside originals (image path, saved copy).
fn break_images(ws: &Path) -> Vec<(PathBuf, PathBuf)> {
    let specs = read_subjects(&ws.join("subjects.toml")).unwrap();
    let images = locate(&specs[0].workspace).unwrap().images;
    let mut moved = Vec::new();
    for entry in std::fs::read_dir(&images).unwrap() {
        let path = entry.unwrap().path();
        let saved = ws.join(format!("saved-{}", moved.len()));
        std::fs::rename(&path, &saved).unwrap();
        std::os::unix::fs::symlink(EIO_FILE, &path).unwrap();
        moved.push((path, saved));
    }
    assert!(!moved.is_empty());
    moved
}

fn expect_eio(result: porepatch::Result<porepatch::build::version::BuildReport>, what: &str) {
    match result {
        Err(Error::Io { path, source }) => {
            assert_eq!(source.raw_os_error(), Some(5), "{what}: {source}");
            assert!(path.to_string_lossy().contains("s000"), "{what}: {path:?}");
        }
        Err(other) => panic!("{what}: expected an I/O error, got {other}"),
        Ok(report) => panic!("{what}: the build succeeded, failed = {:?}", report.failed),
    }
}

#[test]
fn a_failing_read_fails_the_build_and_is_never_cached() {
    // The test's own premise: reading the file really fails with EIO here.
    let err = std::fs::read(EIO_FILE).unwrap_err();
    assert_eq!(
        err.raw_os_error(),
        Some(5),
        "{EIO_FILE} must give EIO: {err}"
    );

    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    synth(&ws);
    let specs = read_subjects(&ws.join("subjects.toml")).unwrap();
    let store = Store::open_or_create(dir.path().join("store")).unwrap();
    let moved = break_images(&ws);
    for use_cache in [true, false] {
        let result = build_version(
            &store,
            &specs,
            &options(use_cache),
            "main",
            RefExpect::Any,
            &NoProgress,
        );
        expect_eio(result, &format!("use_cache = {use_cache}"));
        assert_eq!(
            store.read_ref("main").unwrap(),
            None,
            "no version is committed"
        );
    }
    let cache = store.root().join("build-cache");
    let entries = std::fs::read_dir(&cache).map(|d| d.count()).unwrap_or(0);
    assert_eq!(
        entries, 0,
        "nothing is cached for a subject whose read failed"
    );

    // Once the files read again, the build completes with both subjects ok, and equals a
    // build into a fresh store.
    for (path, saved) in &moved {
        std::fs::remove_file(path).unwrap();
        std::fs::rename(saved, path).unwrap();
    }
    let report = build_version(
        &store,
        &specs,
        &options(true),
        "main",
        RefExpect::Any,
        &NoProgress,
    )
    .unwrap();
    assert!(report.failed.is_empty(), "{:?}", report.failed);
    let ds = Dataset::open(&store, "main").unwrap();
    assert!(ds.subjects().iter().all(|s| s.status == SubjectStatus::Ok));
    let fresh = Store::open_or_create(dir.path().join("fresh")).unwrap();
    let clean = build_version(
        &fresh,
        &specs,
        &options(false),
        "main",
        RefExpect::Any,
        &NoProgress,
    )
    .unwrap();
    assert_eq!(report.version, clean.version);
}
