//! `porepatch export ubc` / `porepatch import ubc` end to end: what a user types and sees, exit
//! codes, the stale-cache refusal and a byte-identical round trip.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{fails, ok, s};

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().into_string().unwrap(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect()
}

#[test]
fn help_shows_examples() {
    let help = ok(&["export", "ubc", "--help"]);
    assert!(
        help.contains("porepatch export ubc demo-store demo --out"),
        "{help}"
    );
    assert!(help.contains("--remove-stale-cache") && help.contains("--pairs"));
    let help = ok(&["import", "ubc", "--help"]);
    assert!(
        help.contains("porepatch import ubc") && help.contains("--name"),
        "{help}"
    );
    assert!(ok(&["--help"]).contains("export"));
}

#[test]
fn export_import_round_trip() {
    let tmp = tempfile::tempdir().unwrap();
    let store = common::procedural_demo(tmp.path(), 4, 30, 3);
    let root = tmp.path().join("root");
    let dir = root.join("liberty");
    let out = ok(&[
        "export",
        "ubc",
        s(&store),
        "demo",
        "--out",
        s(&dir),
        "--pairs",
        "50,100",
    ]);
    assert!(
        out.contains("exported 360 patches of 120 points (all) into 2 sheets"),
        "{out}"
    );
    assert!(
        out.contains("m50_100_100_0.txt: 100 pairs (from the pairs table)"),
        "{out}"
    );
    // Refusals: non-empty DIR, stale cache, bad split; exit code 2, nothing changed.
    let e = fails(2, &["export", "ubc", s(&store), "demo", "--out", s(&dir)]);
    assert!(e.contains("--force"), "{e}");
    std::fs::write(root.join("liberty.pt"), "stale").unwrap();
    let e = fails(
        2,
        &[
            "export",
            "ubc",
            s(&store),
            "demo",
            "--out",
            s(&dir),
            "--force",
        ],
    );
    assert!(
        e.contains("liberty.pt") && e.contains("--remove-stale-cache"),
        "{e}"
    );
    let e = fails(
        2,
        &[
            "export",
            "ubc",
            s(&store),
            "demo",
            "--out",
            s(&dir),
            "--split",
            "dev",
        ],
    );
    assert!(e.contains("--split"), "{e}");
    let out = ok(&[
        "export",
        "ubc",
        s(&store),
        "demo",
        "--out",
        s(&dir),
        "--pairs",
        "50,100",
        "--force",
        "--remove-stale-cache",
    ]);
    assert!(out.contains("removed stale torchvision cache"), "{out}");
    assert!(!root.join("liberty.pt").exists());
    // Import and re-export: identical files.
    let store2 = tmp.path().join("store2");
    let out = ok(&[
        "import",
        "ubc",
        s(&dir),
        "--store",
        s(&store2),
        "--ref",
        "liberty",
    ]);
    assert!(
        out.contains("imported 360 patches of 120 points and 100 pairs"),
        "{out}"
    );
    let info = ok(&["info", s(&store2), "liberty"]);
    assert!(info.contains("UBC PhotoTour/liberty"), "{info}");
    let again = tmp.path().join("again");
    ok(&["export", "ubc", s(&store2), "liberty", "--out", s(&again)]);
    assert_eq!(files(&dir), files(&again));
    assert!(ok(&["verify", s(&store2)]).starts_with("ok"));
    // The imported version works with the evaluator.
    let eval = ok(&["eval", s(&store2), "liberty", "--descriptor", "raw"]);
    assert!(eval.contains("liberty"), "{eval}");
    // Bad input: the error names the file and line.
    std::fs::write(dir.join("m50_100_100_0.txt"), "1 0 0 99999 0 0\n").unwrap();
    let e = fails(
        2,
        &[
            "import",
            "ubc",
            s(&dir),
            "--store",
            s(&store2),
            "--ref",
            "bad",
        ],
    );
    assert!(
        e.contains("m50_100_100_0.txt: line 1: patch 99999 out of range"),
        "{e}"
    );
}
