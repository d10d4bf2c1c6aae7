//! `porepatch eval` end to end on a small procedural demo store: JSON and text reports, the
//! per-subject breakdown, agreement with the library computed pair by pair, and error exits.

mod common;

use std::path::Path;

use common::{fails, ok, procedural_demo, s};

use porepatch::describe::{describe_indices, open, ModelOptions};
use porepatch::eval::{fpr_at_recall, roc_auc, Compat};
use porepatch::{Dataset, NoProgress, Store};
use serde_json::Value;

/// 8 subjects so two land in the test split (every 4th), 40 labels × 4 views each.
fn demo(dir: &Path) -> std::path::PathBuf {
    procedural_demo(dir, 8, 40, 4)
}

fn json(args: &[&str]) -> Value {
    let text = ok(args);
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("not JSON: {e}\n{text}"))
}

#[test]
fn eval_raw_on_a_demo_store() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo(dir.path());
    let st = s(&store);
    let r = json(&[
        "eval",
        st,
        "demo",
        "--descriptor",
        "raw",
        "--json",
        "--bootstrap",
        "100",
    ]);
    assert_eq!(r["descriptor"], "raw");
    assert_eq!(r["pair_set"], "random");
    assert_eq!(r["compat"], "exact");
    let pairs = r["pairs"].as_u64().unwrap();
    assert!(pairs > 0 && r["positives"].as_u64().unwrap() > 0, "{r}");
    assert!(r["patches"].as_u64().unwrap() > 0 && r["patches_per_second"].as_f64().unwrap() > 0.0);
    let fpr = r["fpr95"].as_f64().unwrap();
    let [lo, hi] = [0, 1].map(|i| r["ci95"][i].as_f64().unwrap());
    assert!((0.0..=1.0).contains(&fpr) && lo <= hi, "{r}");
    // Per subject of patch_a: the test subjects, pair counts adding up.
    let subjects = r["per_subject"].as_array().unwrap();
    assert_eq!(subjects.len(), 2, "{r}");
    let sum: u64 = subjects.iter().map(|g| g["pairs"].as_u64().unwrap()).sum();
    assert_eq!(sum, pairs);

    // The same numbers computed pair by pair through the library.
    let ds = Dataset::open(&Store::open(&store).unwrap(), "demo").unwrap();
    let raw = open("raw", &ModelOptions::default()).unwrap();
    let rows = ds.pairs().unwrap();
    let (mut d, mut m) = (Vec::new(), Vec::new());
    for p in &rows {
        let x = describe_indices(&ds, raw.as_ref(), &[p.patch_a, p.patch_b], &NoProgress).unwrap();
        let (a, b) = x.split_at(raw.dim());
        d.push(
            a.iter()
                .zip(b)
                .map(|(p, q)| (p - q) * (p - q))
                .sum::<f32>()
                .sqrt(),
        );
        m.push(p.is_match);
    }
    assert_eq!(fpr, fpr_at_recall(&d, &m, 0.95, Compat::Exact).unwrap());
    assert_eq!(r["auc"].as_f64().unwrap(), roc_auc(&d, &m).unwrap());

    // HardNet compat never accepts more; bootstrap is reproducible.
    let h = json(&[
        "eval",
        st,
        "demo",
        "--descriptor",
        "raw",
        "--json",
        "--compat",
        "hardnet",
        "--bootstrap",
        "100",
    ]);
    assert_eq!(h["compat"], "hardnet");
    assert!(h["fpr95"].as_f64().unwrap() <= fpr);
    let again = json(&[
        "eval",
        st,
        "demo",
        "--descriptor",
        "raw",
        "--json",
        "--bootstrap",
        "100",
    ]);
    assert_eq!(again["ci95"], r["ci95"]);

    // Text: the table's columns and a row per subject.
    let text = ok(&["eval", st, "--descriptor", "raw", "--bootstrap", "20"]);
    for column in [
        "descriptor",
        "pairs",
        "FPR95 (%)",
        "95 % CI",
        "AUC",
        "AP",
        "patches/s",
        "raw",
        "random",
        "subject",
    ] {
        assert!(text.contains(column), "{column} missing:\n{text}");
    }
}

#[test]
fn eval_errors_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo(dir.path());
    let st = s(&store);
    let e = fails(
        2,
        &["eval", st, "demo", "--descriptor", "raw", "--pairs", "hard"],
    );
    assert!(e.contains("pairs_hard"), "{e}");
    let e = fails(2, &["eval", st, "demo", "--descriptor", "nope"]);
    assert!(e.contains("nope"), "{e}");
    fails(2, &["eval", st, "demo"]); // no --descriptor
    fails(2, &["eval"]); // neither STORE nor --distances
    let file = dir.path().join("d.csv");
    std::fs::write(&file, "distance,is_match\n0.1,1\n0.2,0\n").unwrap();
    fails(2, &["eval", st, "--distances", s(&file)]);
    let r = json(&["eval", "--distances", s(&file), "--json"]);
    assert_eq!(r["fpr95"], 0.0);
    let text = ok(&["eval", "--help"]);
    assert!(
        text.contains("Example") && text.contains("porepatch eval"),
        "{text}"
    );
}
