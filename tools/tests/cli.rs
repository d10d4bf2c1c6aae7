//! Integration tests of the `porepatch` binary: what a user types and what they see (help,
//! Table-2 output, exit codes), plus determinism and gc/verify end to end through the CLI.

mod common;
/// `porepatch stream-order` (in this binary: one link fewer).
#[path = "cli/stream.rs"]
mod stream;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{fails, ok, porepatch, s, stderr};
use serde_json::Value;

/// A tiny demo: 4 subjects so one lands in the test split (pairs are drawn), a few labels so
/// each run takes milliseconds.
const DEMO: &[&str] = &["--subjects", "4", "--labels", "30", "--views", "3"];

fn demo(store: &Path, reference: &str, seed: &str) -> String {
    let mut args = vec![
        "demo",
        "--procedural",
        "--out",
        s(store),
        "--ref",
        reference,
        "--seed",
        seed,
    ];
    args.extend_from_slice(DEMO);
    ok(&args)
}

fn info_json(store: &Path, reference: &str) -> Value {
    let text = ok(&["info", s(store), reference, "--json"]);
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("info --json is not JSON: {e}\n{text}"))
}

fn version_of(store: &Path, reference: &str) -> String {
    info_json(store, reference)["version"]
        .as_str()
        .expect("info --json has a version string")
        .to_string()
}

fn object_files(store: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for prefix in std::fs::read_dir(store.join("objects")).unwrap() {
        for entry in std::fs::read_dir(prefix.unwrap().path()).unwrap() {
            out.push(entry.unwrap().path());
        }
    }
    out.sort();
    out
}

/// The first number of a gc report field, e.g. `removed` in "kept 9 objects, removed 3 (...)".
fn gc_count(report: &str, word: &str) -> u64 {
    let mut words = report.split_whitespace();
    words
        .find(|w| *w == word)
        .unwrap_or_else(|| panic!("no {word:?} in {report:?}"));
    words
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count after {word:?} in {report:?}"))
}

#[test]
fn every_subcommand_has_help_with_an_example() {
    let all = [
        "info",
        "log",
        "verify",
        "gc",
        "demo",
        "build",
        "synth",
        "eval",
        "mine",
        "export",
        "import",
        "push",
        "pull",
        "clone",
        "stream-order",
    ];
    for sub in all {
        let text = ok(&[sub, "--help"]);
        assert!(
            text.contains("Example"),
            "{sub} --help lacks an example:\n{text}"
        );
        assert!(
            text.contains(&format!("porepatch {sub}")),
            "{sub} --help:\n{text}"
        );
    }
    let top = ok(&["--help"]);
    for sub in all {
        assert!(top.contains(sub), "--help does not list {sub}:\n{top}");
    }
}

#[test]
fn demo_creates_a_store_and_prints_table_two() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("new-store");
    let out = demo(&store, "demo", "1");
    assert!(out.contains("Dense points"), "{out}");
    assert!(out.contains("Total patches"), "{out}");
    let canonical = std::fs::canonicalize(&store).unwrap();
    assert!(out.contains(s(&canonical)), "store path missing:\n{out}");
    assert!(store.join("porepatch-store.json").is_file());
    assert!(store.join("refs").join("demo").is_file());
}

#[test]
fn info_text_and_json_agree_on_stats() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    demo(&store, "demo", "1");
    let json = info_json(&store, "demo");
    let text = ok(&["info", s(&store), "demo"]);

    let version = json["version"].as_str().unwrap();
    assert!(
        text.starts_with(&format!("version   {version}\n")),
        "{text}"
    );

    // The Table-2 row is the line after the header; its last six columns are the numbers.
    let lines: Vec<&str> = text.lines().collect();
    let header = lines
        .iter()
        .position(|l| l.contains("Dense points"))
        .expect("header");
    let cells: Vec<&str> = lines[header + 1].split_whitespace().collect();
    let row: Vec<u64> = cells[cells.len() - 6..]
        .iter()
        .map(|n| n.replace(',', "").parse().expect("numeric Table-2 cell"))
        .collect();
    let st = &json["manifest"]["stats"];
    let want: Vec<u64> = [
        "subjects_ok",
        "subjects_failed",
        "dense_points",
        "patches_total",
        "patches_train",
        "patches_test",
    ]
    .iter()
    .map(|k| st[*k].as_u64().unwrap_or_else(|| panic!("stats.{k}")))
    .collect();
    assert_eq!(
        row,
        want,
        "text row {:?} vs JSON stats {st}",
        lines[header + 1]
    );
    assert_eq!(want[3], 4 * 30 * 3, "demo shape");
}

#[test]
fn log_lists_the_version_with_its_ref() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    demo(&store, "demo", "1");
    let version = version_of(&store, "demo");
    let log = ok(&["log", s(&store)]);
    let lines: Vec<&str> = log.lines().collect();
    assert_eq!(lines.len(), 1, "{log}");
    assert!(lines[0].starts_with(&version[..12]), "{log}");
    assert!(lines[0].ends_with("<- demo"), "{log}");
}

#[test]
fn demo_is_deterministic_and_gc_keeps_reachable_objects() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    demo(&a, "demo", "1");
    demo(&b, "demo", "1");
    let id = version_of(&a, "demo");
    assert_eq!(
        id,
        version_of(&b, "demo"),
        "same inputs, different version ids"
    );

    // Re-running into the same store changes nothing and leaves nothing for gc.
    let before = object_files(&a);
    demo(&a, "demo", "1");
    assert_eq!(version_of(&a, "demo"), id);
    assert_eq!(object_files(&a), before);
    let report = ok(&["gc", s(&a)]);
    assert_eq!(gc_count(&report, "removed"), 0, "{report}");
    assert_eq!(gc_count(&report, "kept"), before.len() as u64, "{report}");
    assert_eq!(object_files(&a), before);
    ok(&["verify", s(&a)]);
}

#[test]
fn gc_removes_objects_no_ref_reaches() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    demo(&store, "demo", "1");
    let kept_objects = object_files(&store);
    demo(&store, "other", "2");
    let orphan = version_of(&store, "other");
    assert_ne!(orphan, version_of(&store, "demo"));
    // The CLI cannot delete a ref, so re-point "other" at the seed-1 version instead: the
    // seed-2 version's objects become unreachable.
    demo(&store, "other", "1");
    assert_eq!(version_of(&store, "other"), version_of(&store, "demo"));

    let report = ok(&["gc", s(&store)]);
    assert!(gc_count(&report, "removed") > 0, "{report}");
    assert_eq!(
        object_files(&store),
        kept_objects,
        "gc must keep exactly the reachable set"
    );
    let orphan_path = store.join("objects").join(&orphan[..2]).join(&orphan[2..]);
    assert!(!orphan_path.exists(), "unreachable manifest survived gc");
    let verify = ok(&["verify", s(&store)]);
    assert!(verify.starts_with("ok"), "{verify}");
}

#[test]
fn info_on_a_missing_ref_fails_with_not_found() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    demo(&store, "demo", "1");
    let err = fails(2, &["info", s(&store), "no-such-ref"]);
    assert!(err.contains("not found"), "{err}");
    assert!(err.contains("no-such-ref"), "{err}");
}

#[test]
fn info_on_a_directory_that_is_not_a_store_fails() {
    let dir = tempfile::tempdir().unwrap();
    let err = fails(2, &["info", s(dir.path())]);
    assert!(err.starts_with("error:"), "{err}");
    assert!(err.contains("not a usable PorePatch store"), "{err}");
}

#[test]
fn ref_names_cannot_escape_the_store() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    demo(&store, "demo", "1");
    let err = fails(2, &["info", s(&store), "../../etc/passwd"]);
    assert!(err.contains("invalid ref name"), "{err}");
}

#[test]
fn build_records_generator_weights_training_version_and_parents() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    let store = dir.path().join("store");
    ok(&[
        "synth",
        "--out",
        s(&ws),
        "--subjects",
        "2",
        "--width",
        "160",
        "--height",
        "200",
        "--dense-points",
        "300",
        "--test-every",
        "2",
    ]);
    let common = [
        "--workspace",
        s(&ws),
        "--store",
        s(&store),
        "--pairs",
        "200",
    ];
    let mut first = vec!["build", "--ref", "v1"];
    first.extend_from_slice(&common);
    let out = ok(&first);
    assert!(
        out.contains("Dense points") && out.contains("PSIFT"),
        "{out}"
    );
    let v1 = version_of(&store, "v1");

    let weights = dir.path().join("hynet.pt");
    std::fs::write(&weights, b"pretend TorchScript weights").unwrap();
    let mut second = vec![
        "build",
        "--ref",
        "v2",
        "--label",
        "v2",
        "--parent",
        "v1",
        "--trained-on",
        "v1",
        "--generator",
        "Pore-HyNet-V1",
        "--generator-arch",
        "HyNet",
        "--generator-weights",
        s(&weights),
        // A seed above 2^53 - 1 is recorded as a decimal string (SPEC.md §5.1), not refused.
        "--seed",
        "18446744073709551615",
    ];
    second.extend_from_slice(&common);
    ok(&second);
    let info = info_json(&store, "v2");
    let m = &info["manifest"];
    let g = &m["provenance"]["generator"];
    assert_eq!(g["name"], "Pore-HyNet-V1");
    assert_eq!(g["architecture"], "HyNet");
    let want = porepatch::ObjectId::of(b"pretend TorchScript weights").to_hex();
    assert_eq!(g["weights_blake3"], want.as_str());
    assert_eq!(g["trained_on"], v1.as_str());
    assert_eq!(m["parents"][0], v1.as_str());
    let options = &m["provenance"]["builder"]["options"];
    assert_eq!(options["pair_seed"], "18446744073709551615");
    assert_eq!(m["pair_source"]["seed"], "18446744073709551615");
    let log = ok(&["log", s(&store)]);
    assert_eq!(log.lines().count(), 2, "{log}");
    // Compare-and-swap: a build that expects another value of the ref is refused.
    let mut stale = vec!["build", "--ref", "v2", "--expect", v1.as_str()];
    stale.extend_from_slice(&common);
    let out = porepatch(&stale);
    assert_eq!(
        out.status.code(),
        Some(4),
        "a ref conflict exits 4 (README, Exit codes)"
    );
    assert!(
        stderr(&out).contains("changed concurrently"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn mine_then_evaluate_on_hard_pairs_and_refuse_without_them() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    demo(&store, "demo", "1");
    let st = s(&store);
    // A version without mined pairs: a clear error pointing at `porepatch mine`.
    let err = fails(
        2,
        &["eval", st, "demo", "--descriptor", "raw", "--pairs", "hard"],
    );
    assert!(
        err.contains("pairs_hard") && err.contains("porepatch mine"),
        "{err}"
    );
    let out = ok(&[
        "mine",
        st,
        "demo",
        "--descriptor",
        "raw",
        "--k",
        "2",
        "--ref",
        "hard",
    ]);
    let mined: u64 = out
        .split_whitespace()
        .nth(1)
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no pair count in {out:?}"));
    assert!(mined > 0, "{out}");
    let info: Value = serde_json::from_str(&ok(&["info", st, "hard", "--json"])).unwrap();
    assert_eq!(info["manifest"]["format"], "porepatch/2.1");
    assert_eq!(info["manifest"]["tables"]["pairs_hard"]["rows"], mined);
    let args = [
        "eval",
        st,
        "hard",
        "--descriptor",
        "raw",
        "--pairs",
        "hard",
        "--json",
    ];
    let report: Value = serde_json::from_str(&ok(&args)).unwrap();
    assert_eq!(report["pairs"], mined);
    assert_eq!(report["pair_set"], "hard");
    let fpr = report["fpr95"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&fpr), "{report}");
    ok(&["verify", st]);
}

#[test]
fn a_closed_stdout_pipe_ends_quietly_with_141() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    // 300 subjects → one shard each → `info --json` is larger than a pipe buffer (64 KiB), so
    // the writer must hit the closed pipe.
    let args = ["--subjects", "300", "--labels", "2", "--views", "2"];
    ok(&[&["demo", "--procedural", "--out", s(&store)][..], &args[..]].concat());
    let mut child = Command::new(env!("CARGO_BIN_EXE_porepatch"))
        .args(["info", s(&store), "demo", "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(141), "stderr:\n{err}");
    assert!(!err.contains("panicked"), "{err}");
}
