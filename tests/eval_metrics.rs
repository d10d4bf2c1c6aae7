//! The FPR95 evaluator (SPEC.md §8): hand-computed cases, degenerate inputs, the linear-time
//! selection against a naive full sort (proptest), bootstrap determinism and distance files.

mod common;

use std::path::Path;

use common::npy;

use porepatch::eval::distances::{parse_csv, parse_npy};
use porepatch::eval::{
    average_precision, bootstrap_fpr, evaluate, fpr_at_recall, fpr_threshold_at_recall,
    read_distances, roc_auc, Compat, EvalOptions,
};
use proptest::prelude::*;

// ---------------------------------------------------------------- naive references

/// The SPEC definition with a full sort of the positives.
fn naive_exact(d: &[f32], m: &[bool], recall: f64) -> f64 {
    let mut pos: Vec<f32> = d
        .iter()
        .zip(m)
        .filter(|(_, &m)| m)
        .map(|(&d, _)| d)
        .collect();
    pos.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let k = ((recall * pos.len() as f64).ceil() as usize).clamp(1, pos.len());
    let t = pos[k - 1];
    let neg = m.iter().filter(|&&m| !m).count();
    let fp = d.iter().zip(m).filter(|(&d, &m)| !m && d <= t).count();
    fp as f64 / neg as f64
}

/// A literal port of DagnyT/hardnet `ErrorRateAt95Recall` with a stable argsort.
fn naive_hardnet(d: &[f32], m: &[bool], recall: f64) -> f64 {
    let mut order: Vec<usize> = (0..d.len()).collect();
    order.sort_by(|&a, &b| d[a].partial_cmp(&d[b]).unwrap()); // stable
    let labels: Vec<bool> = order.iter().map(|&i| m[i]).collect();
    let p = labels.iter().filter(|&&l| l).count() as f64;
    let mut cum = 0.0;
    let mut cut = 0;
    for (i, &l) in labels.iter().enumerate() {
        cum += f64::from(u8::from(l));
        if cum >= recall * p {
            cut = i;
            break;
        }
    }
    let fp = labels[..cut].iter().filter(|&&l| !l).count() as f64;
    let tn = labels[cut..].iter().filter(|&&l| !l).count() as f64;
    fp / (fp + tn)
}

/// O(P·N) AUC: P(d_pos < d_neg) + ½ P(d_pos == d_neg).
fn naive_auc(d: &[f32], m: &[bool]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (i, &mi) in m.iter().enumerate() {
        for (j, &mj) in m.iter().enumerate() {
            if mi && !mj {
                den += 1.0;
                if d[i] < d[j] {
                    num += 1.0;
                } else if d[i] == d[j] {
                    num += 0.5;
                }
            }
        }
    }
    num / den
}

/// O(n²) AP: for each distinct threshold, (ΔR)·precision.
fn naive_ap(d: &[f32], m: &[bool]) -> f64 {
    let mut t: Vec<f32> = d.to_vec();
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t.dedup_by(|a, b| a == b);
    let p = m.iter().filter(|&&m| m).count() as f64;
    let (mut ap, mut last_recall) = (0.0, 0.0);
    for &th in &t {
        let tp = d.iter().zip(m).filter(|(&x, &y)| y && x <= th).count() as f64;
        let all = d.iter().filter(|&&x| x <= th).count() as f64;
        ap += (tp / p - last_recall) * (tp / all);
        last_recall = tp / p;
    }
    ap
}

// ---------------------------------------------------------------- hand-computed cases

#[test]
fn hand_computed_fpr() {
    let d = [0.1, 0.2, 0.3, 0.4, 0.25, 0.5];
    let m = [true, true, true, true, false, false];
    // P = 4, k = ceil(3.8) = 4, d* = 0.4; the negative 0.25 is accepted.
    assert_eq!(
        fpr_threshold_at_recall(&d, &m, 0.95, Compat::Exact).unwrap(),
        (0.5, 0.4)
    );
    assert_eq!(fpr_at_recall(&d, &m, 0.95, Compat::HardNet).unwrap(), 0.5);
    // recall 0.5: k = 2, d* = 0.2: nothing accepted.
    assert_eq!(fpr_at_recall(&d, &m, 0.5, Compat::Exact).unwrap(), 0.0);
    assert_eq!(fpr_at_recall(&d, &m, 0.5, Compat::HardNet).unwrap(), 0.0);
    // recall 1: d* = 0.4 still.
    assert_eq!(fpr_at_recall(&d, &m, 1.0, Compat::Exact).unwrap(), 0.5);
}

#[test]
fn ties_with_the_threshold() {
    // Exact accepts every negative tied with d*; HardNet cuts by input order.
    let d = [1.0, 1.0, 1.0, 2.0];
    let before = [true, true, false, false]; // negative after the cut positive
    let after = [false, true, true, false]; // negative before it
    assert_eq!(
        fpr_at_recall(&d, &before, 0.95, Compat::Exact).unwrap(),
        0.5
    );
    assert_eq!(fpr_at_recall(&d, &after, 0.95, Compat::Exact).unwrap(), 0.5);
    assert_eq!(
        fpr_at_recall(&d, &before, 0.95, Compat::HardNet).unwrap(),
        0.0
    );
    assert_eq!(
        fpr_at_recall(&d, &after, 0.95, Compat::HardNet).unwrap(),
        0.5
    );
    // −0.0 and +0.0 are the same distance.
    let d = [-0.0, 0.0];
    assert_eq!(
        fpr_at_recall(&d, &[true, false], 0.95, Compat::Exact).unwrap(),
        1.0
    );
    assert_eq!(roc_auc(&d, &[true, false]).unwrap(), 0.5);
}

#[test]
fn all_equal_distances() {
    let n = 2000;
    let d = vec![1.0f32; n];
    let m: Vec<bool> = (0..n).map(|i| i % 2 == 0).collect();
    assert_eq!(fpr_at_recall(&d, &m, 0.95, Compat::Exact).unwrap(), 1.0);
    // The 950th positive sits at index 1898; 949 negatives precede it.
    assert_eq!(fpr_at_recall(&d, &m, 0.95, Compat::HardNet).unwrap(), 0.949);
    assert_eq!(roc_auc(&d, &m).unwrap(), 0.5);
    assert_eq!(average_precision(&d, &m).unwrap(), 0.5);
}

#[test]
fn hand_computed_auc_ap() {
    // Positives 0.1, 0.5; negatives 0.3, 0.5.
    let d = [0.1, 0.3, 0.5, 0.5];
    let m = [true, false, true, false];
    // (0.1<0.3) + (0.1<0.5) + 0 + ½ = 2.5 of 4.
    assert_eq!(roc_auc(&d, &m).unwrap(), 0.625);
    // t = 0.1: ΔR ½ × precision 1; t = 0.5: ΔR ½ × precision 2/4.
    assert_eq!(average_precision(&d, &m).unwrap(), 0.75);
    let perfect = [true, false, true, false];
    assert_eq!(roc_auc(&[0.1, 0.4, 0.35, 0.8], &perfect).unwrap(), 1.0);
    assert_eq!(
        average_precision(&[0.1, 0.4, 0.35, 0.8], &perfect).unwrap(),
        1.0
    );
    // AP without negatives is 1.
    assert_eq!(average_precision(&[0.3, 0.1], &[true, true]).unwrap(), 1.0);
}

// ---------------------------------------------------------------- degenerate inputs

fn err(r: porepatch::Result<f64>) -> String {
    match r {
        Ok(v) => panic!("expected an error, got {v}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn degenerate_inputs_are_errors_not_nan() {
    let e = err(fpr_at_recall(
        &[0.1, 0.2],
        &[false, false],
        0.95,
        Compat::Exact,
    ));
    assert!(e.contains("0 positives"), "{e}");
    let e = err(fpr_at_recall(
        &[0.1, 0.2],
        &[true, true],
        0.95,
        Compat::HardNet,
    ));
    assert!(e.contains("0 negatives"), "{e}");
    let e = err(fpr_at_recall(&[], &[], 0.95, Compat::Exact));
    assert!(e.contains("0 positives"), "{e}");
    for r in [0.0, -0.1, 1.5, f64::NAN] {
        let e = err(fpr_at_recall(&[0.1, 0.2], &[true, false], r, Compat::Exact));
        assert!(e.contains("recall"), "{e}");
    }
    let e = err(fpr_at_recall(
        &[0.1, 0.2, f32::NAN, 0.3],
        &[true, false, true, false],
        0.95,
        Compat::Exact,
    ));
    assert!(e.contains("distances[2]") && e.contains("NaN"), "{e}");
    let e = err(fpr_at_recall(&[0.1, 0.2], &[true], 0.95, Compat::Exact));
    assert!(e.contains("1 labels for 2 distances"), "{e}");
    assert!(err(roc_auc(&[0.1], &[true])).contains("0 negatives"));
    assert!(err(average_precision(&[0.1], &[false])).contains("0 positives"));
    let e = evaluate(&[0.1], &[true], None, &EvalOptions::default()).unwrap_err();
    assert!(e.to_string().contains("0 negatives"), "{e}");
    let e = bootstrap_fpr(&[0.1], &[false], 0.95, Compat::Exact, 10, 0, 0.95).unwrap_err();
    assert!(e.to_string().contains("0 positives"), "{e}");
}

// ---------------------------------------------------------------- linear time = full sort

/// Random (or tie-heavy: few distinct values, ±0) distances with at least one of each class.
fn inputs() -> impl Strategy<Value = (Vec<f32>, Vec<bool>, f64)> {
    let tie_heavy = prop::collection::vec(
        (
            prop::sample::select(vec![-0.0f32, 0.0, 0.5, 1.0, 1.5, 2.0]),
            any::<bool>(),
        ),
        2..200,
    );
    let random = prop::collection::vec((-1e3f32..1e3, any::<bool>()), 2..400);
    let recall = prop_oneof![Just(0.95), Just(1.0), 1e-6f64..=1.0];
    (prop_oneof![tie_heavy, random], recall).prop_map(|(mut v, r)| {
        v[0].1 = true;
        v[1].1 = false;
        let (d, m) = v.into_iter().unzip();
        (d, m, r)
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]
    #[test]
    fn selection_equals_full_sort((d, m, r) in inputs()) {
        prop_assert_eq!(fpr_at_recall(&d, &m, r, Compat::Exact).unwrap(), naive_exact(&d, &m, r));
        prop_assert_eq!(fpr_at_recall(&d, &m, r, Compat::HardNet).unwrap(), naive_hardnet(&d, &m, r));
        prop_assert!((roc_auc(&d, &m).unwrap() - naive_auc(&d, &m)).abs() < 1e-12);
        prop_assert!((average_precision(&d, &m).unwrap() - naive_ap(&d, &m)).abs() < 1e-12);
        // HardNet never accepts more than the exact definition.
        prop_assert!(fpr_at_recall(&d, &m, r, Compat::HardNet).unwrap()
            <= fpr_at_recall(&d, &m, r, Compat::Exact).unwrap());
    }
}

// ---------------------------------------------------------------- bootstrap

fn sample(n: usize) -> (Vec<f32>, Vec<bool>) {
    let mut rng = porepatch::rng::SplitMix64::new(7);
    (0..n)
        .map(|i| {
            let m = i % 2 == 0;
            let u = (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
            (if m { u } else { u + 0.6 }, m)
        })
        .unzip()
}

#[test]
fn bootstrap_is_deterministic_across_thread_pools() {
    let (d, m) = sample(3000);
    let run = |threads: usize, seed: u64| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| bootstrap_fpr(&d, &m, 0.95, Compat::Exact, 200, seed, 0.95))
            .unwrap()
            .unwrap()
    };
    let one = run(1, 5);
    assert_eq!(one, run(4, 5));
    assert_ne!(one, run(4, 6), "another seed gives another interval");
    let point = fpr_at_recall(&d, &m, 0.95, Compat::Exact).unwrap();
    assert!(
        one.lo <= point && point <= one.hi && one.lo < one.hi,
        "{one:?} vs {point}"
    );
    assert_eq!(
        bootstrap_fpr(&d, &m, 0.95, Compat::Exact, 0, 5, 0.95).unwrap(),
        None
    );
    let rep = evaluate(
        &d,
        &m,
        None,
        &EvalOptions {
            bootstrap: 200,
            seed: 5,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(rep.ci95, Some([one.lo, one.hi]));
}

#[test]
fn per_group_breakdown() {
    let d = [0.1, 0.9, 0.2, 0.3, 0.4, 0.5];
    let m = [true, false, true, false, true, true];
    let groups = [0u32, 0, 2, 2, 2, 2];
    let names: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
    let opts = EvalOptions {
        bootstrap: 0,
        ..Default::default()
    };
    let rep = evaluate(&d, &m, Some((&groups, &names)), &opts).unwrap();
    assert_eq!(rep.per_subject.len(), 2, "b has no pairs");
    assert_eq!(rep.per_subject[0].subject, "a");
    assert_eq!(rep.per_subject[0].fpr95, Some(0.0));
    assert_eq!(rep.per_subject[1].subject, "c");
    // Positives 0.2, 0.4, 0.5 → d* = 0.5 accepts the negative 0.3.
    assert_eq!(rep.per_subject[1].fpr95, Some(1.0));
    let rep = evaluate(&d, &m, Some((&[0, 0, 1, 1, 1, 1], &names[..2])), &opts).unwrap();
    assert_eq!(rep.per_subject.len(), 2);
    let lonely = evaluate(&d, &m, Some((&[0, 0, 0, 0, 0, 1], &names[..2])), &opts).unwrap();
    assert_eq!(lonely.per_subject[1].note.as_deref(), Some("no negatives"));
    assert_eq!(lonely.per_subject[1].fpr95, None);
    let e = evaluate(&d, &m, Some((&[0, 0, 0, 0, 0, 3], &names)), &opts).unwrap_err();
    assert!(e.to_string().contains("groups[5]"), "{e}");
}

// ---------------------------------------------------------------- distance files

fn csv(text: &str) -> porepatch::Result<(Vec<f32>, Vec<bool>)> {
    parse_csv(Path::new("d.csv"), text)
}

#[test]
fn csv_parsing() {
    let (d, m) = csv("distance,is_match\r\n0.5,1\r\n1e-3,0\n\n2,true\n3.25,False\n").unwrap();
    assert_eq!(d, vec![0.5, 1e-3, 2.0, 3.25]);
    assert_eq!(m, vec![true, false, true, false]);
    let (d, m) = csv("\u{feff}\"distance\",\"is_match\"\n0.5,1.0\n").unwrap();
    assert_eq!((d, m), (vec![0.5], vec![true]));
    assert_eq!(csv("distance,is_match\n").unwrap().0.len(), 0);
    let cases = [
        ("d,m\n0.5,1\n", "line 1", "header"),
        ("", "line 1", "header"),
        ("distance,is_match\n0.5,1\n0.7\n", "line 3", "1 fields"),
        ("distance,is_match\n0.5,1,2\n", "line 2", "3 fields"),
        ("distance,is_match\nabc,1\n", "line 2", "not a number"),
        ("distance,is_match\n0.1,0\nNaN,1\n", "line 3", "NaN"),
        ("distance,is_match\n0.5,2\n", "line 2", "is_match"),
        ("distance,is_match\n0.5,yes\n", "line 2", "is_match"),
    ];
    for (text, at, what) in cases {
        let e = csv(text).unwrap_err().to_string();
        assert!(
            e.contains("d.csv") && e.contains(at) && e.contains(what),
            "{text:?}: {e}"
        );
    }
}

#[test]
fn npy_parsing() {
    let p = Path::new("d.npy");
    let vals = [0.25, 1.0, 0.75, 0.0, 2.5, 1.0];
    for descr in ["<f4", "<f8"] {
        let (d, m) = parse_npy(p, &npy(descr, false, "(3, 2)", &vals)).unwrap();
        assert_eq!(d, vec![0.25, 0.75, 2.5]);
        assert_eq!(m, vec![true, false, true]);
    }
    assert_eq!(
        parse_npy(p, &npy("<f4", false, "(0, 2)", &[]))
            .unwrap()
            .0
            .len(),
        0
    );
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (npy("<f4", true, "(3, 2)", &vals), "fortran_order True"),
        (npy(">f4", false, "(3, 2)", &vals), "big-endian"),
        (npy("<i8", false, "(3, 2)", &vals), "not supported"),
        (npy("<f4", false, "(2, 3)", &vals), "not N×2"),
        (npy("<f4", false, "(6,)", &vals), "not N×2"),
        (npy("<f4", false, "(4, 2)", &vals), "data bytes"),
        (
            npy("<f4", false, "(3, 2)", &[0.1, 1.0, 0.2, 0.5, 0.3, 0.0]),
            "row 1",
        ),
        (
            npy("<f8", false, "(2, 2)", &[0.1, 1.0, f64::NAN, 0.0]),
            "row 1: distance is NaN",
        ),
        (b"\x93NUMPY\x01\x00\xff\xff{}".to_vec(), "runs past the end"),
        (b"\x93NUMPY\x07\x00\x00\x00".to_vec(), "format version 7"),
    ];
    for (bytes, what) in cases {
        let e = parse_npy(p, &bytes).unwrap_err().to_string();
        assert!(e.contains("d.npy") && e.contains(what), "{what}: {e}");
    }
}

#[test]
fn read_distances_detects_the_format() {
    let dir = tempfile::tempdir().unwrap();
    let c = dir.path().join("x.csv");
    std::fs::write(&c, "distance,is_match\n0.5,1\n0.25,0\n").unwrap();
    let n = dir.path().join("x.dat");
    std::fs::write(&n, npy("<f8", false, "(2, 2)", &[0.5, 1.0, 0.25, 0.0])).unwrap();
    assert_eq!(read_distances(&c).unwrap(), read_distances(&n).unwrap());
    let e = read_distances(&dir.path().join("missing.csv"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.csv"), "{e}");
    std::fs::write(&c, [0xff, 0xfe, 0x00]).unwrap();
    assert!(read_distances(&c)
        .unwrap_err()
        .to_string()
        .contains("UTF-8"));
}

#[test]
fn large_tie_heavy_input_spanning_many_work_chunks() {
    // Well above the 65,536-pair work chunk, so chunk offsets of the stable order matter.
    let mut rng = porepatch::rng::SplitMix64::new(11);
    let (d, m): (Vec<f32>, Vec<bool>) = (0..300_000)
        .map(|_| (rng.below(9) as f32 / 4.0, rng.below(3) == 0))
        .unzip();
    for r in [0.95, 0.5, 1.0, 0.333] {
        assert_eq!(
            fpr_at_recall(&d, &m, r, Compat::Exact).unwrap(),
            naive_exact(&d, &m, r)
        );
        assert_eq!(
            fpr_at_recall(&d, &m, r, Compat::HardNet).unwrap(),
            naive_hardnet(&d, &m, r)
        );
    }
    let mut d2 = d.clone();
    d2[299_999] = f32::NAN;
    let e = fpr_at_recall(&d2, &m, 0.95, Compat::Exact)
        .unwrap_err()
        .to_string();
    assert!(e.contains("distances[299999]"), "{e}");
}
