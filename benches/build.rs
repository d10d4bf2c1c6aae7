//! `porepatch build` throughput on a synthetic workspace (4 subjects × 16 views), 1 vs 2 threads
//! in the same run. Per-stage times of one build at each thread count are printed to stderr.
//!
//! `cargo bench --bench build`; `POREPATCH_BENCH_DENSE` sets dense points per subject (1500).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use porepatch::build::subjects::read_subjects;
use porepatch::build::timing::Stage;
use porepatch::build::version::{build_version, BuildOptions};
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{Encoding, NoProgress, RefExpect, Store};

fn bench_build(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let ws = dir.path().join("ws");
    let dense = std::env::var("POREPATCH_BENCH_DENSE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1500);
    let synth = SynthOptions {
        subjects: 4,
        dense_points: dense,
        ..Default::default()
    };
    generate_workspace(&ws, &synth, &NoProgress).expect("synth workspace");
    let specs = read_subjects(&ws.join("subjects.toml")).expect("subject list");
    let options = BuildOptions {
        use_cache: false,
        created: Some("2026-01-01T00:00:00Z".into()),
        ..Default::default()
    };
    let mut group = c.benchmark_group("build");
    group.sample_size(10);
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        let run = |n: usize| {
            let store = Store::create(
                dir.path().join(format!("store-{threads}-{n}")),
                Encoding::Raw,
            )
            .expect("store");
            let report = pool
                .install(|| {
                    build_version(
                        &store,
                        &specs,
                        &options,
                        "main",
                        RefExpect::Any,
                        &NoProgress,
                    )
                })
                .expect("build");
            let _ = std::fs::remove_dir_all(store.root());
            report
        };
        let report = run(0);
        let stages: Vec<String> = Stage::ALL
            .iter()
            .map(|s| format!("{} {:.3}s", s.name(), report.timings.get(*s).as_secs_f64()))
            .collect();
        eprintln!(
            "{threads} thread(s): {} patches; stages (summed over threads): {}",
            report.patches,
            stages.join(", ")
        );
        group.throughput(Throughput::Elements(report.patches));
        let mut n = 1;
        group.bench_function(format!("threads_{threads}"), |b| {
            b.iter(|| {
                n += 1;
                run(n)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_build);
criterion_main!(benches);
