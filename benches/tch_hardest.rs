//! In-batch hardest negatives, B = 1024 anchor/positive pairs of D = 128 L2-normalized
//! descriptors, HardNet semantics (row and column, diagonal and distances < 0.008 excluded), on
//! the CPU, all in the same run and on the same inputs:
//!
//! - `porepatch_cpu`: `porepatch::sample::hardest_negatives` (f32 tiles + f64 certification,
//!   rayon; bit-exact against the f64 definition);
//! - `torch_cdist_min`: what PyTorch training code does: `torch.cdist(a, p)` (f32, matrix-
//!   multiply path for B > 25), the mask, `min` over rows and over columns, via `tch`;
//! - `tensor_exact_f64`: `porepatch::tensor::hardest_negatives_tensor`, the tensor version with
//!   the CPU function's exact semantics (f64, non-matmul `cdist`, one argmin).
//!
//! `Throughput::Elements` = B anchors per iteration, so anchors/s and the ratios are read off one
//! run. Threads: rayon's pool for the first, libtorch's intra-op pool for the others (both
//! default to the machine's cores).
//!
//! ```text
//! source tools/setup-torch.sh
//! cargo bench --features tch --bench tch_hardest
//! RAYON_NUM_THREADS=1 OMP_NUM_THREADS=1 cargo bench --features tch --bench tch_hardest
//! ```
//!
//! The single-thread run compares the kernels themselves; on a busy machine libtorch's OpenMP
//! pool (which spins while waiting) varies far more from run to run than rayon.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use porepatch::rng::SplitMix64;
use porepatch::sample::{hardest_negatives, HardestConfig};
use porepatch::tensor::hardest_negatives_tensor;
use tch::{Device, Kind, Tensor};

const B: usize = 1024;
const D: usize = 128;

/// B × D rows, each a random direction (uniform components, L2-normalized), like descriptors.
fn descriptors(rng: &mut SplitMix64) -> Vec<f32> {
    let mut v: Vec<f32> = (0..B * D)
        .map(|_| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32 - 0.5)
        .collect();
    for row in v.chunks_mut(D) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= n);
    }
    v
}

/// HardNet's selection as PyTorch code writes it: cdist, +∞ on the diagonal and below eps,
/// min over the row and the column. Returns (distances, indices, from-column flags).
fn torch_cdist_min(a: &Tensor, p: &Tensor, eps: f64) -> (Tensor, Tensor, Tensor) {
    tch::no_grad(|| {
        let d = Tensor::cdist(a, p, 2.0, None::<i64>);
        let eye = Tensor::eye(B as i64, (Kind::Bool, Device::Cpu));
        let d = d.masked_fill(&eye.logical_or(&d.lt(eps)), f64::INFINITY);
        let (row, row_j) = d.min_dim(1, false);
        let (col, col_j) = d.min_dim(0, false);
        let use_col = col.lt_tensor(&row);
        (
            row.minimum(&col),
            row_j.where_self(&use_col.logical_not(), &col_j),
            use_col,
        )
    })
}

fn hardest(c: &mut Criterion) {
    let mut rng = SplitMix64::new(2024);
    let a = descriptors(&mut rng);
    let p = descriptors(&mut rng);
    let config = HardestConfig::default();
    let ta = Tensor::from_slice(&a).reshape([B as i64, D as i64]);
    let tp = Tensor::from_slice(&p).reshape([B as i64, D as i64]);

    // The three agree on these inputs (checked once, untimed).
    let cpu = hardest_negatives(&a, &p, D, &config).expect("valid bench inputs");
    let exact = hardest_negatives_tensor(&ta, &tp, &config)
        .and_then(|t| t.to_negatives())
        .expect("valid bench inputs");
    let (_, torch_j, _) = torch_cdist_min(&ta, &tp, f64::from(config.eps));
    let torch_j = Vec::<i64>::try_from(&torch_j).expect("i64 indices");
    let same_exact = cpu
        .iter()
        .zip(&exact)
        .filter(|(x, y)| x.index == y.index)
        .count();
    let same_torch = cpu
        .iter()
        .zip(&torch_j)
        .filter(|(x, &j)| i64::from(x.index) == j)
        .count();
    eprintln!(
        "tch_hardest: same index as porepatch_cpu: tensor_exact_f64 {same_exact}/{B}, \
         torch_cdist_min {same_torch}/{B}; libtorch threads {}, rayon threads {}",
        tch::get_num_threads(),
        rayon::current_num_threads()
    );

    let mut g = c.benchmark_group("hardest_b1024_d128");
    g.throughput(Throughput::Elements(B as u64));
    g.bench_function("porepatch_cpu", |b| {
        b.iter(|| hardest_negatives(black_box(&a), black_box(&p), D, &config))
    });
    g.bench_function("torch_cdist_min", |b| {
        b.iter(|| torch_cdist_min(black_box(&ta), black_box(&tp), f64::from(config.eps)))
    });
    g.bench_function("tensor_exact_f64", |b| {
        b.iter(|| hardest_negatives_tensor(black_box(&ta), black_box(&tp), &config))
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    targets = hardest
}
criterion_main!(benches);
