//! Remote stores against moto's S3 server on loopback, each beside a baseline in the same run:
//!
//! - `push`: `porepatch` (a transfer into a fresh prefix: existence checks, zstd encoding,
//!   hashing, upload, size check, then the ref) against `object_store` (the same stored object
//!   bytes `put` to a fresh prefix with the same parallelism, nothing checked);
//! - `pull`: `porepatch` (a clone into a fresh directory: download, decode, hash, write, fsync,
//!   re-hash) against `object_store` (every object `get` and written to a file as stored);
//! - `second_push`: `porepatch` pushing the unchanged version again (must send 0 bytes);
//! - `first_epoch`: random batches covering the whole version, `remote` (through a fresh, cold
//!   cache each iteration) against `local` (the warm local store).
//!
//! Throughput is raw bytes (`push`, `pull`) or patches (`first_epoch`); `python3
//! tools/bench-ratios.py` prints each pair's ratio. The version has `POREPATCH_BENCH_PATCHES`
//! patches (default 8,192 = 32 MiB of pixels). The server is `POREPATCH_TEST_S3_ENDPOINT`, else a
//! `moto_server` this bench starts.
//!
//! ```text
//! cargo bench --bench remote && python3 tools/bench-ratios.py
//! ```

#[path = "../tests/remote_common/mod.rs"]
mod remote_common;

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode, Throughput};
use futures::StreamExt;
use object_store::aws::AmazonS3Builder;
use object_store::path::Path as Key;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};

use porepatch::format::PATCH_BYTES;
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::store::transfer::{clone_store, transfer, TransferOptions};
use porepatch::{Dataset, Encoding, NoProgress, Store, StoreOptions};

const DEFAULT_PATCHES: usize = 8192;
const BATCH: usize = 1024;
const JOBS: usize = 8;

struct Setup {
    _dir: tempfile::TempDir,
    dir: PathBuf,
    local: Store,
    /// The same version in a local zstd store: the exact bytes an S3 store holds.
    stored: Vec<(String, Vec<u8>)>,
    raw_bytes: u64,
    patches: usize,
    bucket: String,
    plain: Arc<dyn ObjectStore>,
    rt: tokio::runtime::Runtime,
    prefixes: AtomicU64,
}

fn setup() -> Setup {
    let patches = std::env::var("POREPATCH_BENCH_PATCHES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(DEFAULT_PATCHES);
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().to_path_buf();
    let local = Store::create(path.join("local"), Encoding::Raw).expect("store");
    let views = 8;
    let subjects = 4;
    let spec = ProceduralSpec {
        subjects,
        labels_per_subject: patches.div_ceil(views * subjects).max(1),
        views,
        test_every: 4,
        seed: 3,
    };
    write_procedural_version(&local, &spec, "main", &NoProgress).expect("version");
    let zstd = Store::create(path.join("zstd"), Encoding::Zstd).expect("zstd store");
    transfer(&local, &zstd, &[], &TransferOptions::default(), &NoProgress).expect("encode");
    let mut stored = Vec::new();
    let objects = path.join("zstd").join("objects");
    for a in std::fs::read_dir(&objects).unwrap() {
        let a = a.unwrap();
        for b in std::fs::read_dir(a.path()).unwrap() {
            let b = b.unwrap();
            let key = format!(
                "objects/{}/{}",
                a.file_name().to_string_lossy(),
                b.file_name().to_string_lossy()
            );
            stored.push((key, std::fs::read(b.path()).unwrap()));
        }
    }
    let raw_bytes = std::fs::read_dir(path.join("local").join("objects"))
        .unwrap()
        .flat_map(|a| std::fs::read_dir(a.unwrap().path()).unwrap())
        .map(|b| b.unwrap().metadata().unwrap().len())
        .sum();
    let bucket = remote_common::new_bucket("bench");
    // The plain client needs the TLS provider porepatch installs on its first connection.
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
    let plain = AmazonS3Builder::new()
        .with_endpoint(remote_common::s3_endpoint())
        .with_allow_http(true)
        .with_bucket_name(&bucket)
        .with_region("us-east-1")
        .with_access_key_id("testing")
        .with_secret_access_key("testing")
        .build()
        .expect("plain S3 client");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let ds = Dataset::open(&local, "main").unwrap();
    Setup {
        _dir: dir,
        dir: path,
        patches: ds.len(),
        local,
        stored,
        raw_bytes,
        bucket,
        plain: Arc::new(plain),
        rt,
        prefixes: AtomicU64::new(0),
    }
}

impl Setup {
    fn fresh_prefix(&self) -> String {
        format!("p{}", self.prefixes.fetch_add(1, Ordering::Relaxed))
    }

    fn options(&self, cache: &Path) -> StoreOptions {
        remote_common::s3_options(cache).setting("concurrency", JOBS.to_string())
    }

    fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{prefix}", self.bucket)
    }

    /// Deletes everything under `prefix` (moto keeps objects in memory).
    fn clear(&self, prefix: &str) {
        let plain = self.plain.clone();
        let prefix = Key::from(prefix);
        self.rt.block_on(async move {
            let keys: Vec<_> = plain
                .list(Some(&prefix))
                .map(|m| m.unwrap().location)
                .collect()
                .await;
            for key in keys {
                plain.delete(&key).await.unwrap();
            }
        });
    }

    fn plain_put(&self, prefix: &str) {
        let plain = self.plain.clone();
        let items: Vec<_> = self
            .stored
            .iter()
            .map(|(k, v)| (Key::from(format!("{prefix}/{k}")), v.clone()))
            .collect();
        self.rt.block_on(async move {
            futures::stream::iter(items)
                .map(|(key, bytes)| {
                    let plain = plain.clone();
                    async move { plain.put(&key, PutPayload::from(bytes)).await.unwrap() }
                })
                .buffer_unordered(JOBS)
                .collect::<Vec<_>>()
                .await;
        });
    }

    fn plain_get(&self, prefix: &str, out: &Path) {
        std::fs::create_dir_all(out).unwrap();
        let plain = self.plain.clone();
        let keys: Vec<_> = self
            .stored
            .iter()
            .map(|(k, _)| {
                (
                    Key::from(format!("{prefix}/{k}")),
                    out.join(k.replace('/', "_")),
                )
            })
            .collect();
        self.rt.block_on(async move {
            futures::stream::iter(keys)
                .map(|(key, file)| {
                    let plain = plain.clone();
                    async move {
                        let bytes = plain.get(&key).await.unwrap().bytes().await.unwrap();
                        std::fs::write(file, &bytes).unwrap();
                    }
                })
                .buffer_unordered(JOBS)
                .collect::<Vec<_>>()
                .await;
        });
    }
}

/// Runs `setup` (untimed), `run` (timed) and `teardown` (untimed) `iters` times; the time of
/// the runs (criterion's `iter_custom`).
fn timed_each<T>(
    iters: u64,
    mut setup: impl FnMut() -> T,
    mut run: impl FnMut(&T),
    mut teardown: impl FnMut(T),
) -> Duration {
    let mut total = Duration::ZERO;
    for _ in 0..iters {
        let input = setup();
        let start = Instant::now();
        run(&input);
        total += start.elapsed();
        teardown(input);
    }
    total
}

/// Gathers every batch of `batches` from `ds`.
fn read_epoch(ds: &Dataset, batches: &[Vec<u32>], buffer: &mut [u8]) {
    for batch in batches {
        ds.gather(batch, &mut buffer[..batch.len() * PATCH_BYTES])
            .unwrap();
    }
}

impl Setup {
    /// A fresh prefix holding the version, and a store handle on it with its cache at `cache`.
    fn publish(&self, cache: &str) -> (String, Store) {
        let prefix = self.fresh_prefix();
        let options = self.options(&self.dir.join(cache));
        let store = Store::create_with(self.url(&prefix), Encoding::Zstd, &options).unwrap();
        transfer(
            &self.local,
            &store,
            &[],
            &TransferOptions::default(),
            &NoProgress,
        )
        .unwrap();
        (prefix, store)
    }

    /// A fresh path under the temp dir.
    fn fresh_dir(&self, tag: &str) -> PathBuf {
        self.dir.join(format!("{tag}-{}", self.fresh_prefix()))
    }
}

fn push(c: &mut Criterion, s: &Setup) {
    let mut group = c.benchmark_group("push");
    group.sampling_mode(SamplingMode::Flat).sample_size(10);
    group.throughput(Throughput::Bytes(s.raw_bytes));
    let cache = s.dir.join("push-cache");
    group.bench_function("porepatch", |b| {
        b.iter_custom(|iters| {
            timed_each(
                iters,
                || {
                    let prefix = s.fresh_prefix();
                    let options = s.options(&cache);
                    let dst = Store::create_with(s.url(&prefix), Encoding::Zstd, &options);
                    (prefix, dst.unwrap())
                },
                |(_, dst)| {
                    let report =
                        transfer(&s.local, dst, &[], &TransferOptions::default(), &NoProgress);
                    assert_eq!(report.unwrap().bytes_sent, s.raw_bytes);
                },
                |(prefix, _)| s.clear(&prefix),
            )
        })
    });
    group.bench_function("object_store", |b| {
        b.iter_custom(|iters| {
            timed_each(
                iters,
                || s.fresh_prefix(),
                |p| s.plain_put(p),
                |p| s.clear(&p),
            )
        })
    });
    group.finish();
}

fn pull(c: &mut Criterion, s: &Setup) {
    let (prefix, src) = s.publish("pull-cache");
    let mut group = c.benchmark_group("pull");
    group.sampling_mode(SamplingMode::Flat).sample_size(10);
    group.throughput(Throughput::Bytes(s.raw_bytes));
    let remove = |dir: PathBuf| std::fs::remove_dir_all(dir).unwrap();
    group.bench_function("porepatch", |b| {
        b.iter_custom(|iters| {
            timed_each(
                iters,
                || s.fresh_dir("clone"),
                |out| {
                    let options = TransferOptions::default();
                    black_box(clone_store(&src, out, &[], &options, &NoProgress).unwrap());
                },
                remove,
            )
        })
    });
    group.bench_function("object_store", |b| {
        b.iter_custom(|iters| {
            timed_each(
                iters,
                || s.fresh_dir("get"),
                |out| s.plain_get(&prefix, out),
                remove,
            )
        })
    });
    group.finish();

    let mut group = c.benchmark_group("second_push");
    group.sampling_mode(SamplingMode::Flat).sample_size(10);
    group.bench_function("porepatch", |b| {
        b.iter(|| {
            let report = transfer(
                &s.local,
                &src,
                &[],
                &TransferOptions::default(),
                &NoProgress,
            );
            let report = report.unwrap();
            assert_eq!((report.objects_sent, report.bytes_sent), (0, 0));
        })
    });
    group.finish();
    s.clear(&prefix);
}

/// Random batches that together touch every patch once.
fn epoch_batches(patches: usize) -> Vec<Vec<u32>> {
    let mut order: Vec<u32> = (0..patches as u32).collect();
    let mut rng = SplitMix64::new(7);
    for i in (1..order.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order.chunks(BATCH).map(|c| c.to_vec()).collect()
}

fn first_epoch(c: &mut Criterion, s: &Setup) {
    let (prefix, _) = s.publish("epoch-cache");
    let batches = epoch_batches(s.patches);
    let mut buffer = vec![0u8; BATCH * PATCH_BYTES];
    let mut group = c.benchmark_group("first_epoch");
    group.sampling_mode(SamplingMode::Flat).sample_size(10);
    group.throughput(Throughput::Elements(s.patches as u64));
    group.bench_function("remote", |b| {
        b.iter_custom(|iters| {
            timed_each(
                iters,
                || s.fresh_dir("cold"),
                |cache| {
                    let store = Store::open_with(s.url(&prefix), &s.options(cache)).unwrap();
                    let ds = Dataset::open(&store, "main").unwrap();
                    read_epoch(&ds, &batches, &mut buffer);
                },
                |cache| std::fs::remove_dir_all(cache).unwrap(),
            )
        })
    });
    group.bench_function("local", |b| {
        let ds = Dataset::open(&s.local, "main").unwrap();
        b.iter(|| read_epoch(&ds, &batches, &mut buffer))
    });
    group.finish();

    // Cache hit after re-open: the warm cache answers everything but the ref.
    let store = Store::open_with(s.url(&prefix), &s.options(&s.dir.join("warm"))).unwrap();
    read_epoch(
        &Dataset::open(&store, "main").unwrap(),
        &batches,
        &mut buffer,
    );
    let before = store.remote_requests().unwrap();
    read_epoch(
        &Dataset::open(&store, "main").unwrap(),
        &batches,
        &mut buffer,
    );
    let requests = store.remote_requests().unwrap() - before;
    println!("re-open with a warm cache: {requests} request(s) (the ref)");
    assert_eq!(requests, 1);
    s.clear(&prefix);
}

fn benches(c: &mut Criterion) {
    let s = setup();
    push(c, &s);
    pull(c, &s);
    first_epoch(c, &s);
}

criterion_group!(remote, benches);
criterion_main!(remote);
