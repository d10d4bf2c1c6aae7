//! FPR95 on 10 M pairs: the evaluator's linear-time selection against full-sort baselines, in
//! the same run.
//!
//! Setup (untimed): `POREPATCH_BENCH_PAIRS` pairs (default 10,000,000), half matching, distances
//! from a SplitMix64 stream (positives uniform in [0, 1), negatives in [0.5, 1.5)), so FPR95 is
//! about 0.45 and the threshold sits inside the overlap.
//!
//! Group `fpr95`, `Throughput::Elements` = pairs per iteration:
//!
//! - `select_exact`, `select_hardnet`: [`fpr_at_recall`] (select_nth_unstable on the positives,
//!   one counting pass over the negatives);
//! - `sort_stable_argsort`: DagnyT/hardnet's algorithm — a stable argsort of every distance,
//!   cumulative positives, negatives before the cut (single thread, as numpy does it);
//! - `sort_packed_parallel`: the strongest sort baseline — (distance key, label) packed into one
//!   u64, rayon `par_sort_unstable`, then the same scan.
//!
//! ```text
//! cargo bench --bench eval
//! POREPATCH_BENCH_PAIRS=1000000 cargo bench --bench eval   # quick run
//! ```

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode, Throughput};
use rayon::prelude::*;

use porepatch::eval::{fpr_at_recall, Compat};
use porepatch::rng::SplitMix64;

fn pairs() -> (Vec<f32>, Vec<bool>) {
    let n: usize = std::env::var("POREPATCH_BENCH_PAIRS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000_000);
    let mut rng = SplitMix64::new(2024);
    (0..n)
        .map(|i| {
            let m = i % 2 == 0;
            let u = (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
            (if m { u } else { u + 0.5 }, m)
        })
        .unzip()
}

/// The order key of a distance (as the library's): sorts like the number, −0 = +0.
fn key(d: f32) -> u32 {
    let bits = (d + 0.0).to_bits();
    if bits & 0x8000_0000 != 0 {
        !bits
    } else {
        bits | 0x8000_0000
    }
}

/// HardNet's ErrorRateAt95Recall with a stable argsort.
fn stable_argsort(d: &[f32], m: &[bool]) -> f64 {
    let mut order: Vec<u32> = (0..d.len() as u32).collect();
    order.sort_by(|&a, &b| d[a as usize].total_cmp(&d[b as usize]));
    scan(order.iter().map(|&i| m[i as usize]), m)
}

/// Packed (key, label) u64, parallel unstable sort (equal values are identical).
fn packed_parallel(d: &[f32], m: &[bool]) -> f64 {
    let mut packed: Vec<u64> = d
        .par_iter()
        .zip(m.par_iter())
        .map(|(&d, &m)| (u64::from(key(d)) << 1) | u64::from(!m))
        .collect();
    packed.par_sort_unstable();
    scan(packed.iter().map(|&p| p & 1 == 0), m)
}

/// Negatives before the first position where cumulative positives reach 0.95·P, over N.
fn scan(sorted_labels: impl Iterator<Item = bool>, m: &[bool]) -> f64 {
    let p = m.iter().filter(|&&x| x).count();
    let target = 0.95 * p as f64;
    let (mut pos, mut neg) = (0usize, 0usize);
    for l in sorted_labels {
        if l {
            pos += 1;
            if pos as f64 >= target {
                break;
            }
        } else {
            neg += 1;
        }
    }
    neg as f64 / (m.len() - p) as f64
}

fn bench(c: &mut Criterion) {
    let (d, m) = pairs();
    // Same algorithm, same answer; `packed_parallel` puts positives before tied negatives, so
    // it counts only negatives strictly below the threshold.
    let exact = fpr_at_recall(&d, &m, 0.95, Compat::Exact).expect("valid input");
    let hard = fpr_at_recall(&d, &m, 0.95, Compat::HardNet).expect("valid input");
    assert_eq!(hard, stable_argsort(&d, &m));
    let packed = packed_parallel(&d, &m);
    assert!(packed <= hard && hard <= exact, "{packed} {hard} {exact}");
    eprintln!(
        "{} pairs: FPR95 exact {exact:.6}, hardnet {hard:.6}",
        d.len()
    );
    let mut g = c.benchmark_group("fpr95");
    g.throughput(Throughput::Elements(d.len() as u64))
        .sampling_mode(SamplingMode::Flat)
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(8));
    g.bench_function("select_exact", |b| {
        b.iter(|| fpr_at_recall(black_box(&d), black_box(&m), 0.95, Compat::Exact))
    });
    g.bench_function("select_hardnet", |b| {
        b.iter(|| fpr_at_recall(black_box(&d), black_box(&m), 0.95, Compat::HardNet))
    });
    g.bench_function("sort_stable_argsort", |b| {
        b.iter(|| stable_argsort(black_box(&d), black_box(&m)))
    });
    g.bench_function("sort_packed_parallel", |b| {
        b.iter(|| packed_parallel(black_box(&d), black_box(&m)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
