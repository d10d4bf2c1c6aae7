//! The selection rule against the paper's own published numbers (Tables 4 and 6, transcribed in
//! `tests/fixtures/paper-recon-tables.json`): every choice the paper made is reproduced, the
//! "All Subjects" rows are the unweighted means of the subject rows, and the counter-checks of
//! `shared/reference/dmce-loop.md` §1.4 hold (PSIFT must be excluded; a rule without the sparse
//! band picks the wrong Stage-1 model).

use std::collections::BTreeMap;

use porepatch::dmce::{
    compare, mean_row, select, Candidate, Criterion, MetricsFile, MetricsRow, MetricsTable,
};
use serde_json::Value;

fn fixture() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/paper-recon-tables.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn stage(f: &Value, name: &str) -> Vec<(String, MetricsRow)> {
    f["stages"][name]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), serde_json::from_value(v.clone()).unwrap()))
        .collect()
}

fn candidates(rows: &[(String, MetricsRow)], skip: &[&str]) -> Vec<Candidate> {
    rows.iter()
        .filter(|(n, _)| !skip.contains(&n.as_str()))
        .map(|(n, r)| {
            Candidate::new(
                n,
                r.dense_points,
                r.sparse_points,
                r.mean_reprojection_error,
            )
        })
        .collect()
}

fn v4_tables(f: &Value) -> Vec<(String, MetricsTable)> {
    ["AFSRNet", "HyNet", "SDGMNet"]
        .iter()
        .map(|n| {
            let t: MetricsTable = serde_json::from_value(f["v4"][*n].clone()).unwrap();
            (n.to_string(), t)
        })
        .collect()
}

#[test]
fn every_stage_choice_of_table_4_is_reproduced() {
    let f = fixture();
    for s in ["stage1", "stage2", "stage3"] {
        let rows = stage(&f, s);
        let chosen = select(&candidates(&rows, &["PSIFT"]), 0.05).unwrap();
        assert_eq!(chosen.winner, f["selected"][s], "{s}: {chosen:?}");
    }
    // Stage 1 in detail: HyNet, SDGMNet and AFSRNet are within 5 % of HyNet's dense points
    // (≥ 77,819.5), all three within 5 % of AFSRNet's sparse points (≥ 2,547.2), and HyNet has
    // the lowest reprojection error of them.
    let s1 = select(&candidates(&stage(&f, "stage1"), &["PSIFT"]), 0.05).unwrap();
    let kept = |i: usize| -> Vec<&str> {
        s1.steps[i]
            .candidates
            .iter()
            .filter(|c| c.2)
            .map(|c| c.0.as_str())
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect()
    };
    assert_eq!(s1.steps.len(), 3);
    assert_eq!(s1.steps[0].criterion, Criterion::DensePoints);
    assert_eq!(kept(0), ["AFSRNet", "HyNet", "SDGMNet"]);
    assert_eq!(kept(1), ["AFSRNet", "HyNet", "SDGMNet"]);
    assert_eq!(kept(2), ["HyNet"]);
    assert!((s1.steps[0].bound - 0.95 * 81_915.3).abs() < 1e-6);
}

#[test]
fn the_counter_checks_hold() {
    let f = fixture();
    let rows = stage(&f, "stage1");
    // With the handcrafted PSIFT among the candidates, the rule picks it.
    assert_eq!(
        select(&candidates(&rows, &[]), 0.05).unwrap().winner,
        "PSIFT"
    );
    // "Within 5 % on dense points, then the most sparse points" (no band on the sparse step)
    // would pick AFSRNet, which the paper did not.
    let no_sparse_band: Vec<Candidate> = {
        let all = candidates(&rows, &["PSIFT"]);
        let best = all
            .iter()
            .map(|c| c.dense_points.unwrap())
            .fold(0.0, f64::max);
        let mut within: Vec<Candidate> = all
            .into_iter()
            .filter(|c| c.dense_points.unwrap() >= 0.95 * best)
            .collect();
        within.sort_by(|a, b| b.sparse_points.total_cmp(&a.sparse_points));
        within.truncate(1);
        within
    };
    assert_eq!(no_sparse_band[0].name, "AFSRNet");
}

#[test]
fn every_per_subject_best_of_table_6_is_reproduced() {
    let f = fixture();
    let tables = v4_tables(&f);
    let files: Vec<(String, MetricsFile)> = tables
        .iter()
        .map(|(n, t)| (n.clone(), MetricsFile::Table(t.clone())))
        .collect();
    let c = compare(&files, 0.05).unwrap();
    let best: BTreeMap<String, String> = c
        .per_subject
        .iter()
        .map(|(s, sel)| (s.clone(), sel.winner.clone()))
        .collect();
    let paper: BTreeMap<String, String> = f["v4_best"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_str().unwrap().to_string()))
        .collect();
    assert_eq!(best.len(), 9);
    assert_eq!(best, paper);
    for (name, wins) in &c.wins {
        assert_eq!(*wins as u64, f["v4_wins"][name].as_u64().unwrap(), "{name}");
    }
    // The V4 round (Stage 4 → the published V4's generator) picks AFSRNet overall.
    assert_eq!(c.overall.winner, "AFSRNet");
}

#[test]
fn all_subjects_rows_are_unweighted_means_of_the_subjects() {
    let f = fixture();
    for (name, t) in v4_tables(&f) {
        let mean = mean_row(t.subjects.iter().map(|s| &s.metrics)).unwrap();
        let close = |a: f64, b: f64, digits: i32| (a - b).abs() <= 0.5 * 10f64.powi(-digits);
        assert!(close(mean.sparse_points, t.all.sparse_points, 1), "{name}");
        assert!(
            close(mean.mean_track_length, t.all.mean_track_length, 3),
            "{name}"
        );
        assert!(
            close(
                mean.mean_reprojection_error,
                t.all.mean_reprojection_error,
                3
            ),
            "{name}"
        );
        assert!(
            close(mean.dense_points.unwrap(), t.all.dense_points.unwrap(), 1),
            "{name}"
        );
        assert!(
            close(
                mean.inlier_matches.unwrap(),
                t.all.inlier_matches.unwrap(),
                1
            ),
            "{name}"
        );
        assert_eq!(
            mean.observations, None,
            "the paper has no observations column"
        );
    }
}

#[test]
fn bad_inputs_are_refused() {
    let c = |n: &str, d: Option<f64>| Candidate::new(n, d, 10.0, 0.5);
    assert!(select(&[], 0.05).is_err());
    assert!(select(&[c("a", Some(1.0))], 1.0).is_err());
    assert!(select(&[c("a", Some(1.0))], -0.1).is_err());
    assert!(select(&[c("a", Some(f64::NAN))], 0.05).is_err());
    let mixed = select(&[c("a", Some(1.0)), c("b", None)], 0.05).unwrap_err();
    assert!(
        mixed.to_string().contains("either every candidate"),
        "{mixed}"
    );
    // No dense clouds anywhere: the sparse points are the cloud.
    let s = select(
        &[
            Candidate::new("a", None, 100.0, 0.9),
            Candidate::new("b", None, 120.0, 0.9),
        ],
        0.05,
    )
    .unwrap();
    assert_eq!(s.steps[0].criterion, Criterion::SparsePointsAsCloud);
    assert_eq!(s.winner, "b");
    // Equal errors: the first given wins, whatever the order of the others.
    let tie = [
        Candidate::new("x", Some(100.0), 50.0, 0.7),
        Candidate::new("y", Some(100.0), 50.0, 0.7),
    ];
    assert_eq!(select(&tie, 0.05).unwrap().winner, "x");
}
