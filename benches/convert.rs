//! UBC PhotoTour export and import throughput (patches/s) on a 262,144-patch procedural version
//! (4 subjects × 16,384 points × 4 views; 1,024 sheets, 1 GiB of pixels).
//!
//! `cargo bench --bench convert`; `POREPATCH_BENCH_POINTS` sets points per subject (16384).
//! Each iteration writes or reads the whole dataset, so the sample count is criterion's minimum.

use std::time::Duration;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, SamplingMode, Throughput};
use porepatch::convert::ubc::{export_ubc, import_ubc, ExportOptions, ImportOptions};
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::{Dataset, Encoding, NoProgress, Store};

fn bench_convert(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let points = std::env::var("POREPATCH_BENCH_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(16_384);
    let spec = ProceduralSpec {
        subjects: 4,
        labels_per_subject: points,
        views: 4,
        test_every: 4,
        seed: 1,
    };
    let store = Store::create(dir.path().join("store"), Encoding::Raw).expect("store");
    write_procedural_version(&store, &spec, "v", &NoProgress).expect("procedural version");
    let ds = Dataset::open(&store, "v").expect("open");
    let patches = ds.len() as u64;
    let out = dir.path().join("ubc").join("liberty");
    let options = ExportOptions::default();
    export_ubc(&ds, &out, &options, &NoProgress).expect("first export");

    let mut group = c.benchmark_group("convert");
    // One iteration per sample, ten samples: each iteration moves the whole gigabyte.
    group.sampling_mode(SamplingMode::Flat);
    group.sample_size(10);
    group.warm_up_time(Duration::from_millis(1));
    group.measurement_time(Duration::from_secs(1));
    group.throughput(Throughput::Elements(patches));
    let again = dir.path().join("ubc2").join("liberty");
    group.bench_function(format!("export_ubc_{patches}_patches"), |b| {
        b.iter_batched(
            || {
                let _ = std::fs::remove_dir_all(&again);
            },
            |()| export_ubc(&ds, &again, &options, &NoProgress).expect("export"),
            BatchSize::PerIteration,
        )
    });
    let import_options = ImportOptions {
        created: Some("2026-01-01T00:00:00Z".into()),
        ..Default::default()
    };
    let mut k = 0usize;
    group.bench_function(format!("import_ubc_{patches}_patches"), |b| {
        b.iter_batched(
            || {
                k += 1;
                let path = dir.path().join(format!("import-{k}"));
                let _ = std::fs::remove_dir_all(dir.path().join(format!("import-{}", k - 1)));
                Store::create(path, Encoding::Raw).expect("import store")
            },
            |s| import_ubc(&out, &s, "liberty", &import_options, &NoProgress).expect("import"),
            BatchSize::PerIteration,
        )
    });
    group.finish();
}

criterion_group!(benches, bench_convert);
criterion_main!(benches);
