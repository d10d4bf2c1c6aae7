//! Shared helpers of the CLI integration tests: run the `porepatch` binary with a fixed
//! `SOURCE_DATE_EPOCH` and check its exit code.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Fixed so that two runs record the same `created` time and hence the same version id.
pub const EPOCH: &str = "1700000000";

/// Runs `porepatch ARGS`.
pub fn porepatch(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_porepatch"))
        .args(args)
        .env("SOURCE_DATE_EPOCH", EPOCH)
        .output()
        .expect("spawn porepatch")
}

/// The command's stdout as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The command's stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs a command that must succeed and returns its stdout.
pub fn ok(args: &[&str]) -> String {
    let o = porepatch(args);
    assert!(
        o.status.success(),
        "porepatch {args:?} failed ({:?})\nstdout:\n{}\nstderr:\n{}",
        o.status,
        stdout(&o),
        stderr(&o)
    );
    stdout(&o)
}

/// Runs a command that must exit with `code` and returns its stderr.
pub fn fails(code: i32, args: &[&str]) -> String {
    let o = porepatch(args);
    assert_eq!(
        o.status.code(),
        Some(code),
        "porepatch {args:?}\nstdout:\n{}\nstderr:\n{}",
        stdout(&o),
        stderr(&o)
    );
    stderr(&o)
}

/// A temp path as `&str` (temp paths are UTF-8).
pub fn s(p: &Path) -> &str {
    p.to_str().expect("temp paths are UTF-8")
}

/// A procedural demo store at `dir/store` (ref `demo`): `subjects` × `labels` points × `views`.
pub fn procedural_demo(dir: &Path, subjects: u32, labels: u32, views: u32) -> PathBuf {
    let store = dir.join("store");
    let (subjects, labels, views) = (subjects.to_string(), labels.to_string(), views.to_string());
    ok(&[
        "demo",
        "--procedural",
        "--out",
        s(&store),
        "--subjects",
        &subjects,
        "--labels",
        &labels,
        "--views",
        &views,
    ]);
    store
}

/// A one-subject synthetic COLMAP workspace at `dir`, small enough to build in a second.
pub fn small_workspace(dir: &Path) {
    small_workspaces(dir, 1);
}

/// `subjects` synthetic COLMAP workspaces of 200×150 px and 600 dense points at `dir`.
pub fn small_workspaces(dir: &Path, subjects: u32) {
    ok(&[
        "synth",
        "--out",
        s(dir),
        "--subjects",
        &subjects.to_string(),
        "--width",
        "200",
        "--height",
        "150",
        "--dense-points",
        "600",
    ]);
}
