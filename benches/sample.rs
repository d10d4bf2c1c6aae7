//! Sampler and in-batch hardest-negative throughput.
//!
//! Setup (untimed): a raw store in a temp dir holding a procedural version of about 65k
//! patches (8 subjects × 1366 labels × 6 views), and random descriptors (B = 1024, D = 128,
//! L2-normalized; positives = anchors + noise, re-normalized, as in training).
//!
//! Groups (`Throughput::Elements` = batches per iteration, so `thrpt` reads batches/s):
//!
//! - `sampler`: one batch of 512 labels × 2 patches (1024 patches) per iteration, steps
//!   cycling through epoch 0: `hynet_indices` / `hardnet_indices` (the sampler alone),
//!   `hynet_gather_f32_32` / `hardnet_gather_f32_32` (plus `gather_f32` to 32×32 f32,
//!   per-patch normalized, from the mmap loader) and `gather_only` (the same gather of a fixed
//!   batch: the loader's share).
//! - `hardest_b1024_d128` (HardNet: anchor × positive) and `hardest_hynet_b1024_d128` (plus
//!   anchor–anchor and positive–positive): `blocked` (`hardest_negatives`, rayon, certified) vs
//!   `naive` (`hardest_negatives_naive`, the O(B²·D) f64 reference) in the same run; the setup
//!   asserts they agree.
//!
//! ```text
//! cargo bench --bench sample
//! ```

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::sample::{
    hardest_negatives_labeled, hardest_negatives_naive, HardestConfig, PointBatchSampler,
    SamplerConfig, SamplerMode,
};
use porepatch::{Dataset, Encoding, NoProgress, Normalize, Store};

const B: usize = 1024;
const D: usize = 128;

fn sampler(c: &mut Criterion) {
    let dir = tempfile::Builder::new()
        .prefix("porepatch-sample-bench-")
        .tempdir()
        .expect("temp dir");
    let store = Store::create(dir.path().join("store"), Encoding::Raw).expect("store");
    let spec = ProceduralSpec {
        subjects: 8,
        labels_per_subject: 1366,
        views: 6,
        test_every: 0,
        seed: 5,
    };
    let t0 = Instant::now();
    write_procedural_version(&store, &spec, "bench", &NoProgress).expect("procedural version");
    let ds = Dataset::open(&store, "bench").expect("open");
    let train = ds.train();
    let t1 = Instant::now();
    let config = |mode| SamplerConfig {
        mode,
        seed: 1,
        ..SamplerConfig::default()
    };
    let hynet = PointBatchSampler::new(&train, config(SamplerMode::HyNet)).expect("sampler");
    let hardnet = PointBatchSampler::new(&train, config(SamplerMode::HardNet)).expect("sampler");
    eprintln!(
        "porepatch sample bench: {} patches, {} labels; written in {:.1?}, samplers indexed in {:.1?}; \
         {} HyNet / {} HardNet batches per epoch; {} rayon threads",
        ds.len(),
        ds.num_labels(),
        t1 - t0,
        t1.elapsed(),
        hynet.batches_per_epoch(),
        hardnet.batches_per_epoch(),
        rayon::current_num_threads(),
    );
    // Warm the page cache.
    let mut all = vec![0u8; 4096];
    for i in 0..ds.len() {
        ds.gather(&[i as u32], &mut all).expect("warm");
    }
    let mut out = vec![0f32; B * 32 * 32];
    let mut g = c.benchmark_group("sampler");
    g.throughput(Throughput::Elements(1));
    for (name, s) in [("hynet", &hynet), ("hardnet", &hardnet)] {
        let mut step = 0usize;
        g.bench_function(format!("{name}_indices"), |b| {
            b.iter(|| {
                step = (step + 1) % s.batches_per_epoch();
                black_box(s.batch(0, step).expect("batch"))
            })
        });
        let mut step = 0usize;
        g.bench_function(format!("{name}_gather_f32_32"), |b| {
            b.iter(|| {
                step = (step + 1) % s.batches_per_epoch();
                let batch = s.batch(0, step).expect("batch");
                ds.gather_f32(&batch.indices, 32, Normalize::PerPatch, &mut out)
                    .expect("gather");
                black_box(out[0])
            })
        });
    }
    let fixed = hynet.batch(0, 0).expect("batch").indices;
    g.bench_function("gather_only", |b| {
        b.iter(|| {
            ds.gather_f32(&fixed, 32, Normalize::PerPatch, &mut out)
                .expect("gather");
            black_box(out[0])
        })
    });
    g.finish();
}

fn normalized(rng: &mut SplitMix64, base: Option<&[f32]>, noise: f32) -> Vec<f32> {
    let mut v: Vec<f32> = (0..B * D)
        .map(|k| {
            let u: f32 = (0..4)
                .map(|_| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32)
                .sum::<f32>()
                - 2.0;
            base.map_or(u, |b| b[k] + noise * u)
        })
        .collect();
    for row in v.chunks_exact_mut(D) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|x| *x /= n);
    }
    v
}

fn hardest(c: &mut Criterion) {
    let mut rng = SplitMix64::new(42);
    let anchors = normalized(&mut rng, None, 0.0);
    let positives = normalized(&mut rng, Some(&anchors), 0.5);
    for (group, config) in [
        ("hardest_b1024_d128", HardestConfig::default()),
        (
            "hardest_hynet_b1024_d128",
            HardestConfig {
                anchor_anchor: true,
                positive_positive: true,
                ..HardestConfig::default()
            },
        ),
    ] {
        let fast = hardest_negatives_labeled(&anchors, &positives, D, None, &config).expect("fast");
        let naive = hardest_negatives_naive(&anchors, &positives, D, None, &config).expect("naive");
        assert_eq!(fast, naive, "blocked and naive agree");
        let mut g = c.benchmark_group(group);
        g.throughput(Throughput::Elements(1));
        g.sample_size(10);
        g.measurement_time(Duration::from_secs(8));
        g.bench_function("blocked", |b| {
            b.iter(|| {
                hardest_negatives_labeled(&anchors, &positives, D, None, &config).expect("fast")
            })
        });
        g.bench_function("naive", |b| {
            b.iter(|| {
                hardest_negatives_naive(&anchors, &positives, D, None, &config).expect("naive")
            })
        });
        g.finish();
    }
}

criterion_group!(benches, sampler, hardest);
criterion_main!(benches);
