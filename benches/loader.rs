//! Loader throughput: memory-mapped [`Dataset`] against an in-RAM baseline, in the same run.
//!
//! Setup (untimed): a raw store in a temp dir holding one generated version of
//! `POREPATCH_BENCH_PATCHES` patches (default 262,144 = 1 GiB of pixels: 16 subjects × 2048
//! labels × 8 views, pixels from a SplitMix64 stream), a sequential pass to warm the page cache,
//! and a `Vec<u8>` holding every patch in dataset order (the baseline).
//!
//! Every group has two functions on the same inputs, `mmap` (the dataset) and `ram` (the
//! `Vec<u8>`), with `Throughput::Elements` = patches per iteration, so patches/s and the
//! mmap/ram ratio are read off one run (`python3 tools/bench-ratios.py`):
//!
//! - `single`: 1024 random `patch(i)` look-ups, one byte of each folded into a checksum;
//! - `gather_u8`: a random batch of 1024 gathered into a contiguous `u8` buffer
//!   (`Dataset::gather` vs `gather_from` over the `Vec`: the same parallel code);
//! - `gather_f32_32`: the same batch to 32×32 f32, per-patch normalized;
//! - `sequential`: every patch in order (each shard's pixels vs the whole `Vec`), one byte per
//!   64-byte cache line summed;
//! - `open`: `Dataset::open` (`open`) against reading and hashing the objects it reads (`read`),
//!   per label.
//!
//! Random batches come from a precomputed pool (fixed seed), a different one each iteration.
//!
//! ```text
//! cargo bench --bench loader
//! POREPATCH_BENCH_PATCHES=16384 cargo bench --bench loader   # quick run
//! python3 tools/bench-ratios.py
//! ```

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode, Throughput};

use porepatch::format::{ObjectKind, TableKind, PATCH_BYTES, PATCH_SIZE};
use porepatch::load::gather::{gather_f32_from, gather_from, patch_to_f32, patch_to_f32_reference};
use porepatch::procedural::{procedural_provenance, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::store::{MAX_MANIFEST_BYTES, MAX_TABLE_BYTES};
use porepatch::writer::{PatchInput, PointInput};
use porepatch::{
    CommitOptions, Dataset, Encoding, Error, NoProgress, Normalize, PairSource, RefExpect, Result,
    Store, SubjectInput, VersionWriter,
};

/// Default version size: 262,144 patches = 1 GiB of pixels.
const DEFAULT_PATCHES: usize = 262_144;
/// Patches per random batch (and per `single` iteration).
const BATCH: usize = 1024;
/// Random batches precomputed; iteration `k` uses batch `k % POOL`.
const POOL: usize = 256;
const VIEWS: usize = 8;
const MAX_SUBJECTS: usize = 16;
const SEED: u64 = 0x5EED_B0A7_0F00_D1E5;
const REF: &str = "bench";

/// The version shape for about `patches` patches: up to 16 subjects × labels × 8 views.
fn shape(patches: usize) -> (usize, usize) {
    let labels = patches.div_ceil(VIEWS).max(1);
    let subjects = labels.clamp(1, MAX_SUBJECTS);
    (subjects, labels.div_ceil(subjects))
}

/// One subject: `labels` points of `VIEWS` patches each, pixels from a SplitMix64 stream.
fn subject(index: usize, labels: usize) -> SubjectInput {
    let mut rng = SplitMix64::new(SEED ^ (index as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let n = labels * VIEWS;
    let mut pixels = vec![0u8; n * PATCH_BYTES];
    for chunk in pixels.chunks_exact_mut(8) {
        chunk.copy_from_slice(&rng.next_u64().to_le_bytes());
    }
    let points = (0..labels)
        .map(|l| PointInput {
            point_id: 1000 + 7 * l as u64,
            xyz: [(l % 97) as f64 * 1e-3, (l / 97) as f64 * 1e-3, 0.9],
            normal: [0.0, 0.0, -1.0],
            rgb: [180, 140, 120],
            anchor_dist_px: (l % 500) as f32 / 100.0,
        })
        .collect();
    let patches = (0..n)
        .map(|p| PatchInput {
            point_id: 1000 + 7 * (p / VIEWS) as u64,
            image_id: (p % VIEWS) as u32 + 1,
            x: 200.0 + (p % 1800) as f32,
            y: 300.0 + (p % 2600) as f32,
        })
        .collect();
    SubjectInput {
        id: format!("s{index:03}"),
        split: None,
        cameras: Vec::new(),
        points,
        patches,
        pixels,
    }
}

/// Writes the bench version into a fresh raw store under `dir`.
fn write_version(dir: &std::path::Path, patches: usize) -> Result<Store> {
    let store = Store::create(dir, Encoding::Raw)?;
    let (subjects, labels) = shape(patches);
    let mut writer = VersionWriter::new(&store)?;
    for s in 0..subjects {
        writer.add_subject(subject(s, labels))?;
    }
    let spec = ProceduralSpec {
        subjects,
        labels_per_subject: labels,
        views: VIEWS,
        test_every: 0,
        seed: SEED,
    };
    let id = writer.commit(
        CommitOptions {
            dataset: "PorePatch-bench".into(),
            label: "bench".into(),
            parents: Vec::new(),
            provenance: procedural_provenance(&spec),
            pairs: PairSource::None,
            created: Some("2025-01-01T00:00:00Z".into()),
        },
        &NoProgress,
    )?;
    store.set_ref(REF, &id, RefExpect::Any)?;
    Ok(store)
}

/// One byte per 64-byte cache line, summed: touches every line of `bytes` once.
#[inline]
fn scan(bytes: &[u8]) -> u64 {
    bytes.chunks_exact(64).map(|line| u64::from(line[0])).sum()
}

/// Patch `i` of the in-RAM baseline, checked like `Dataset::patch`.
#[inline]
fn ram_patch(ram: &[u8], i: u32) -> Result<&[u8; PATCH_BYTES]> {
    let start = i as usize * PATCH_BYTES;
    ram.get(start..start + PATCH_BYTES)
        .map(|s| s.try_into().expect("slice of PATCH_BYTES"))
        .ok_or(Error::IndexOutOfRange {
            index: u64::from(i),
            len: (ram.len() / PATCH_BYTES) as u64,
        })
}

/// Cycles through the precomputed batches, one per call.
struct Batches {
    pool: Vec<Vec<u32>>,
    next: usize,
}

impl Batches {
    fn new(len: usize) -> Self {
        let mut rng = SplitMix64::new(SEED);
        let pool = (0..POOL)
            .map(|_| (0..BATCH).map(|_| rng.below(len as u64) as u32).collect())
            .collect();
        Batches { pool, next: 0 }
    }

    #[inline]
    fn next(&mut self) -> &[u32] {
        let b = &self.pool[self.next % POOL];
        self.next += 1;
        b
    }
}

fn env_patches() -> usize {
    match std::env::var("POREPATCH_BENCH_PATCHES") {
        Ok(v) => v
            .trim()
            .replace('_', "")
            .parse()
            .unwrap_or_else(|_| panic!("POREPATCH_BENCH_PATCHES={v:?} is not a number")),
        Err(_) => DEFAULT_PATCHES,
    }
}

fn loader(c: &mut Criterion) {
    let want = env_patches();
    let t0 = Instant::now();
    let dir = tempfile::Builder::new()
        .prefix("porepatch-bench-")
        .tempdir()
        .expect("temp dir");
    let store = write_version(dir.path(), want).expect("write bench version");
    let t_write = t0.elapsed();
    let ds = Dataset::open(&store, REF).expect("open bench version");
    let n = ds.len();

    // Warm the page cache (and this process's page tables) with one sequential pass, then copy
    // every patch, in dataset order, into the baseline.
    let t1 = Instant::now();
    let mut warm = 0u64;
    for s in 0..ds.num_shards() {
        warm = warm.wrapping_add(scan(ds.shard_pixels(s).expect("shard pixels")));
    }
    black_box(warm);
    let mut ram = Vec::with_capacity(n * PATCH_BYTES);
    for s in 0..ds.num_shards() {
        ram.extend_from_slice(ds.shard_pixels(s).expect("shard pixels"));
    }
    assert_eq!(ram.len(), n * PATCH_BYTES, "baseline holds every patch");
    let ram = ram; // read-only from here
    let mut check = SplitMix64::new(!SEED);
    for _ in 0..256.min(n) {
        let i = check.below(n as u64) as u32;
        assert_eq!(
            ds.patch(i as usize).expect("patch"),
            ram_patch(&ram, i).expect("ram patch"),
            "baseline differs from the dataset at patch {i}"
        );
    }
    eprintln!(
        "porepatch loader bench: {n} patches ({:.1} MiB of pixels) in {} shards; written in {:.1?}, \
         warmed + baseline copied in {:.1?}; {} rayon threads",
        (n * PATCH_BYTES) as f64 / (1 << 20) as f64,
        ds.num_shards(),
        t_write,
        t1.elapsed(),
        rayon::current_num_threads(),
    );

    // single: random look-ups, one byte of each folded.
    {
        let mut g = c.benchmark_group("single");
        g.throughput(Throughput::Elements(BATCH as u64));
        let mut batches = Batches::new(n);
        g.bench_function("mmap", |b| {
            b.iter(|| {
                let mut acc = 0u64;
                for &i in batches.next() {
                    let p = black_box(ds.patch(i as usize).expect("patch"));
                    acc = acc.wrapping_add(u64::from(p[i as usize % PATCH_BYTES]));
                }
                acc
            })
        });
        let mut batches = Batches::new(n);
        g.bench_function("ram", |b| {
            b.iter(|| {
                let mut acc = 0u64;
                for &i in batches.next() {
                    let p = black_box(ram_patch(&ram, i).expect("patch"));
                    acc = acc.wrapping_add(u64::from(p[i as usize % PATCH_BYTES]));
                }
                acc
            })
        });
        g.finish();
    }

    // gather_u8: random batch -> contiguous u8, the same parallel gather over either source.
    {
        let mut g = c.benchmark_group("gather_u8");
        g.throughput(Throughput::Elements(BATCH as u64));
        let mut out = vec![0u8; BATCH * PATCH_BYTES];
        let mut batches = Batches::new(n);
        g.bench_function("mmap", |b| {
            b.iter(|| {
                ds.gather(batches.next(), &mut out).expect("gather");
                black_box(&mut out);
            })
        });
        let mut batches = Batches::new(n);
        g.bench_function("ram", |b| {
            b.iter(|| {
                gather_from(|i| ram_patch(&ram, i), batches.next(), &mut out).expect("gather");
                black_box(&mut out);
            })
        });
        g.finish();
    }

    // gather_f32_32: random batch -> 32×32 f32, per-patch normalized.
    {
        let size = PATCH_SIZE / 2;
        let mut g = c.benchmark_group("gather_f32_32");
        g.throughput(Throughput::Elements(BATCH as u64));
        let mut out = vec![0f32; BATCH * size * size];
        let mut batches = Batches::new(n);
        g.bench_function("mmap", |b| {
            b.iter(|| {
                ds.gather_f32(batches.next(), size, Normalize::PerPatch, &mut out)
                    .expect("gather_f32");
                black_box(&mut out);
            })
        });
        let mut batches = Batches::new(n);
        g.bench_function("ram", |b| {
            b.iter(|| {
                gather_f32_from(
                    |i| ram_patch(&ram, i),
                    batches.next(),
                    size,
                    Normalize::PerPatch,
                    &mut out,
                )
                .expect("gather_f32");
                black_box(&mut out);
            })
        });
        g.finish();
    }

    // to_f32_32: the per-patch conversion alone on one thread (random patches from RAM), the
    // fast path against the documented formula written out (its baseline).
    {
        let size = PATCH_SIZE / 2;
        let mut g = c.benchmark_group("to_f32_32");
        g.throughput(Throughput::Elements(BATCH as u64));
        let mut out = vec![0f32; size * size];
        let convert = |f: fn(&[u8; PATCH_BYTES], usize, Normalize, &mut [f32]),
                       batch: &[u32],
                       out: &mut [f32]| {
            for &i in batch {
                f(
                    ram_patch(&ram, i).expect("ram patch"),
                    size,
                    Normalize::PerPatch,
                    out,
                );
                black_box(&mut *out);
            }
        };
        let mut batches = Batches::new(n);
        g.bench_function("fast", |b| {
            b.iter(|| convert(patch_to_f32, batches.next(), &mut out))
        });
        let mut batches = Batches::new(n);
        g.bench_function("reference", |b| {
            b.iter(|| convert(patch_to_f32_reference, batches.next(), &mut out))
        });
        g.finish();
    }

    // sequential: every patch in order, one byte per cache line.
    {
        let mut g = c.benchmark_group("sequential");
        g.throughput(Throughput::Elements(n as u64));
        // One iteration is a whole pass (about 0.1 s at 1 GiB): flat sampling, 10 samples.
        g.sample_size(10);
        g.sampling_mode(SamplingMode::Flat);
        g.bench_function("mmap", |b| {
            b.iter(|| {
                let mut acc = 0u64;
                for s in 0..ds.num_shards() {
                    acc = acc.wrapping_add(scan(ds.shard_pixels(s).expect("shard pixels")));
                }
                acc
            })
        });
        g.bench_function("ram", |b| b.iter(|| scan(black_box(&ram))));
        g.finish();
    }

    open_group(c, &store, &ds);

    drop(ds);
    drop(store);
    if let Err(e) = dir.close() {
        eprintln!("porepatch loader bench: could not remove the temp store: {e}");
    }
}

/// `open`: [`Dataset::open`] (the manifest and the subjects and points tables read, hash-checked,
/// decoded, checked canonical and cross-checked) against `read`, the part no reader can skip:
/// resolving the ref and reading the same objects hash-verified. Elements = labels.
fn open_group(c: &mut Criterion, store: &Store, ds: &Dataset) {
    let manifest = ds.manifest();
    let tables = [TableKind::Subjects, TableKind::Points]
        .map(|kind| manifest.tables.get(kind).expect("a required table").clone());
    let mut g = c.benchmark_group("open");
    g.throughput(Throughput::Elements(ds.num_labels() as u64));
    g.bench_function("open", |b| {
        b.iter(|| Dataset::open(store, REF).expect("open").len())
    });
    g.bench_function("read", |b| {
        b.iter(|| {
            let id = store.resolve(REF).expect("resolve");
            let manifest = store
                .get(&id, ObjectKind::Manifest, None, MAX_MANIFEST_BYTES)
                .expect("manifest bytes");
            let mut total = manifest.len();
            for t in &tables {
                let bytes = store
                    .get(&t.id, t.kind, Some(t.raw_size), MAX_TABLE_BYTES)
                    .expect("table bytes");
                total += bytes.len();
            }
            total
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    targets = loader
}
criterion_main!(benches);
