//! Push and pull through a fault-injecting proxy in front of the S3 server: connection resets
//! mid-body, 503 bursts, stalled responses and truncated bodies. Transfers complete with
//! retries or fail clearly once the budget is spent; nothing partial or unverified is ever in
//! the cache or behind a ref at the destination; a re-run completes.

mod common;
mod remote_common;

use std::path::Path;
use std::time::Duration;

use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::store::transfer::{clone_store, transfer, TransferOptions};
use porepatch::{Dataset, Encoding, Error, NoProgress, Store, StoreOptions, VersionId};
use remote_common::fault_proxy::{Fault, FaultProxy, Plan};

fn local_version(dir: &Path) -> (Store, VersionId) {
    let store = Store::create(dir, Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 2,
        labels_per_subject: 700,
        views: 4,
        test_every: 2,
        seed: 11,
    };
    // Two shards of ~11.5 MB: multipart uploads (5 MiB parts, below) and multi-chunk downloads.
    let id = write_procedural_version(&store, &spec, "main", &NoProgress).unwrap();
    (store, id)
}

/// Options reaching the S3 server through `endpoint`, with a short request timeout so stalls
/// cost seconds.
fn options(endpoint: &str, cache: &Path, retries: &str) -> StoreOptions {
    // A later setting overrides an earlier one.
    remote_common::s3_options_via(endpoint, cache)
        .setting("retries", retries)
        .setting("timeout", "2s")
        .setting("part_size", "5m")
}

fn patches(ds: &Dataset) -> Vec<u8> {
    let idx: Vec<u32> = (0..ds.len() as u32).collect();
    let mut out = vec![0u8; ds.len() * porepatch::format::PATCH_BYTES];
    ds.gather(&idx, &mut out).unwrap();
    out
}

#[test]
fn push_and_pull_complete_through_every_fault() {
    let dir = tempfile::tempdir().unwrap();
    let (local, id) = local_version(&dir.path().join("local"));
    let want = patches(&Dataset::open(&local, "main").unwrap());
    let faults = [
        (Fault::ResetMidBody, 3),
        (Fault::Unavailable, 2),
        (Fault::Stall(Duration::from_secs(3)), 6),
        (Fault::TruncatedBody, 3),
    ];
    for (i, (fault, every)) in faults.into_iter().enumerate() {
        let bucket = remote_common::new_bucket("faults");
        let url = format!("s3://{bucket}/pp");
        let proxy = FaultProxy::start(
            remote_common::s3_endpoint(),
            Plan {
                fault,
                every,
                after: 1,
                method: None,
            },
        );
        let cache = dir.path().join(format!("cache-{i}"));
        let via = Store::create_with(&url, Encoding::Zstd, &options(&proxy.endpoint, &cache, "6"))
            .unwrap();
        let pushed = transfer(&local, &via, &[], &TransferOptions::default(), &NoProgress)
            .unwrap_or_else(|e| panic!("{fault:?}: push failed: {e}"));
        assert_eq!(pushed.objects_sent, pushed.objects_needed, "{fault:?}");

        // Straight to the server: the ref and every object are there and verify.
        let direct = Store::open_with(
            &url,
            &remote_common::s3_options(&dir.path().join(format!("direct-{i}"))),
        )
        .unwrap();
        assert_eq!(direct.read_ref("main").unwrap(), Some(id), "{fault:?}");
        let report = direct.verify(&NoProgress).unwrap();
        assert!(report.is_ok(), "{fault:?}: {:?}", report.problems);

        // Pull back through the faults: identical objects, and a read through the cache.
        let (pulled, _) = clone_store(
            &via,
            &dir.path().join(format!("pulled-{i}")),
            &[],
            &TransferOptions::default(),
            &NoProgress,
        )
        .unwrap_or_else(|e| panic!("{fault:?}: pull failed: {e}"));
        assert_eq!(
            common::tree(&local.root().join("objects")),
            common::tree(&pulled.root().join("objects")),
            "{fault:?}"
        );
        let ds = Dataset::open(&via, "main").unwrap_or_else(|e| panic!("{fault:?}: open: {e}"));
        assert_eq!(patches(&ds), want, "{fault:?}");
        assert!(
            proxy.faults.load(std::sync::atomic::Ordering::Relaxed) > 0,
            "{fault:?}: no fault injected"
        );
    }
}

#[test]
fn a_spent_retry_budget_fails_clearly_and_a_rerun_sends_only_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let (local, id) = local_version(&dir.path().join("local"));
    let bucket = remote_common::new_bucket("budget");
    let url = format!("s3://{bucket}/pp");
    // Every PUT after the first few fails: the push stops partway.
    let proxy = FaultProxy::start(
        remote_common::s3_endpoint(),
        Plan {
            fault: Fault::Unavailable,
            every: 1,
            after: 3,
            method: Some("PUT"),
        },
    );
    let via = Store::create_with(
        &url,
        Encoding::Zstd,
        &options(&proxy.endpoint, &dir.path().join("c"), "2"),
    )
    .unwrap();
    let err = transfer(
        &local,
        &via,
        &[],
        &TransferOptions::default().jobs(1),
        &NoProgress,
    )
    .unwrap_err();
    assert!(matches!(err, Error::Remote { .. }), "{err}");
    assert!(err.to_string().contains(&bucket), "names the store: {err}");
    let direct = Store::open_with(&url, &remote_common::s3_options(&dir.path().join("d"))).unwrap();
    assert_eq!(
        direct.read_ref("main").unwrap(),
        None,
        "no ref before every object is there"
    );

    proxy.set_plan(Plan::none());
    let rerun = transfer(&local, &via, &[], &TransferOptions::default(), &NoProgress).unwrap();
    assert!(rerun.objects_present > 0, "{rerun:?}");
    assert_eq!(
        rerun.objects_present + rerun.objects_sent,
        rerun.objects_needed
    );
    assert_eq!(direct.read_ref("main").unwrap(), Some(id));
    assert!(direct.verify(&NoProgress).unwrap().is_ok());
}

#[test]
fn cut_downloads_never_leave_an_entry_in_the_cache() {
    let dir = tempfile::tempdir().unwrap();
    let (local, _) = local_version(&dir.path().join("local"));
    let (url, direct) = remote_common::new_s3_store("cache", &dir.path().join("d"));
    transfer(
        &local,
        &direct,
        &[],
        &TransferOptions::default(),
        &NoProgress,
    )
    .unwrap();

    // Every object body is cut one byte short (refs are read whole: their GETs come first).
    let proxy = FaultProxy::start(
        remote_common::s3_endpoint(),
        Plan {
            fault: Fault::TruncatedBody,
            every: 1,
            after: 2,
            method: Some("GET"),
        },
    );
    let cache_dir = dir.path().join("cache");
    let reader = Store::open_with(&url, &options(&proxy.endpoint, &cache_dir, "1")).unwrap();
    assert!(Dataset::open(&reader, "main").is_err());
    let cache = reader.cache().unwrap();
    assert_eq!(
        cache.usage().unwrap().entries,
        0,
        "nothing unverified entered the cache"
    );
    assert_eq!(
        std::fs::read_dir(cache_dir.join("tmp")).unwrap().count(),
        0,
        "no temp file left"
    );

    proxy.set_plan(Plan::none());
    let ds = Dataset::open(&reader, "main").unwrap();
    assert_eq!(
        patches(&ds),
        patches(&Dataset::open(&local, "main").unwrap())
    );
}

#[test]
fn a_body_cut_every_time_costs_three_attempts_each_resumed_up_to_retries_times() {
    let dir = tempfile::tempdir().unwrap();
    let (local, _) = local_version(&dir.path().join("local"));
    let (url, direct) = remote_common::new_s3_store("cut", &dir.path().join("d"));
    transfer(
        &local,
        &direct,
        &[],
        &TransferOptions::default(),
        &NoProgress,
    )
    .unwrap();
    // SPEC.md §2.8: an attempt is one GET plus up to `retries` range requests resuming where
    // the body was cut; 3 attempts in all, each from the start.
    for (retries, resumes) in [(0u64, 0u64), (1, 1), (2, 2)] {
        // Every GET after the store config's and the ref's (the manifest's and on) is cut.
        let proxy = FaultProxy::start(
            remote_common::s3_endpoint(),
            Plan {
                fault: Fault::ResetMidBody,
                every: 1,
                after: 2,
                method: Some("GET"),
            },
        );
        let cache = dir.path().join(format!("cache-{retries}"));
        let reader = Store::open_with(
            &url,
            &options(&proxy.endpoint, &cache, &retries.to_string()),
        )
        .unwrap();
        let err = Dataset::open(&reader, "main").unwrap_err();
        assert!(matches!(err, Error::Remote { .. }), "{err}");
        let log = proxy.log.lock().unwrap().clone();
        let gets: Vec<&String> = log
            .iter()
            .filter(|l| l.starts_with("GET ") && l.contains("/objects/"))
            .collect();
        let restarts = gets.iter().filter(|l| !l.ends_with("[range]")).count() as u64;
        assert_eq!(restarts, 3, "retries={retries}: {log:?}");
        assert_eq!(
            gets.len() as u64,
            3 * (1 + resumes),
            "retries={retries}: {log:?}"
        );
    }
}

/// A public bucket is read without credentials: `skip_signature=true` and no keys, through the
/// proxy, which sees no signed request.
#[test]
fn a_public_bucket_reads_without_credentials() {
    let dir = tempfile::tempdir().unwrap();
    let (local, id) = local_version(&dir.path().join("local"));
    let (url, bucket) = remote_common::new_s3_store("anon", &dir.path().join("publisher"));
    transfer(
        &local,
        &bucket,
        &[],
        &TransferOptions::default(),
        &NoProgress,
    )
    .unwrap();
    let name = url.trim_start_matches("s3://").split('/').next().unwrap();
    remote_common::make_public(name);

    let proxy = FaultProxy::start(remote_common::s3_endpoint(), Plan::none());
    let anonymous = StoreOptions::default()
        .cache_dir(dir.path().join("reader"))
        .setting("endpoint", &proxy.endpoint)
        .setting("allow_http", "true")
        .setting("region", "us-east-1")
        .setting("skip_signature", "true");
    let store = Store::open_with(&url, &anonymous).unwrap();
    assert_eq!(store.read_ref("main").unwrap(), Some(id));
    let ds = Dataset::open(&store, "main").unwrap();
    assert_eq!(
        patches(&ds),
        patches(&Dataset::open(&local, "main").unwrap())
    );
    let requests = proxy.requests.load(std::sync::atomic::Ordering::Relaxed);
    let signed = proxy.signed.load(std::sync::atomic::Ordering::Relaxed);
    assert!(requests > 0, "the reads went through the proxy");
    assert_eq!(signed, 0, "{signed} of {requests} requests were signed");
}
