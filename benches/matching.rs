//! Exhaustive descriptor matching for `porepatch features`, one core: `match_descriptors` on
//! two images of N keypoints with 128-d descriptors (the ETH recipe: nearest and second
//! nearest per row, nearest per column, ratio 0.8, mutual), `Throughput::Elements` = N² distance
//! evaluations. Baseline in the same run: the N × N squared distances alone, written to a
//! matrix, the least any exhaustive matcher computes. `POREPATCH_BENCH_KEYPOINTS` sets N
//! (default 2000; 256 when run as a test).
//!
//! ```text
//! cargo bench --bench matching
//! ```

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use porepatch::dmce::{match_descriptors, MatchOptions};
use porepatch::rng::SplitMix64;

const DIM: usize = 128;

fn keypoints() -> usize {
    let test_mode = !std::env::args().any(|a| a == "--bench");
    std::env::var("POREPATCH_BENCH_KEYPOINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if test_mode { 256 } else { 2000 })
}

/// Unit-norm random descriptors; `b` is `a` perturbed (so half the rows have a true match)
/// followed by random rows.
fn descriptors(n: usize) -> (Vec<f32>, Vec<f32>) {
    let mut rng = SplitMix64::new(0x3A7C);
    let mut unit = |v: &mut Vec<f32>| {
        let row: Vec<f32> = (0..DIM)
            .map(|_| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32 - 0.5)
            .collect();
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.extend(row.iter().map(|x| x / norm));
    };
    let mut a = Vec::with_capacity(n * DIM);
    let mut noise = Vec::with_capacity(n * DIM);
    for _ in 0..n {
        unit(&mut a);
        unit(&mut noise);
    }
    let b: Vec<f32> = a[..n / 2 * DIM]
        .iter()
        .zip(&noise)
        .map(|(x, e)| x + 0.1 * e)
        .chain(noise[n / 2 * DIM..].iter().copied())
        .collect();
    (a, b)
}

fn distance_matrix(a: &[f32], b: &[f32], out: &mut [f32]) {
    for (x, row) in a.chunks_exact(DIM).zip(out.chunks_exact_mut(b.len() / DIM)) {
        for (y, o) in b.chunks_exact(DIM).zip(row.iter_mut()) {
            *o = x.iter().zip(y).map(|(p, q)| (p - q) * (p - q)).sum();
        }
    }
}

fn bench_matching(c: &mut Criterion) {
    let n = keypoints();
    let (a, b) = descriptors(n);
    let options = MatchOptions::default();
    let found = match_descriptors(&a, &b, DIM, &options).unwrap().len();
    assert!(
        found >= n / 4,
        "the perturbed half should match: {found} of {n}"
    );
    let mut group = c.benchmark_group("matching");
    group.throughput(Throughput::Elements((n * n) as u64));
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(5));
    let mut matrix = vec![0f32; n * n];
    group.bench_function(format!("distances_only/{n}"), |bench| {
        bench.iter(|| distance_matrix(black_box(&a), black_box(&b), &mut matrix))
    });
    group.bench_function(format!("match_descriptors/{n}"), |bench| {
        bench.iter(|| match_descriptors(black_box(&a), black_box(&b), DIM, &options).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench_matching);
criterion_main!(benches);
