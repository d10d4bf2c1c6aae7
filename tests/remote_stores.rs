//! Remote stores end to end (SPEC.md §2.8) on every backend this machine runs: `memory://`, S3
//! (moto on loopback) and read-only `http://` (a static file server over a pushed store).

mod common;
mod remote_common;

use std::path::Path;
use std::sync::{Arc, Barrier};

use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::store::transfer::{clone_store, transfer, TransferOptions};
use porepatch::store::{Cache, GcOptions};
use porepatch::{
    Dataset, Encoding, Error, NoProgress, ObjectId, RefExpect, Store, StoreOptions, VersionId,
};

/// A small local version: 3 subjects, 2,400 patches in 3 shards of ~3.3 MB.
fn local_version(dir: &Path, seed: u64) -> (Store, VersionId) {
    let store = Store::create(dir, Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 3,
        labels_per_subject: 200,
        views: 4,
        test_every: 3,
        seed,
    };
    let id = write_procedural_version(&store, &spec, "main", &NoProgress).unwrap();
    (store, id)
}

/// Clones every ref of `src` into a new local store at `dir`, checks that its object files are
/// byte for byte those of `local`, and returns it.
fn clone_like(src: &Store, dir: &Path, local: &Store) -> Store {
    let options = TransferOptions::default();
    let (cloned, _) = clone_store(src, dir, &[], &options, &NoProgress).unwrap();
    assert_eq!(
        common::tree(&local.root().join("objects")),
        common::tree(&cloned.root().join("objects"))
    );
    cloned
}

/// Transfers every ref of `src` to `dst` with the default options.
fn push_all(src: &Store, dst: &Store) -> porepatch::store::transfer::TransferReport {
    transfer(src, dst, &[], &TransferOptions::default(), &NoProgress).unwrap()
}

fn memory(name: &str, cache: &Path, limit: Option<u64>) -> Store {
    let options = StoreOptions::default().cache_dir(cache).cache_limit(limit);
    Store::create_with(format!("memory://{name}"), Encoding::Zstd, &options).unwrap()
}

fn all_patches(ds: &Dataset) -> Vec<u8> {
    let indices: Vec<u32> = (0..ds.len() as u32).collect();
    let mut out = vec![0u8; ds.len() * porepatch::format::PATCH_BYTES];
    ds.gather(&indices, &mut out).unwrap();
    out
}

fn refs(names: &[&str]) -> Vec<String> {
    names.iter().map(|s| s.to_string()).collect()
}

#[test]
fn push_read_and_pull_through_memory() {
    let dir = tempfile::tempdir().unwrap();
    let (local, id) = local_version(&dir.path().join("local"), 1);
    let remote = memory("roundtrip", &dir.path().join("cache"), None);

    let first = transfer(
        &local,
        &remote,
        &refs(&["main"]),
        &TransferOptions::default(),
        &NoProgress,
    )
    .unwrap();
    assert_eq!(first.objects_sent, first.objects_needed);
    assert!(first.objects_needed >= 8, "manifest, 4+ tables, 3 shards");
    assert_eq!(remote.read_ref("main").unwrap(), Some(id));

    // Same patches, byte for byte, read through the cache.
    let want = all_patches(&Dataset::open(&local, "main").unwrap());
    let ds = Dataset::open(&remote, "main").unwrap();
    assert_eq!(all_patches(&ds), want);
    drop(ds);

    // Re-opening asks the remote for the ref only; everything else is a verified cache hit.
    let before = remote.remote_requests().unwrap();
    let ds = Dataset::open(&remote, "main").unwrap();
    assert_eq!(all_patches(&ds), want);
    assert_eq!(
        remote.remote_requests().unwrap() - before,
        1,
        "only the ref is re-read"
    );

    // An unchanged version sends nothing.
    let again = push_all(&local, &remote);
    assert_eq!((again.objects_sent, again.bytes_sent), (0, 0));
    assert!(!again.refs[0].moved);

    // Pull into a new local store: identical object files, and it verifies.
    let pulled = clone_like(&remote, &dir.path().join("pulled"), &local);
    assert!(pulled.verify(&NoProgress).unwrap().is_ok());
    let report = remote.verify(&NoProgress).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.objects, first.objects_needed);
}

#[test]
fn dry_run_sends_nothing_and_says_what_it_would() {
    let dir = tempfile::tempdir().unwrap();
    let (local, _) = local_version(&dir.path().join("local"), 2);
    let remote = memory("dry-run", &dir.path().join("cache"), None);
    let options = TransferOptions::default().dry_run(true);
    let plan = transfer(&local, &remote, &[], &options, &NoProgress).unwrap();
    assert!(plan.dry_run && plan.refs[0].moved);
    assert_eq!(remote.read_ref("main").unwrap(), None);
    assert_eq!(remote.refs().unwrap(), vec![]);
    let real = push_all(&local, &remote);
    assert_eq!(
        (plan.objects_sent, plan.bytes_sent),
        (real.objects_sent, real.bytes_sent)
    );
    assert_eq!(plan.by_kind, real.by_kind);
}

#[test]
fn a_push_that_is_not_a_fast_forward_needs_force() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _) = local_version(&dir.path().join("a"), 3);
    let (b, b_id) = local_version(&dir.path().join("b"), 4);
    let remote = memory("fast-forward", &dir.path().join("cache"), None);
    push_all(&a, &remote);
    let err = transfer(&b, &remote, &[], &TransferOptions::default(), &NoProgress).unwrap_err();
    assert!(matches!(err, Error::RefConflict { .. }), "{err}");
    assert!(err.to_string().contains("fast-forward"), "{err}");
    transfer(
        &b,
        &remote,
        &[],
        &TransferOptions::default().force(true),
        &NoProgress,
    )
    .unwrap();
    assert_eq!(remote.read_ref("main").unwrap(), Some(b_id));
}

#[test]
fn a_cache_smaller_than_a_shard_is_refused_and_a_small_one_still_serves() {
    let dir = tempfile::tempdir().unwrap();
    let (local, _) = local_version(&dir.path().join("local"), 5);
    let remote = memory("small-cache", &dir.path().join("cache"), None);
    push_all(&local, &remote);
    let largest = Dataset::open(&local, "main")
        .unwrap()
        .manifest()
        .shards
        .iter()
        .map(|s| s.raw_size)
        .max()
        .unwrap();

    let tiny = memory("small-cache", &dir.path().join("tiny"), Some(largest - 1));
    let err = Dataset::open(&tiny, "main").unwrap_err();
    assert!(err.to_string().contains("largest shard"), "{err}");

    // Room for about one shard: every shard is fetched and evicted in turn, those in use are
    // never evicted, and every byte served is right.
    let want = all_patches(&Dataset::open(&local, "main").unwrap());
    let small = memory(
        "small-cache",
        &dir.path().join("small"),
        Some(largest + largest / 2),
    );
    for _ in 0..2 {
        let ds = Dataset::open(&small, "main").unwrap();
        assert_eq!(all_patches(&ds), want);
    }
    // An open Dataset pins every shard it has mapped (usage may exceed the limit meanwhile);
    // once it is gone, eviction brings the cache back under its limit.
    let cache = small.cache().unwrap();
    assert!(cache.usage().unwrap().bytes > largest + largest / 2);
    cache.evict_above_limit().unwrap();
    let usage = cache.usage().unwrap();
    assert!(usage.bytes <= largest + largest / 2, "{usage:?}");
    assert!(usage.entries >= 1, "{usage:?}");
}

#[test]
fn eight_publishers_one_winner_per_round() {
    let dir = tempfile::tempdir().unwrap();
    let store = memory("race", &dir.path().join("cache"), None);
    let versions: Vec<ObjectId> = (0..9u8)
        .map(|i| {
            store
                .put(porepatch::format::ObjectKind::Manifest, &[i; 16])
                .unwrap()
                .id
        })
        .collect();
    let store = Arc::new(store);
    for round in 0..100 {
        let start = store.read_ref("race").unwrap();
        let barrier = Arc::new(Barrier::new(8));
        // Eight values, none the current one (a swap to the same value would be a second,
        // legitimate winner).
        let handles: Vec<_> = versions
            .iter()
            .filter(|&&v| Some(v) != start)
            .take(8)
            .map(|&v| {
                let (store, barrier) = (store.clone(), barrier.clone());
                std::thread::spawn(move || {
                    barrier.wait();
                    let expect = start.map_or(RefExpect::Absent, RefExpect::Is);
                    store.set_ref("race", &v, expect).map(|()| v)
                })
            })
            .collect();
        let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        let winners: Vec<_> = results.iter().filter_map(|r| r.as_ref().ok()).collect();
        assert_eq!(winners.len(), 1, "round {round}: {results:?}");
        for loser in results.iter().filter_map(|r| r.as_ref().err()) {
            assert!(
                matches!(loser, Error::RefConflict { .. }),
                "round {round}: {loser}"
            );
            assert!(loser.to_string().contains(&winners[0].to_hex()), "{loser}");
        }
        assert_eq!(store.read_ref("race").unwrap(), Some(*winners[0]));
    }
}

#[test]
fn s3_publish_clone_gc_and_conflicts_on_moto() {
    let bucket = remote_common::new_bucket("publish");
    let url = format!("s3://{bucket}/datasets/porepatch");
    publish_clone_gc_and_conflicts(&url, &remote_common::s3_options);
}

#[test]
fn azure_publish_clone_gc_and_conflicts_on_azurite() {
    let container = remote_common::new_container("publish");
    let url = format!("az://{container}/datasets/porepatch");
    publish_clone_gc_and_conflicts(&url, &remote_common::azure_options);
}

/// Publish, re-publish (nothing sent), read and verify from a second handle, clone, the
/// conditional writes of refs, and gc with its grace period, on the store at `url`.
fn publish_clone_gc_and_conflicts(url: &str, options: &dyn Fn(&Path) -> StoreOptions) {
    let dir = tempfile::tempdir().unwrap();
    let (local, id) = local_version(&dir.path().join("local"), 6);
    let store =
        Store::create_with(url, Encoding::Zstd, &options(&dir.path().join("cache"))).unwrap();

    let first = push_all(&local, &store);
    assert_eq!(first.objects_sent, first.objects_needed);
    let second = push_all(&local, &store);
    assert_eq!((second.objects_sent, second.bytes_sent), (0, 0));

    // A second handle (another machine) reads and verifies it.
    let reader = Store::open_with(url, &options(&dir.path().join("cache2"))).unwrap();
    assert_eq!(reader.encoding(), Encoding::Zstd);
    let want = all_patches(&Dataset::open(&local, "main").unwrap());
    assert_eq!(all_patches(&Dataset::open(&reader, "main").unwrap()), want);
    let report = reader.verify(&NoProgress).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    clone_like(&reader, &dir.path().join("clone"), &local);

    // Conditional writes: create-if-absent and swap-if-unchanged, with the winner named.
    let err = store.set_ref("main", &id, RefExpect::Absent).unwrap_err();
    assert!(matches!(err, Error::RefConflict { .. }), "{err}");
    store.set_ref("copy", &id, RefExpect::Absent).unwrap();
    assert!(store.set_ref("copy", &id, RefExpect::Absent).is_err());
    store.set_ref("copy", &id, RefExpect::Is(id)).unwrap();
    assert_eq!(
        reader.refs().unwrap(),
        vec![("copy".to_string(), id), ("main".to_string(), id)]
    );

    // gc: nothing is unreachable; then an orphan, kept while young, removed after the grace.
    let orphan = store
        .put(porepatch::format::ObjectKind::Shard, b"orphan")
        .unwrap()
        .id;
    let keep = store.gc_with(&GcOptions::default()).unwrap();
    assert_eq!((keep.removed, keep.recent_kept), (0, 1));
    let dry = store
        .gc_with(
            &GcOptions::default()
                .grace(std::time::Duration::ZERO)
                .dry_run(true),
        )
        .unwrap();
    assert_eq!(dry.removed, 1);
    assert!(store.has(&orphan).unwrap());
    let done = store
        .gc_with(&GcOptions::default().grace(std::time::Duration::ZERO))
        .unwrap();
    assert_eq!((done.removed, done.kept), (1, first.objects_needed));
    assert!(!store.has(&orphan).unwrap());
    assert!(reader.verify(&NoProgress).unwrap().is_ok());
}

#[test]
fn http_store_reads_verifies_and_refuses_writes() {
    let dir = tempfile::tempdir().unwrap();
    let (local, id) = local_version(&dir.path().join("local"), 7);
    let server = remote_common::HttpServer::serve(&dir.path().join("local"));
    let options = StoreOptions::default()
        .cache_dir(dir.path().join("cache"))
        .setting("allow_http", "true");
    let http = Store::open_with(&server.url, &options).unwrap();
    let want = all_patches(&Dataset::open(&local, "main").unwrap());
    assert_eq!(all_patches(&Dataset::open(&http, "main").unwrap()), want);

    let err = http.set_ref("other", &id, RefExpect::Absent).unwrap_err();
    assert!(matches!(err, Error::Unsupported { .. }), "{err}");
    let err = http
        .put(porepatch::format::ObjectKind::Shard, b"x")
        .unwrap_err();
    assert!(matches!(err, Error::Unsupported { .. }), "{err}");

    // A damaged object at the server is refused and never enters the cache.
    let ds = Dataset::open(&local, "main").unwrap();
    let shard = ds.manifest().shards[1].clone();
    let path = local.object_path(&shard.id);
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&path, &bytes).unwrap();
    let fresh = StoreOptions::default()
        .cache_dir(dir.path().join("cache-fresh"))
        .setting("allow_http", "true");
    let http = Store::open_with(&server.url, &fresh).unwrap();
    let remote_ds = Dataset::open(&http, "main").unwrap();
    let first_of_shard_1 = ds.manifest().shards[0].rows as usize;
    let err = remote_ds.patch(first_of_shard_1).unwrap_err();
    assert!(matches!(err, Error::HashMismatch { .. }), "{err}");
    assert!(http
        .cache()
        .unwrap()
        .get(&shard.id, shard.raw_size, false)
        .unwrap()
        .is_none());
}

/// Set in the children of `processes_share_one_cache_and_download_each_object_once`:
/// `endpoint|url|cache dir`.
const READER_ENV: &str = "POREPATCH_TEST_SHARED_CACHE_READER";

/// The child side of the shared-cache test: reads every patch through the shared cache and
/// prints their hash. Run only when asked.
#[test]
#[ignore = "child process of processes_share_one_cache_and_download_each_object_once"]
fn child_reader() {
    let Ok(spec) = std::env::var(READER_ENV) else {
        return;
    };
    let parts: Vec<&str> = spec.split('|').collect();
    let options = remote_common::s3_options_via(parts[0], Path::new(parts[2]));
    let store = Store::open_with(parts[1], &options).expect("child: open");
    let ds = Dataset::open(&store, "main").expect("child: dataset");
    println!("PATCHES {}", ObjectId::of(&all_patches(&ds)).to_hex());
}

#[test]
fn processes_share_one_cache_and_download_each_object_once() {
    use remote_common::fault_proxy::{FaultProxy, Plan};
    let dir = tempfile::tempdir().unwrap();
    let (local, _) = local_version(&dir.path().join("local"), 8);
    let want = ObjectId::of(&all_patches(&Dataset::open(&local, "main").unwrap())).to_hex();
    let (url, s3) = remote_common::new_s3_store("shared", &dir.path().join("w"));
    let pushed = push_all(&local, &s3);

    // Four processes start at once on one cache directory, behind a proxy that logs requests.
    let proxy = FaultProxy::start(remote_common::s3_endpoint(), Plan::none());
    let cache = dir.path().join("shared-cache");
    let exe = std::env::current_exe().unwrap();
    let children: Vec<_> = (0..4)
        .map(|_| {
            std::process::Command::new(&exe)
                .args([
                    "--exact",
                    "child_reader",
                    "--nocapture",
                    "--include-ignored",
                ])
                .env(
                    READER_ENV,
                    format!("{}|{url}|{}", proxy.endpoint, cache.display()),
                )
                .stdout(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for child in children {
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "child failed");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains(&format!("PATCHES {want}")), "{text}");
    }
    let log = proxy.log.lock().unwrap().clone();
    let object_gets: Vec<&String> = log
        .iter()
        .filter(|l| l.starts_with("GET ") && l.contains("/objects/"))
        .collect();
    let distinct: std::collections::BTreeSet<&String> = object_gets.iter().copied().collect();
    // A reader fetches the manifest, the tables it opens and every shard: each exactly once
    // across the four processes.
    let shards = Dataset::open(&local, "main").unwrap().num_shards() as u64;
    assert!(
        distinct.len() as u64 >= shards + 3 && (distinct.len() as u64) < pushed.objects_needed + 1,
        "{log:?}"
    );
    assert_eq!(
        object_gets.len(),
        distinct.len(),
        "one download per object: {log:?}"
    );
    let usage = Cache::open(&cache, None).unwrap().usage().unwrap();
    assert_eq!(usage.entries, distinct.len() as u64);
}
