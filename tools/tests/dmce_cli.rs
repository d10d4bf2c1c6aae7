//! `porepatch recon-metrics` and `porepatch select` end to end: metrics of synthetic workspaces
//! (one subject and a subject table), and the selection over the paper's published tables
//! written as recon-metrics JSON files.

mod common;

use std::path::Path;

use common::{fails, ok, s, small_workspaces};
use serde_json::Value;

fn json(text: &str) -> Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("not JSON: {e}\n{text}"))
}

fn paper() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/fixtures/paper-recon-tables.json"
    );
    json(&std::fs::read_to_string(path).unwrap())
}

/// Writes `value` to `dir/name.json` and returns the `NAME=FILE` argument.
fn candidate_file(dir: &Path, name: &str, value: &Value) -> String {
    let path = dir.join(format!("{name}.json"));
    std::fs::write(&path, serde_json::to_string(value).unwrap()).unwrap();
    format!("{name}={}", s(&path))
}

#[test]
fn select_reproduces_the_papers_table_6_choices() {
    let dir = tempfile::tempdir().unwrap();
    let f = paper();
    let args: Vec<String> = ["AFSRNet", "HyNet", "SDGMNet"]
        .iter()
        .map(|n| candidate_file(dir.path(), n, &f["v4"][*n]))
        .collect();
    let mut argv: Vec<&str> = vec!["select"];
    argv.extend(args.iter().map(String::as_str));
    let text = ok(&argv);
    assert!(text.contains("selected: AFSRNet"), "{text}");
    assert!(text.contains("wins: AFSRNet 6 HyNet 3 SDGMNet 0"), "{text}");
    argv.push("--json");
    let r = json(&ok(&argv));
    assert_eq!(r["overall"]["winner"], "AFSRNet");
    let per_subject = r["per_subject"].as_array().unwrap();
    assert_eq!(per_subject.len(), 9);
    for entry in per_subject {
        let (subject, selection) = (entry[0].as_str().unwrap(), &entry[1]);
        assert_eq!(
            selection["winner"], f["v4_best"][subject],
            "subject {subject}"
        );
    }
}

#[test]
fn select_reproduces_the_papers_stage_choices_from_single_rows() {
    let dir = tempfile::tempdir().unwrap();
    let f = paper();
    for stage in ["stage1", "stage2", "stage3"] {
        let stage_dir = dir.path().join(stage);
        std::fs::create_dir(&stage_dir).unwrap();
        let args: Vec<String> = f["stages"][stage]
            .as_object()
            .unwrap()
            .iter()
            .filter(|(name, _)| name.as_str() != "PSIFT")
            .map(|(name, row)| candidate_file(&stage_dir, name, row))
            .collect();
        let mut argv: Vec<&str> = vec!["select", "--json"];
        argv.extend(args.iter().map(String::as_str));
        let r = json(&ok(&argv));
        assert_eq!(r["overall"]["winner"], f["selected"][stage], "{stage}");
        assert_eq!(r["per_subject"], Value::Array(vec![]));
    }
}

#[test]
fn select_refuses_bad_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let f = paper();
    let a = candidate_file(dir.path(), "a", &f["stages"]["stage2"]["HyNet"]);
    assert!(fails(2, &["select", "no-equals-sign"]).contains("NAME=FILE"));
    assert!(fails(2, &["select", &a, &a]).contains("named twice"));
    assert!(fails(2, &["select", &a, "--tolerance", "1.5"]).contains("[0, 1)"));
    let missing = format!("b={}", s(&dir.path().join("missing.json")));
    fails(3, &["select", &a, &missing]);
    let junk = dir.path().join("junk.json");
    std::fs::write(&junk, br#"{"hello": 1}"#).unwrap();
    let junk = format!("j={}", s(&junk));
    assert!(fails(2, &["select", &a, &junk]).contains("not recon-metrics JSON"));
}

#[test]
fn recon_metrics_of_synthetic_workspaces() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    small_workspaces(&ws, 2);
    let one = json(&ok(&["recon-metrics", s(&ws.join("s000")), "--json"]));
    let images = std::fs::read_dir(ws.join("s000").join("images"))
        .unwrap()
        .count();
    assert_eq!(one["registered_images"], images as u64);
    assert_eq!(one["models"], 1);
    assert_eq!(one["dense_points"], 600);
    assert!(one["sparse_points"].as_u64().unwrap() > 0);
    let text = ok(&["recon-metrics", s(&ws.join("s000"))]);
    assert!(text.contains("dense points          600"), "{text}");
    let subjects = ws.join("subjects.toml");
    let table = json(&ok(&[
        "recon-metrics",
        "--subjects",
        s(&subjects),
        "--json",
    ]));
    let rows = table["subjects"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["subject"], "s000");
    // Table rows hold counts as numbers that means can share (200.0 for 200).
    assert_eq!(
        rows[0]["sparse_points"].as_f64(),
        one["sparse_points"].as_f64()
    );
    let mean = (rows[0]["sparse_points"].as_f64().unwrap()
        + rows[1]["sparse_points"].as_f64().unwrap())
        / 2.0;
    assert_eq!(table["all"]["sparse_points"].as_f64().unwrap(), mean);
    let text = ok(&["recon-metrics", "--subjects", s(&subjects)]);
    assert!(text.contains("All Subjects"), "{text}");
    // A table is what select reads: the same workspace twice ties, the first given wins.
    let file = dir.path().join("t.json");
    std::fs::write(&file, serde_json::to_string(&table).unwrap()).unwrap();
    let (x, y) = (format!("x={}", s(&file)), format!("y={}", s(&file)));
    assert!(ok(&["select", &x, &y]).contains("selected: x"));
    // No model at all: exit 2, naming the directory.
    let err = fails(2, &["recon-metrics", s(dir.path())]);
    assert!(err.contains("no sparse model"), "{err}");
}
