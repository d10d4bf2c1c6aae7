//! The streaming pipeline against random access, in one run:
//!
//! - `stream_f32`: one epoch of 1024-patch batches, 32×32 f32 per-patch normalized:
//!   `stream` ([`StreamLoader`]: order, fetch thread, decode thread, bounded queues) against
//!   `gather` (the same batches' indices through `Dataset::gather_f32` on the caller's thread:
//!   random access with nothing in between);
//! - `stream_ram`: `stream` against `ram` (the same indices gathered from a `Vec` holding every
//!   patch: the in-memory ceiling);
//! - `stream_remote`: one epoch streamed from moto's S3 server on loopback (zstd store),
//!   `cold` (a fresh cache directory each iteration) against `warm` (a cache that holds it).
//!
//! It prints the peak resident shards, the process's peak RSS, and stream/gather from epochs
//! of each alternated (a ratio robust to a shared machine's drift). `POREPATCH_BENCH_REMOTE=0`
//! skips the S3 group.
//! `POREPATCH_BENCH_PATCHES` patches (default 65,536 = 256 MiB of pixels, 16 shards);
//! `python3 tools/bench-ratios.py` prints each pair's ratio.
//!
//! ```text
//! cargo bench --bench stream && python3 tools/bench-ratios.py
//! ```

#[path = "../tests/remote_common/mod.rs"]
mod remote_common;

use std::hint::black_box;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode, Throughput};

use porepatch::format::PATCH_BYTES;
use porepatch::load::gather::gather_f32_from;
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::store::transfer::{transfer, TransferOptions};
use porepatch::stream::{LoaderOptions, StreamLoader, StreamOptions, Topology};
use porepatch::{Dataset, Encoding, Error, NoProgress, Normalize, Result, Store};

const DEFAULT_PATCHES: usize = 65_536;
const BATCH: u32 = 1024;
const SIZE: usize = 32;

fn env_patches() -> usize {
    std::env::var("POREPATCH_BENCH_PATCHES")
        .ok()
        .and_then(|v| v.replace('_', "").parse().ok())
        .unwrap_or(DEFAULT_PATCHES)
}

fn version(dir: &Path, patches: usize) -> Store {
    let store = Store::create(dir, Encoding::Raw).expect("store");
    let (subjects, views) = (16, 8);
    let spec = ProceduralSpec {
        subjects,
        labels_per_subject: patches.div_ceil(views * subjects).max(1),
        views,
        test_every: 4,
        seed: 9,
    };
    write_procedural_version(&store, &spec, "main", &NoProgress).expect("version");
    store
}

fn options() -> StreamOptions {
    StreamOptions::seeded(1)
}

/// A rank-0 loader of `ds` with the bench's options.
fn loader(ds: &Arc<Dataset>) -> StreamLoader {
    StreamLoader::new(
        Arc::clone(ds),
        options(),
        Topology::single(BATCH),
        0,
        LoaderOptions::default(),
    )
    .expect("loader")
}

/// Epoch `epoch` through `loader` (kept across epochs, as a training loop keeps it: its
/// recycled buffers stay allocated); returns the patches delivered.
fn stream_epoch(loader: &mut StreamLoader, epoch: u64) -> usize {
    loader.set_epoch(epoch).expect("epoch");
    let mut n = 0;
    while let Some(batch) = loader.next() {
        let batch = batch.expect("batch");
        n += batch.indices.len();
        black_box(&batch.data);
        loader.recycle(batch);
    }
    n
}

/// The indices of every batch of an epoch, as the loader yields them.
fn epoch_batches(ds: &Arc<Dataset>, epoch: u64) -> Vec<Vec<u32>> {
    let mut lo = LoaderOptions::default();
    lo.decode = porepatch::stream::Decode::U8;
    let mut loader =
        StreamLoader::new(Arc::clone(ds), options(), Topology::single(BATCH), 0, lo).unwrap();
    loader.set_epoch(epoch).unwrap();
    loader.map(|b| b.unwrap().indices).collect()
}

fn ram_patch(ram: &[u8], i: u32) -> Result<&[u8; PATCH_BYTES]> {
    let at = i as usize * PATCH_BYTES;
    ram.get(at..at + PATCH_BYTES)
        .map(|s| s.try_into().expect("4096 bytes"))
        .ok_or(Error::IndexOutOfRange {
            index: u64::from(i),
            len: (ram.len() / PATCH_BYTES) as u64,
        })
}

fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn local_groups(c: &mut Criterion, ds: &Arc<Dataset>) {
    let n = ds.len();
    let batches = epoch_batches(ds, 0);
    let delivered: usize = batches.iter().map(Vec::len).sum();
    let mut ram = Vec::with_capacity(n * PATCH_BYTES);
    for s in 0..ds.num_shards() {
        ram.extend_from_slice(ds.shard_pixels(s).expect("pixels"));
    }
    let mut out = vec![0f32; BATCH as usize * SIZE * SIZE];
    for (group, baseline) in [("stream_f32", "gather"), ("stream_ram", "ram")] {
        let mut g = c.benchmark_group(group);
        g.throughput(Throughput::Elements(delivered as u64));
        g.sample_size(10);
        let mut streamed = loader(ds);
        g.bench_function("stream", |b| b.iter(|| stream_epoch(&mut streamed, 0)));
        g.bench_function(baseline, |b| {
            b.iter(|| {
                for idx in &batches {
                    let out = &mut out[..idx.len() * SIZE * SIZE];
                    if baseline == "gather" {
                        ds.gather_f32(idx, SIZE, Normalize::PerPatch, out).unwrap();
                    } else {
                        let src = |i| ram_patch(&ram, i);
                        gather_f32_from(src, idx, SIZE, Normalize::PerPatch, out).unwrap();
                    }
                    black_box(&*out);
                }
            })
        });
        g.finish();
    }
}

/// Stream and gather epochs alternated, `rounds` of each: their medians are robust to the
/// drift of a shared machine, which criterion's groups (one after the other) are not.
fn alternating(ds: &Arc<Dataset>, rounds: usize) -> (f64, f64) {
    let batches = epoch_batches(ds, 0);
    let mut out = vec![0f32; BATCH as usize * SIZE * SIZE];
    let mut streamed = loader(ds);
    let (mut stream, mut gather) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        let t = Instant::now();
        black_box(stream_epoch(&mut streamed, 0));
        stream.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        for idx in &batches {
            let out = &mut out[..idx.len() * SIZE * SIZE];
            ds.gather_f32(idx, SIZE, Normalize::PerPatch, out).unwrap();
            black_box(&*out);
        }
        gather.push(t.elapsed().as_secs_f64());
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (median(stream), median(gather))
}

fn remote_group(c: &mut Criterion, local: &Store, dir: &Path) {
    let bucket = remote_common::new_bucket("stream-bench");
    let url = format!("s3://{bucket}/pp");
    let warm_cache = dir.join("warm-cache");
    let push = Store::create_with(
        &url,
        Encoding::Zstd,
        &remote_common::s3_options(&warm_cache),
    )
    .expect("remote store");
    transfer(local, &push, &[], &TransferOptions::default(), &NoProgress).expect("push");
    let open = |cache: &Path| {
        let store = Store::open_with(&url, &remote_common::s3_options(cache)).expect("open");
        Arc::new(Dataset::open(&store, "main").expect("dataset"))
    };
    let mut warm = loader(&open(&warm_cache));
    let delivered = stream_epoch(&mut warm, 0);
    let mut g = c.benchmark_group("stream_remote");
    g.throughput(Throughput::Elements(delivered as u64));
    g.sample_size(10);
    g.sampling_mode(SamplingMode::Flat);
    let mut round = 0u64;
    g.bench_function("cold", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                round += 1;
                let cache = dir.join(format!("cold-{round}"));
                let t = Instant::now();
                black_box(stream_epoch(&mut loader(&open(&cache)), 0));
                total += t.elapsed();
                std::fs::remove_dir_all(&cache).expect("remove cold cache");
            }
            total
        })
    });
    g.bench_function("warm", |b| b.iter(|| stream_epoch(&mut warm, 0)));
    g.finish();
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let local = version(&dir.path().join("local"), env_patches());
    let ds = Arc::new(Dataset::open(&local, "main").expect("open"));
    let shard = ds
        .manifest()
        .shards
        .iter()
        .map(|s| s.raw_size)
        .max()
        .unwrap_or(0);
    let probe = loader(&ds);
    let bound = probe.resident_bound();
    let mut probe = probe;
    for b in probe.by_ref() {
        b.expect("batch");
    }
    eprintln!(
        "porepatch stream bench: {} patches in {} shards of ≤ {:.1} MiB; a loader holds ≤ {bound} shards \
         (peak seen {}), i.e. ≤ {:.1} MiB of shards mapped",
        ds.len(),
        ds.num_shards(),
        shard as f64 / (1 << 20) as f64,
        probe.stats().peak_resident(),
        (bound * shard) as f64 / (1 << 20) as f64,
    );
    local_groups(c, &ds);
    let (stream, gather) = alternating(&ds, 21);
    eprintln!(
        "alternating, 21 epochs each: median stream {:.2} ms, gather {:.2} ms: stream/gather = {:.3}",
        stream * 1e3,
        gather * 1e3,
        gather / stream
    );
    // POREPATCH_BENCH_REMOTE=0 skips the S3 group (and its upload) for local measurements.
    if std::env::var("POREPATCH_BENCH_REMOTE").as_deref() != Ok("0") {
        remote_group(c, &local, dir.path());
    }
    eprintln!(
        "peak RSS of the bench process: {:.1} MiB",
        peak_rss_kib() as f64 / 1024.0
    );
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
