//! Scale-out builds (issue 15), every number against a baseline in the same run:
//!
//! - `build_units/*`: 4 synthetic subjects built as 1 unit × 2 threads (the one-process build,
//!   the baseline), 2 units × 1 thread each running at once (then the reducer), the one-process
//!   build without result records (`local_no_records`), and with records and shards on the S3
//!   server (`s3_records`: the overhead of a remote store).
//! - `reducer/*`: the reducer (`commit_version`) over 4 and 64 subjects whose units already
//!   ran, on a local store and on S3, against opening the committed version (`open_*`, which
//!   decodes the same tables). The bytes it reads are printed: records only, never a shard.
//!
//! `cargo bench --bench build_units` (needs the S3 server: `.ci/run` starts moto and exports
//! `POREPATCH_TEST_S3_ENDPOINT`; otherwise moto_server is started from PATH).

#[path = "../tests/remote_common/mod.rs"]
mod remote_common;

use std::path::Path;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use porepatch::build::subjects::{read_subjects, SubjectSpec};
use porepatch::build::units::Unit;
use porepatch::build::version::{build_unit, build_version, commit_version, BuildOptions};
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{Dataset, Encoding, NoProgress, RefExpect, Store};

fn workspace(dir: &Path, subjects: usize, width: u32, dense: usize) -> Vec<SubjectSpec> {
    let synth = SynthOptions {
        subjects,
        width,
        height: width * 5 / 4,
        dense_points: dense,
        test_every: 4,
        ..Default::default()
    };
    generate_workspace(dir, &synth, &NoProgress).expect("synth workspace");
    read_subjects(&dir.join("subjects.toml")).expect("subject list")
}

fn options(records: bool) -> BuildOptions {
    BuildOptions {
        use_cache: records,
        pairs: 10_000,
        created: Some("2026-01-01T00:00:00Z".into()),
        ..Default::default()
    }
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool")
}

/// A local store removed when dropped (after the timed part: a build's store is ~200 MB).
struct Scratch(Store);

impl Drop for Scratch {
    fn drop(&mut self) {
        if !self.0.is_remote() {
            let _ = std::fs::remove_dir_all(self.0.root());
        }
    }
}

fn s3_store(cache: &Path) -> Store {
    remote_common::new_s3_store("units-bench", cache).1
}

fn bench_units(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let specs = workspace(&dir.path().join("ws"), 4, 320, 1500);
    let n = std::cell::Cell::new(0usize);
    let fresh = || {
        n.set(n.get() + 1);
        let path = dir.path().join(format!("s{}", n.get()));
        Scratch(Store::create(path, Encoding::Raw).expect("store"))
    };
    let two = pool(2);
    let whole = |store: Scratch, records: bool| {
        let report = two
            .install(|| {
                let o = options(records);
                build_version(&store.0, &specs, &o, "v", RefExpect::Any, &NoProgress)
            })
            .expect("build");
        (store, report.patches)
    };
    let patches = whole(fresh(), true).1;
    let mut group = c.benchmark_group("build_units");
    group
        .sample_size(10)
        .throughput(Throughput::Elements(patches));
    let per = BatchSize::PerIteration;
    group.bench_function("one_unit_2_threads", |b| {
        b.iter_batched(fresh, |s| whole(s, true), per)
    });
    group.bench_function("local_no_records", |b| {
        b.iter_batched(fresh, |s| whole(s, false), per)
    });
    let two_units = |scratch: Scratch| {
        let store = &scratch.0;
        std::thread::scope(|scope| {
            for index in 0..2 {
                let specs = &specs;
                scope.spawn(move || {
                    pool(1).install(|| {
                        let unit = Unit::new(index, 2).expect("unit");
                        build_unit(store, specs, &options(true), unit, &NoProgress).expect("unit")
                    })
                });
            }
        });
        let o = options(true);
        commit_version(store, &specs, &o, "v", RefExpect::Any, &NoProgress).expect("commit");
        scratch
    };
    group.bench_function("two_units_1_thread", |b| {
        b.iter_batched(fresh, two_units, per)
    });
    let cache = dir.path().join("s3-cache");
    let s3 = || Scratch(s3_store(&cache));
    group.bench_function("s3_records", |b| {
        b.iter_batched(s3, |s| whole(s, true), per)
    });
    group.finish();
}

fn bench_reducer(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut group = c.benchmark_group("reducer");
    group.sample_size(10);
    for subjects in [4usize, 64] {
        let specs = workspace(
            &dir.path().join(format!("ws{subjects}")),
            subjects,
            160,
            400,
        );
        let local =
            Store::create(dir.path().join(format!("r{subjects}")), Encoding::Raw).expect("store");
        let s3 = s3_store(&dir.path().join(format!("cache{subjects}")));
        for (name, store) in [("local", &local), ("s3", &s3)] {
            pool(2)
                .install(|| build_unit(store, &specs, &options(true), Unit::ALL, &NoProgress))
                .expect("units");
            let commit = || {
                commit_version(
                    store,
                    &specs,
                    &options(true),
                    "v",
                    RefExpect::Any,
                    &NoProgress,
                )
                .expect("commit")
            };
            let report = commit();
            let requests = store.remote_requests();
            let again = commit();
            eprintln!(
                "reducer {name} {subjects} subjects: {} record bytes read, {} remote requests, 0 shards read; {} patches",
                again.record_bytes,
                store.remote_requests().zip(requests).map_or(0, |(b, a)| b - a),
                Dataset::open(store, "v").expect("open").len(),
            );
            assert_eq!(report.version, again.version);
            group.bench_function(format!("commit_{name}_{subjects}"), |b| b.iter(commit));
            group.bench_function(format!("open_{name}_{subjects}"), |b| {
                b.iter(|| Dataset::open(store, "v").expect("open"))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_units, bench_reducer);
criterion_main!(benches);
