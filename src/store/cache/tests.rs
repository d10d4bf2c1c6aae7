use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Barrier};
use std::time::{Duration, SystemTime};

use super::*;

fn object(n: usize, len: usize) -> (ObjectId, Vec<u8>) {
    let bytes: Vec<u8> = (0..len).map(|i| (i * 31 + n * 7) as u8).collect();
    (ObjectId::of(&bytes), bytes)
}

fn writes(bytes: &[u8]) -> impl FnOnce(&mut dyn Write) -> Result<()> + '_ {
    move |w| {
        w.write_all(bytes)
            .map_err(|e| Error::io("<test source>", e))
    }
}

fn never(_: &mut dyn Write) -> Result<()> {
    panic!("a cache hit must not fetch")
}

/// Sets an entry's LRU stamp to `secs` after the epoch (explicit, so order does not depend on
/// the file system's timestamp granularity).
fn stamp(cache: &Cache, id: &ObjectId, secs: u64) {
    let file = File::options()
        .write(true)
        .open(cache.entry_path(id))
        .unwrap();
    file.set_modified(SystemTime::UNIX_EPOCH + Duration::from_secs(secs))
        .unwrap();
}

/// An unbounded cache in a new temp dir holding object `n` of `len` bytes, unpinned: (dir,
/// cache, id, bytes, entry path).
fn one_entry(n: usize, len: usize) -> (tempfile::TempDir, Cache, ObjectId, Vec<u8>, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let cache = Cache::open(dir.path(), None).unwrap();
    let (id, bytes) = object(n, len);
    let entry = cache
        .get_or_fetch(&id, len as u64, false, writes(&bytes))
        .unwrap();
    let path = entry.path().to_path_buf();
    (dir, cache, id, bytes, path)
}

fn tmp_is_empty(cache: &Cache) -> bool {
    fs::read_dir(cache.dir().join("tmp"))
        .unwrap()
        .next()
        .is_none()
}

#[test]
fn a_miss_fetches_once_and_a_hit_reads_the_verified_entry() {
    let dir = tempfile::tempdir().unwrap();
    let cache = Cache::open(dir.path(), None).unwrap();
    let (id, bytes) = object(1, 10_000);
    let entry = cache
        .get_or_fetch(&id, bytes.len() as u64, false, writes(&bytes))
        .unwrap();
    assert_eq!(fs::read(entry.path()).unwrap(), bytes);
    assert_eq!(entry.len(), 10_000);
    drop(entry);
    let hit = cache.get_or_fetch(&id, 10_000, true, never).unwrap();
    assert_eq!(fs::read(hit.path()).unwrap(), bytes);
    assert_eq!(
        cache.usage().unwrap(),
        CacheUsage {
            entries: 1,
            bytes: 10_000
        }
    );
    assert!(tmp_is_empty(&cache));
}

#[test]
fn wrong_short_or_long_sources_leave_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let cache = Cache::open(dir.path(), None).unwrap();
    let (id, bytes) = object(2, 4096);
    let mut other = bytes.clone();
    other[100] ^= 1;
    let err = cache
        .get_or_fetch(&id, 4096, false, writes(&other))
        .unwrap_err();
    assert!(matches!(err, Error::HashMismatch { .. }), "{err}");
    let err = cache
        .get_or_fetch(&id, 4096, false, writes(&bytes[..4000]))
        .unwrap_err();
    assert!(
        matches!(err, Error::SizeMismatch { actual: 4000, .. }),
        "{err}"
    );
    let mut long = bytes.clone();
    long.push(0);
    let err = cache
        .get_or_fetch(&id, 4096, false, writes(&long))
        .unwrap_err();
    assert!(matches!(err, Error::SizeMismatch { .. }), "{err}");
    assert!(err.to_string().contains(&id.to_hex()), "{err}");
    assert_eq!(cache.usage().unwrap().entries, 0);
    assert!(tmp_is_empty(&cache));
    // A good source then succeeds.
    cache
        .get_or_fetch(&id, 4096, false, writes(&bytes))
        .unwrap();
}

#[test]
fn damaged_entries_are_fetched_again() {
    let (_dir, cache, id, bytes, path) = one_entry(3, 5000);
    // Truncated: the size check on use catches it.
    fs::write(&path, &bytes[..10]).unwrap();
    let fetches = AtomicUsize::new(0);
    let refetch = |w: &mut dyn Write| {
        fetches.fetch_add(1, Ordering::SeqCst);
        writes(&bytes)(w)
    };
    cache.get_or_fetch(&id, 5000, false, refetch).unwrap();
    // Same size, one flipped bit: only a verifying read catches it.
    let mut flipped = bytes.clone();
    flipped[7] ^= 0x80;
    fs::write(&path, &flipped).unwrap();
    let refetch = |w: &mut dyn Write| {
        fetches.fetch_add(1, Ordering::SeqCst);
        writes(&bytes)(w)
    };
    let entry = cache.get_or_fetch(&id, 5000, true, refetch).unwrap();
    assert_eq!(fetches.load(Ordering::SeqCst), 2);
    assert_eq!(fs::read(entry.path()).unwrap(), bytes);
}

#[test]
fn a_limit_below_the_object_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let cache = Cache::open(dir.path(), Some(1000)).unwrap();
    let (id, bytes) = object(4, 1001);
    let err = cache
        .get_or_fetch(&id, 1001, false, writes(&bytes))
        .unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, Error::InvalidInput { .. }), "{text}");
    assert!(
        text.contains("cache limit") && text.contains("1001"),
        "{text}"
    );
    assert!(cache.check_fits(1000, "the largest shard").is_ok());
}

#[test]
fn eviction_removes_least_recently_used_and_never_a_pinned_entry() {
    let dir = tempfile::tempdir().unwrap();
    let cache = Cache::open(dir.path(), Some(3000)).unwrap();
    let objects: Vec<_> = (0..4).map(|n| object(10 + n, 1000)).collect();
    for (n, (id, bytes)) in objects[..3].iter().enumerate() {
        drop(cache.get_or_fetch(id, 1000, false, writes(bytes)).unwrap());
        stamp(&cache, id, 100 + n as u64);
    }
    // Using object 0 makes object 1 the least recently used.
    drop(cache.get(&objects[0].0, 1000, false).unwrap().unwrap());
    let (id3, bytes3) = &objects[3];
    let pinned = cache
        .get_or_fetch(id3, 1000, false, writes(bytes3))
        .unwrap();
    let present = |n: usize| cache.entry_path(&objects[n].0).exists();
    assert!(present(0) && !present(1) && present(2) && present(3));
    // Everything but the pinned entry is older; a limit of one object keeps only it.
    let small = Cache::open(dir.path(), Some(1000)).unwrap();
    small.evict_above_limit().unwrap();
    assert!(!present(0) && !present(2) && present(3));
    assert_eq!(fs::read(pinned.path()).unwrap(), *bytes3);
    // With the pin held, even a limit of zero bytes cannot remove it.
    let zero = Cache::open(dir.path(), Some(0)).unwrap();
    zero.evict_above_limit().unwrap();
    assert!(present(3));
    drop(pinned);
    zero.evict_above_limit().unwrap();
    assert_eq!(cache.usage().unwrap(), CacheUsage::default());
}

#[test]
fn eviction_never_touches_files_that_are_not_entries() {
    let dir = tempfile::tempdir().unwrap();
    let cache = Cache::open(dir.path(), Some(100)).unwrap();
    let (id, bytes) = object(20, 100);
    let hex = id.to_hex();
    let foreign = [
        dir.path().join("notes.txt"),
        dir.path().join("objects").join("readme"),
        // A valid id split at the wrong place is not an entry of this layout.
        dir.path().join("objects").join(&hex[..1]).join(&hex[1..]),
        dir.path()
            .join("objects")
            .join(&hex[..2])
            .join(format!("{}.bak", &hex[2..])),
        dir.path().join("tmp").join("not-a-fetch.txt"),
    ];
    for path in &foreign {
        fs::create_dir_all(path.parent().unwrap()).unwrap();
        fs::write(path, b"keep me").unwrap();
    }
    drop(cache.get_or_fetch(&id, 100, false, writes(&bytes)).unwrap());
    let empty = Cache::open(dir.path(), Some(0)).unwrap();
    empty.evict_above_limit().unwrap();
    assert!(!cache.entry_path(&id).exists());
    for path in &foreign {
        assert_eq!(fs::read(path).unwrap(), b"keep me", "{path:?}");
    }
}

#[test]
fn concurrent_readers_share_one_download() {
    let dir = tempfile::tempdir().unwrap();
    let (id, bytes) = object(30, 200_000);
    let fetches = Arc::new(AtomicUsize::new(0));
    let start = Arc::new(Barrier::new(8));
    let threads: Vec<_> = (0..8)
        .map(|_| {
            // Each thread opens the cache itself, so the locks are taken through separate open
            // files, as separate processes would.
            let (dir, bytes, fetches, start) = (
                dir.path().to_path_buf(),
                bytes.clone(),
                fetches.clone(),
                start.clone(),
            );
            std::thread::spawn(move || {
                let cache = Cache::open(&dir, Some(1 << 20)).unwrap();
                start.wait();
                let entry = cache
                    .get_or_fetch(&id, bytes.len() as u64, false, |w| {
                        fetches.fetch_add(1, Ordering::SeqCst);
                        std::thread::sleep(Duration::from_millis(50));
                        writes(&bytes)(w)
                    })
                    .unwrap();
                fs::read(entry.path()).unwrap() == bytes
            })
        })
        .collect();
    for t in threads {
        assert!(t.join().unwrap(), "every reader sees the whole object");
    }
    assert_eq!(fetches.load(Ordering::SeqCst), 1, "one download");
}

#[test]
fn temp_files_of_dead_processes_are_removed_on_open() {
    let dir = tempfile::tempdir().unwrap();
    let cache = Cache::open(dir.path(), None).unwrap();
    // Pid 4194304 exceeds Linux's largest pid (2^22): no such process can exist.
    let dead = cache.dir().join("tmp").join("4194304-0-000000001.fetch");
    let alive = temp_path(&cache.dir().join("tmp"), "fetch");
    fs::write(&dead, b"half an object").unwrap();
    fs::write(&alive, b"being fetched").unwrap();
    Cache::open(dir.path(), None).unwrap();
    assert!(!dead.exists());
    assert!(alive.exists(), "this process still runs");
}

#[test]
fn a_damaged_entry_replaced_meanwhile_is_not_removed() {
    let (_dir, cache, _id, bytes, path) = one_entry(40, 300);
    // A reader holds the old file while another process publishes a fresh entry over it.
    let old = File::open(&path).unwrap();
    let fresh = cache.dir().join("tmp").join("fresh");
    fs::write(&fresh, &bytes).unwrap();
    fs::rename(&fresh, &path).unwrap();
    assert!(!remove_if_same(&path, &old).unwrap());
    assert_eq!(fs::read(&path).unwrap(), bytes, "the fresh entry stays");
    let same = File::open(&path).unwrap();
    assert!(remove_if_same(&path, &same).unwrap());
    assert!(!path.exists());
}
