//! Built-in descriptor throughput, one core: `Descriptor::describe` on a batch of 4096 patches
//! (a smoothed SplitMix64 texture, fixed seed), `Throughput::Elements` = patches, so patches/s
//! per core are read off directly; `raw` (a 2×2 mean and a normalization) is the baseline the
//! gradient-histogram descriptors are compared with in the same run.
//!
//! ```text
//! cargo bench --bench describe
//! ```

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use porepatch::describe::{open, ModelOptions};
use porepatch::format::PATCH_BYTES;

/// Patches per batch.
const PATCHES: usize = 4096;

/// A deterministic texture: SplitMix64 noise, 3×3 box-blurred (so gradients are not pure
/// noise), 4096 bytes per patch.
fn patches(seed: u64) -> Vec<u8> {
    let mut state = seed;
    let mut next = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let noise: Vec<u16> = (0..PATCHES * PATCH_BYTES)
        .map(|_| (next() & 0xFF) as u16)
        .collect();
    let mut out = vec![0u8; noise.len()];
    for (p, (src, dst)) in noise
        .chunks_exact(PATCH_BYTES)
        .zip(out.chunks_exact_mut(PATCH_BYTES))
        .enumerate()
    {
        for y in 0..64usize {
            for x in 0..64usize {
                let mut sum = 0u16;
                for (dy, dx) in (0..9).map(|k| (k / 3, k % 3)) {
                    let yy = (y + dy).saturating_sub(1).min(63);
                    let xx = (x + dx).saturating_sub(1).min(63);
                    sum += src[yy * 64 + xx];
                }
                dst[y * 64 + x] = (sum / 9) as u8 ^ (p as u8 & 1);
            }
        }
    }
    out
}

fn bench_describe(c: &mut Criterion) {
    let input = patches(0xDE5C);
    let mut group = c.benchmark_group("describe");
    group.throughput(Throughput::Elements(PATCHES as u64));
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(4));
    for spec in ["raw", "sift", "rootsift", "psift"] {
        // The built-in specs always open; a failure here is a bug worth a loud panic in a bench.
        let d = open(spec, &ModelOptions::default()).expect("built-in descriptor");
        let mut out = vec![0f32; PATCHES * d.dim()];
        group.bench_function(spec, |b| {
            b.iter(|| {
                d.describe(black_box(&input), &mut out).expect("describe");
                black_box(&out);
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_describe);
criterion_main!(benches);
