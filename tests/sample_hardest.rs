//! In-batch hardest negatives against an independent O(B²·D) reference: random inputs, exact
//! ties, the eps mask, label exclusion, thread-count independence and input errors.

use porepatch::rng::SplitMix64;
use porepatch::sample::{
    hardest_negatives, hardest_negatives_labeled, hardest_negatives_naive, HardestConfig,
    HardestNegative, NegativeSide,
};
use proptest::prelude::*;

/// Independent reference: every candidate as (distance f64, j, side rank), the minimum wins.
fn reference(
    a: &[f32],
    p: &[f32],
    dim: usize,
    labels: Option<&[u32]>,
    cfg: &HardestConfig,
) -> Vec<(u32, NegativeSide, f64)> {
    let b = a.len() / dim;
    let row = |m: &[f32], r: usize| m[r * dim..(r + 1) * dim].to_vec();
    let dist = |x: Vec<f32>, y: Vec<f32>| -> f64 {
        x.iter()
            .zip(&y)
            .map(|(&u, &v)| (u as f64 - v as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    (0..b)
        .map(|i| {
            let mut cands: Vec<(f64, u32, NegativeSide)> = Vec::new();
            for j in 0..b {
                if j == i || labels.is_some_and(|l| l[i] == l[j]) {
                    continue;
                }
                cands.push((dist(row(a, i), row(p, j)), j as u32, NegativeSide::Positive));
                cands.push((dist(row(a, j), row(p, i)), j as u32, NegativeSide::Anchor));
                if cfg.anchor_anchor {
                    cands.push((
                        dist(row(a, i), row(a, j)),
                        j as u32,
                        NegativeSide::AnchorAnchor,
                    ));
                }
                if cfg.positive_positive {
                    cands.push((
                        dist(row(p, i), row(p, j)),
                        j as u32,
                        NegativeSide::PositivePositive,
                    ));
                }
            }
            cands.retain(|c| c.0 >= cfg.eps as f64);
            cands.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
            cands.first().map(|&(d, j, s)| (j, s, d)).unwrap_or((
                u32::MAX,
                NegativeSide::Positive,
                f64::INFINITY,
            ))
        })
        .collect()
}

fn assert_matches(got: &[HardestNegative], want: &[(u32, NegativeSide, f64)], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert_eq!(
            (g.index, g.side),
            (w.0, w.1),
            "{what}: anchor {i}: {g:?} vs {w:?}"
        );
        if w.2.is_finite() {
            // f32 rounding of the reported distance: 1e-5 absolute, relative above 1.
            let tol = 1e-5 * w.2.max(1.0);
            assert!(
                (g.distance as f64 - w.2).abs() <= tol,
                "{what}: anchor {i}: {g:?} vs {w:?}"
            );
        } else {
            assert!(g.distance.is_infinite(), "{what}: anchor {i}");
        }
    }
}

fn gaussian_like(rng: &mut SplitMix64, n: usize, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|_| {
            let s: f32 = (0..4)
                .map(|_| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32)
                .sum();
            (s - 2.0) * scale
        })
        .collect()
}

fn configs() -> Vec<HardestConfig> {
    let mut out = Vec::new();
    for aa in [false, true] {
        for pp in [false, true] {
            out.push(HardestConfig {
                eps: 0.008,
                anchor_anchor: aa,
                positive_positive: pp,
            });
        }
    }
    out
}

fn check_all(a: &[f32], p: &[f32], dim: usize, labels: Option<&[u32]>, what: &str) {
    for cfg in configs() {
        let got = hardest_negatives_labeled(a, p, dim, labels, &cfg).unwrap();
        let naive = hardest_negatives_naive(a, p, dim, labels, &cfg).unwrap();
        assert_eq!(got, naive, "{what}: {cfg:?}: blocked vs library naive");
        assert_matches(
            &got,
            &reference(a, p, dim, labels, &cfg),
            &format!("{what} {cfg:?}"),
        );
    }
}

#[test]
fn random_inputs_match_reference() {
    let mut rng = SplitMix64::new(11);
    for &(b, dim) in &[(2, 1), (3, 7), (17, 8), (64, 33), (70, 128), (130, 16)] {
        for scale in [0.05f32, 1.0, 300.0] {
            let a = gaussian_like(&mut rng, b * dim, scale);
            // Positives near their anchors, as in training.
            let noise = gaussian_like(&mut rng, b * dim, scale * 0.3);
            let p: Vec<f32> = a.iter().zip(&noise).map(|(x, n)| x + n).collect();
            check_all(&a, &p, dim, None, &format!("B={b} D={dim} scale={scale}"));
        }
    }
}

#[test]
fn integer_grids_have_exact_ties_won_by_smallest_j() {
    let mut rng = SplitMix64::new(5);
    for &(b, dim) in &[(40, 3), (33, 9), (64, 2)] {
        let a: Vec<f32> = (0..b * dim).map(|_| rng.below(3) as f32).collect();
        let p: Vec<f32> = (0..b * dim).map(|_| rng.below(3) as f32).collect();
        check_all(&a, &p, dim, None, &format!("grid B={b} D={dim}"));
    }
    // Two identical positives: anchor 0's row ties between j = 1 and j = 2; j = 1 wins.
    let a = [0.0f32, 0.0, 10.0, 10.0, 20.0, 20.0];
    let p = [0.5f32, 0.0, 3.0, 4.0, 3.0, 4.0];
    let got = hardest_negatives(&a, &p, 2, &HardestConfig::default()).unwrap();
    assert_eq!(got[0].index, 1);
    assert_eq!(got[0].side, NegativeSide::Positive);
    assert_eq!(got[0].distance, 5.0);
}

#[test]
fn distances_below_eps_are_masked() {
    // Anchor 0's nearest positive (j = 1) sits 0.004 away: masked; j = 2 at 0.012 is taken.
    let dim = 4;
    let mut a = vec![0f32; 3 * dim];
    let mut p = vec![0f32; 3 * dim];
    a[..dim].copy_from_slice(&[1.0, 1.0, 1.0, 1.0]);
    p[..dim].copy_from_slice(&[5.0, 5.0, 5.0, 5.0]);
    p[dim..2 * dim].copy_from_slice(&[1.004, 1.0, 1.0, 1.0]);
    p[2 * dim..].copy_from_slice(&[1.0, 1.012, 1.0, 1.0]);
    a[dim..2 * dim].copy_from_slice(&[-7.0, 0.0, 0.0, 0.0]);
    a[2 * dim..].copy_from_slice(&[9.0, 0.0, 0.0, 0.0]);
    let got = hardest_negatives(&a, &p, dim, &HardestConfig::default()).unwrap();
    assert_eq!(got[0].index, 2, "{:?}", got[0]);
    assert!((got[0].distance - 0.012).abs() < 1e-5);
    let no_mask = HardestConfig {
        eps: 0.0,
        ..HardestConfig::default()
    };
    let got = hardest_negatives(&a, &p, dim, &no_mask).unwrap();
    assert_eq!(got[0].index, 1);
    check_all(&a, &p, dim, None, "eps");
    // Everything identical: no candidate survives the mask.
    let same = vec![0.25f32; 2 * dim];
    let got = hardest_negatives(&same, &same, dim, &HardestConfig::default()).unwrap();
    assert!(got
        .iter()
        .all(|g| g.index == u32::MAX && g.distance.is_infinite()));
}

#[test]
fn labels_exclude_same_label_candidates() {
    let mut rng = SplitMix64::new(9);
    let (b, dim) = (48, 12);
    let a = gaussian_like(&mut rng, b * dim, 1.0);
    let p = gaussian_like(&mut rng, b * dim, 1.0);
    let labels: Vec<u32> = (0..b).map(|_| rng.below(10) as u32).collect();
    check_all(&a, &p, dim, Some(&labels), "labeled");
    let got =
        hardest_negatives_labeled(&a, &p, dim, Some(&labels), &HardestConfig::default()).unwrap();
    for (i, g) in got.iter().enumerate() {
        assert_ne!(labels[g.index as usize], labels[i]);
    }
}

#[test]
fn thread_count_does_not_change_results() {
    let mut rng = SplitMix64::new(3);
    let (b, dim) = (200, 32);
    let a = gaussian_like(&mut rng, b * dim, 1.0);
    let p = gaussian_like(&mut rng, b * dim, 1.0);
    let cfg = HardestConfig {
        eps: 0.008,
        anchor_anchor: true,
        positive_positive: true,
    };
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| hardest_negatives(&a, &p, dim, &cfg).unwrap())
    };
    let one = run(1);
    assert_eq!(one, run(3));
    assert_eq!(one, run(8));
}

#[test]
fn bad_inputs_are_typed_errors() {
    let cfg = HardestConfig::default();
    let msg = |r: porepatch::Result<Vec<HardestNegative>>| r.unwrap_err().to_string();
    assert!(msg(hardest_negatives(&[0.0; 4], &[0.0; 4], 0, &cfg)).contains("dim"));
    assert!(msg(hardest_negatives(&[0.0; 4], &[0.0; 6], 2, &cfg)).contains("4/6"));
    assert!(msg(hardest_negatives(&[0.0; 3], &[0.0; 3], 2, &cfg)).contains("multiple"));
    assert!(msg(hardest_negatives(&[0.0; 2], &[0.0; 2], 2, &cfg)).contains("≥ 2"));
    let mut nan = vec![0.0f32; 8];
    nan[5] = f32::NAN;
    assert!(msg(hardest_negatives(&nan, &[0.0; 8], 2, &cfg)).contains("anchors[2][1]"));
    let bad_eps = HardestConfig { eps: -1.0, ..cfg };
    assert!(msg(hardest_negatives(&[0.0; 4], &[0.0; 4], 2, &bad_eps)).contains("eps"));
    let labels = [1u32];
    assert!(msg(hardest_negatives_labeled(
        &[0.0; 4],
        &[0.0; 4],
        2,
        Some(&labels),
        &cfg
    ))
    .contains("labels length"));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn proptest_matches_reference(
        b in 2usize..24,
        dim in 1usize..20,
        seed in any::<u64>(),
        coarse in any::<bool>(),
    ) {
        let mut rng = SplitMix64::new(seed);
        let mut draw = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| if coarse { rng.below(4) as f32 * 0.5 } else {
                    (rng.next_u64() >> 40) as f32 / (1u64 << 20) as f32 - 8.0
                })
                .collect()
        };
        let a = draw(b * dim);
        let p = draw(b * dim);
        for cfg in configs() {
            let got = hardest_negatives(&a, &p, dim, &cfg).unwrap();
            let want = reference(&a, &p, dim, None, &cfg);
            for (g, w) in got.iter().zip(&want) {
                prop_assert_eq!((g.index, g.side), (w.0, w.1));
                if w.2.is_finite() {
                    prop_assert!((g.distance as f64 - w.2).abs() <= 1e-5 * w.2.max(1.0));
                }
            }
        }
    }
}
