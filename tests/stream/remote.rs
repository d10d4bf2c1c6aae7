//! Streaming an epoch from the S3 server through a fault-injecting proxy with a cache limit of
//! a few shards (well below the version): every batch is complete and correct, the cache never
//! holds more than its limit, and a too-small limit is refused up front.

use crate::remote_common;

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use porepatch::format::PATCH_BYTES;
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::store::transfer::{transfer, TransferOptions};
use porepatch::stream::{
    BatchData, Decode, EpochOrder, EpochPlan, Layout, LoaderOptions, StreamLoader, StreamOptions,
    Topology,
};
use porepatch::{Dataset, Encoding, NoProgress, Store};
use remote_common::fault_proxy::{Fault, FaultProxy, Plan};

fn local_version(dir: &Path) -> Arc<Dataset> {
    let store = Store::create(dir, Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 10,
        labels_per_subject: 50,
        views: 4,
        test_every: 3,
        seed: 21,
    };
    write_procedural_version(&store, &spec, "main", &NoProgress).unwrap();
    Arc::new(Dataset::open(&store, "main").unwrap())
}

/// The local version (under `dir/local`) and the URL of a new S3 prefix it was pushed to.
fn published(dir: &Path, tag: &str) -> (Arc<Dataset>, String) {
    let local = local_version(&dir.join("local"));
    let bucket = remote_common::new_bucket(tag);
    let url = format!("s3://{bucket}/pp");
    let options = remote_common::s3_options(&dir.join("push-cache"));
    let direct = Store::create_with(&url, Encoding::Zstd, &options).unwrap();
    transfer(
        local.store(),
        &direct,
        &[],
        &TransferOptions::default(),
        &NoProgress,
    )
    .unwrap();
    (local, url)
}

#[test]
fn an_epoch_streams_through_faults_within_a_cache_of_a_few_shards() {
    let dir = tempfile::tempdir().unwrap();
    let (local, url) = published(dir.path(), "stream");

    let mut options = StreamOptions::seeded(8);
    options.block_shards = 1;
    let topology = Topology::single(40);
    let mut lo = LoaderOptions::default();
    lo.decode = Decode::U8;
    lo.prefetch = 1;
    // The stated bound, from the layout alone, sizes the cache.
    let layout = Layout::of(&local, None).unwrap();
    let order = Arc::new(EpochOrder::new(&layout, &options, 0).unwrap());
    let bound = EpochPlan::new(order, topology, 0)
        .unwrap()
        .resident_shards(lo.steps_in_flight());
    let largest = local
        .manifest()
        .shards
        .iter()
        .map(|s| s.raw_size)
        .max()
        .unwrap();
    let total: u64 = local.manifest().shards.iter().map(|s| s.raw_size).sum();
    let limit = bound * largest + 64 * 1024;
    assert!(
        limit < total / 2,
        "the cache ({limit}) is far smaller than the version ({total})"
    );

    // Every third GET is cut mid-body.
    let proxy = FaultProxy::start(
        remote_common::s3_endpoint(),
        Plan {
            fault: Fault::ResetMidBody,
            every: 3,
            after: 2,
            method: Some("GET"),
        },
    );
    let cache_dir = dir.path().join("stream-cache");
    let store_options = remote_common::s3_options_via(&proxy.endpoint, &cache_dir)
        .setting("retries", "8")
        .setting("timeout", "5s")
        .cache_limit(Some(limit));
    let remote = Store::open_with(&url, &store_options).unwrap();
    let ds = Arc::new(Dataset::open(&remote, "main").unwrap());
    let loader = StreamLoader::new(Arc::clone(&ds), options.clone(), topology, 0, lo).unwrap();
    assert_eq!(loader.resident_bound(), bound);

    // Watch the cache's bytes while the epoch streams.
    let cache = remote.cache().expect("a remote store has a cache").clone();
    let (done, peak) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicU64::new(0)),
    );
    let watcher = {
        let (done, peak, cache) = (Arc::clone(&done), Arc::clone(&peak), cache.clone());
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                if let Ok(u) = cache.usage() {
                    peak.fetch_max(u.bytes, Ordering::Relaxed);
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        })
    };
    let mut samples = 0usize;
    for batch in loader {
        let batch = batch.unwrap_or_else(|e| panic!("a fault reached the consumer: {e}"));
        let mut want = vec![0u8; batch.indices.len() * PATCH_BYTES];
        local.gather(&batch.indices, &mut want).unwrap();
        assert!(batch.data == BatchData::U8(want), "step {}", batch.step);
        samples += batch.indices.len();
        let now = cache.usage().unwrap().bytes;
        assert!(now <= limit, "cache at {now} > limit {limit}");
    }
    done.store(true, Ordering::Relaxed);
    watcher.join().unwrap();
    assert_eq!(
        samples,
        local.len() / 40 * 40,
        "the whole epoch but the stated tail"
    );
    let peak = peak.load(Ordering::Relaxed);
    assert!(peak <= limit, "cache peaked at {peak} > limit {limit}");
    assert!(
        proxy.faults.load(Ordering::Relaxed) > 0,
        "no fault was injected"
    );

    // A limit below the bound is refused before anything streams, saying why.
    let small = store_options.clone().cache_limit(Some(largest * 2));
    let cramped = Store::open_with(&url, &small).unwrap();
    let ds = Arc::new(Dataset::open(&cramped, "main").unwrap());
    let err = StreamLoader::new(ds, options, topology, 0, lo)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("cache limit") && err.contains("shards"),
        "{err}"
    );
}

#[test]
fn a_download_that_fails_after_its_retries_is_an_error_naming_the_shard() {
    let dir = tempfile::tempdir().unwrap();
    let (local, url) = published(dir.path(), "stream-fail");
    let proxy = FaultProxy::start(remote_common::s3_endpoint(), Plan::none());
    let options = remote_common::s3_options_via(&proxy.endpoint, &dir.path().join("cache"))
        .setting("retries", "1")
        .setting("retry_timeout_s", "2")
        .setting("timeout", "2s");
    let remote = Store::open_with(&url, &options).unwrap();
    let ds = Arc::new(Dataset::open(&remote, "main").unwrap());
    // From now on every GET fails: the first shard download cannot succeed.
    proxy.set_plan(Plan {
        fault: Fault::Unavailable,
        every: 1,
        after: 0,
        method: Some("GET"),
    });
    let mut lo = LoaderOptions::default();
    lo.decode = Decode::U8;
    let mut loader =
        StreamLoader::new(ds, StreamOptions::seeded(1), Topology::single(16), 0, lo).unwrap();
    let err = loader
        .next()
        .expect("a result, not the end")
        .unwrap_err()
        .to_string();
    let named = local
        .manifest()
        .shards
        .iter()
        .any(|s| err.contains(&s.id.to_hex()[2..]));
    assert!(named, "{err}");
}
