//! Damaged objects are found by `Store::verify` and by the loader, as typed errors naming the
//! object, never as a panic or a silent wrong answer (where the format can tell).

mod common;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use common::{expected, flip_byte, hand_made, options, temp_store, write_version};
use porepatch::format::manifest::LabelLayout;
use porepatch::format::shard::{decode_shard, ShardPlace};
use porepatch::format::{ObjectId, PairRow, PATCH_BYTES};
use porepatch::store::Problem;
use porepatch::{
    Dataset, Encoding, Error, NoProgress, OpenOptions, PairSource, RefExpect, Store, VersionId,
};

/// The kinds of object a version has, in the order tested.
const KINDS: [&str; 6] = [
    "manifest",
    "table:subjects",
    "table:cameras",
    "table:points",
    "table:pairs",
    "shard",
];

/// Index of the shard the shard tests damage (beta: patches 10..23).
const SHARD: usize = 1;

struct Fixture {
    _dir: tempfile::TempDir,
    store: Store,
    version: VersionId,
}

fn fixture(encoding: Encoding) -> Fixture {
    let (dir, store) = temp_store(encoding);
    let pairs = PairSource::Explicit(vec![
        PairRow {
            patch_a: 0,
            patch_b: 1,
            is_match: true,
        },
        PairRow {
            patch_a: 12,
            patch_b: 20,
            is_match: false,
        },
    ]);
    let version = write_version(&store, &hand_made(), options("v1", pairs), None);
    store.set_ref("main", &version, RefExpect::Any).unwrap();
    let report = store.verify(&NoProgress).unwrap();
    assert!(
        report.is_ok(),
        "fresh store verifies: {:?}",
        report.problems
    );
    Fixture {
        _dir: dir,
        store,
        version,
    }
}

impl Fixture {
    fn object(&self, kind: &str) -> ObjectId {
        let m = self.store.manifest(&self.version).unwrap();
        match kind {
            "manifest" => self.version,
            "table:subjects" => m.tables.subjects.id,
            "table:cameras" => m.tables.cameras.id,
            "table:points" => m.tables.points.id,
            "table:pairs" => m.tables.pairs.id,
            "shard" => m.shards[SHARD].id,
            _ => unreachable!(),
        }
    }

    fn path(&self, kind: &str) -> PathBuf {
        self.store.object_path(&self.object(kind))
    }

    fn shard_rows(&self) -> std::ops::Range<usize> {
        let m = self.store.manifest(&self.version).unwrap();
        let start: u64 = m.shards[..SHARD].iter().map(|s| s.rows).sum();
        start as usize..(start + m.shards[SHARD].rows) as usize
    }

    fn problems(&self) -> Vec<Problem> {
        let report = self.store.verify(&NoProgress).expect("verify runs");
        assert!(!report.is_ok(), "verify must report the damage");
        report.problems
    }
}

fn assert_problem(problems: &[Problem], id: &ObjectId, kind: &str) {
    assert!(
        problems
            .iter()
            .any(|p| p.object == id.to_hex() && p.kind == kind),
        "no problem naming {kind} {id}: {problems:?}"
    );
}

/// The (id, kind) an object error names.
fn named(e: &Error) -> Option<(&str, &str)> {
    match e {
        Error::HashMismatch { id, kind, .. }
        | Error::SizeMismatch { id, kind, .. }
        | Error::ObjectMissing { id, kind, .. } => Some((id, kind)),
        _ => None,
    }
}

/// Runs `f`, turning a panic into a test failure that says what panicked.
fn no_panic<T>(what: &str, f: impl FnOnce() -> T) -> T {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(v) => v,
        Err(_) => panic!("{what} panicked"),
    }
}

/// Opens the dataset and reads the table of `kind` (or, for a shard, a patch of it).
fn load(fx: &Fixture, kind: &str, verify_shards: bool) -> porepatch::Result<()> {
    no_panic(kind, || {
        let ds = Dataset::open_with(
            &fx.store,
            "main",
            OpenOptions::default().verify_shards(verify_shards),
        )?;
        match kind {
            "table:cameras" => ds.cameras().map(drop),
            "table:pairs" => ds.pairs().map(drop),
            "table:points" => ds.points().map(drop),
            "shard" => ds.patch(fx.shard_rows().start).map(drop),
            _ => Ok(()),
        }
    })
}

#[test]
fn verify_names_every_kind_of_flipped_object() {
    for kind in KINDS {
        let fx = fixture(Encoding::Raw);
        let id = fx.object(kind);
        let len = std::fs::metadata(fx.path(kind)).unwrap().len() as usize;
        flip_byte(&fx.path(kind), len / 2);
        let problems = fx.problems();
        assert_problem(&problems, &id, kind);
        let p = problems.iter().find(|p| p.object == id.to_hex()).unwrap();
        assert!(
            p.problem.contains("corrupt") || p.problem.contains("hash"),
            "{kind}: {}",
            p.problem
        );
    }
}

#[test]
fn loader_reports_flipped_manifest_and_tables_as_hash_mismatch() {
    for kind in &KINDS[..5] {
        let fx = fixture(Encoding::Raw);
        let id = fx.object(kind).to_hex();
        let len = std::fs::metadata(fx.path(kind)).unwrap().len() as usize;
        flip_byte(&fx.path(kind), len / 2);
        // Cameras and pairs may be read lazily; either way the loader must report the damage.
        match load(&fx, kind, false) {
            Err(Error::HashMismatch {
                id: got,
                kind: k,
                actual,
            }) => {
                assert_eq!((got.as_str(), k.as_str()), (id.as_str(), *kind));
                assert_ne!(actual, id);
            }
            other => panic!("{kind}: expected HashMismatch, got {other:?}"),
        }
    }
    // The manifest, subjects and points are needed to open at all.
    for kind in ["manifest", "table:subjects", "table:points"] {
        let fx = fixture(Encoding::Raw);
        flip_byte(&fx.path(kind), 10);
        match Dataset::open(&fx.store, "main") {
            Err(e @ Error::HashMismatch { .. }) => {
                assert_eq!(named(&e).unwrap().1, kind)
            }
            other => panic!("{kind}: open gave {other:?}"),
        }
    }
}

#[test]
fn flipped_shard_pixel_is_found_with_verify_shards() {
    let fx = fixture(Encoding::Raw);
    let e = expected(&hand_made());
    let rows = fx.shard_rows();
    let id = fx.object("shard").to_hex();
    let path = fx.path("shard");
    let bytes = std::fs::read(&path).unwrap();
    // Find the first patch of the shard inside the file and flip a byte in the middle of it.
    let first = e.patch(rows.start);
    let at = bytes
        .windows(PATCH_BYTES)
        .position(|w| w == first)
        .expect("pixels are stored verbatim");
    flip_byte(&path, at + 2000);

    // Without verification the footer and rows check out; the flip shows in the pixels.
    let ds = Dataset::open(&fx.store, "main").unwrap();
    let got = ds.patch(rows.start).unwrap();
    assert_ne!(&got[..], first);
    assert_eq!(got[2000], first[2000] ^ 0xFF);

    let ds = Dataset::open_with(
        &fx.store,
        "main",
        OpenOptions::default().verify_shards(true),
    )
    .unwrap();
    for i in rows.clone() {
        match ds.patch(i) {
            Err(Error::HashMismatch { id: got, kind, .. }) => {
                assert_eq!((got.as_str(), kind.as_str()), (id.as_str(), "shard"))
            }
            other => panic!("patch {i}: expected HashMismatch, got {other:?}"),
        }
        assert!(matches!(ds.meta(i), Err(Error::HashMismatch { .. })));
    }
    // Other shards are unaffected.
    assert_eq!(&ds.patch(0).unwrap()[..], e.patch(0));
    assert_eq!(&ds.patch(rows.end).unwrap()[..], e.patch(rows.end));
    let mut out = vec![0u8; 2 * PATCH_BYTES];
    assert!(matches!(
        ds.gather(&[0, rows.start as u32 + 1], &mut out),
        Err(Error::HashMismatch { .. })
    ));
    assert_problem(&fx.problems(), &fx.object("shard"), "shard");
}

/// Byte ranges of a shard file holding metadata (SPEC.md §3.2's template): the header (magic,
/// schema message, record batch metadata) and the tail (end-of-stream marker, footer, trailer).
fn metadata_regions(bytes: &[u8]) -> Vec<std::ops::Range<usize>> {
    let len = bytes.len();
    assert_eq!(&bytes[len - 6..], b"ARROW1");
    vec![0..512, 512..896, len - 450..len]
}

#[test]
fn flipped_shard_metadata_gives_invalid_shard_never_a_panic() {
    let fx = fixture(Encoding::Raw);
    let m = fx.store.manifest(&fx.version).unwrap();
    let s = &m.shards[SHARD];
    let path = fx.path("shard");
    let good = std::fs::read(&path).unwrap();
    let regions = metadata_regions(&good);
    let decode = |bytes: &[u8]| {
        decode_shard(
            &s.id.to_hex(),
            bytes::Bytes::copy_from_slice(bytes),
            ShardPlace::of(s, LabelLayout::Dataset),
        )
    };
    decode(&good).expect("the undamaged shard decodes");

    // Every byte of every metadata region, two ways, through the shard decoder.
    let mut panics = Vec::new();
    let mut invalid = 0;
    let mut other_errors = Vec::new();
    for region in &regions {
        for at in region.clone() {
            for mask in [0xFFu8, 0x01] {
                let mut bytes = good.clone();
                bytes[at] ^= mask;
                match catch_unwind(AssertUnwindSafe(|| decode(&bytes))) {
                    Err(_) => panics.push((at, mask)),
                    Ok(Err(Error::InvalidShard { id, .. })) => {
                        assert_eq!(id, s.id.to_hex());
                        invalid += 1;
                    }
                    Ok(Err(e)) => other_errors.push((at, mask, e.to_string())),
                    Ok(Ok(_)) => {}
                }
            }
        }
    }
    assert!(
        panics.is_empty(),
        "decode_shard panicked on {} of {} flips, e.g. (offset, mask) {:?}",
        panics.len(),
        regions.iter().map(|r| r.len() * 2).sum::<usize>(),
        &panics[..panics.len().min(20)]
    );
    eprintln!(
        "shard metadata flips: {} regions {:?}, {invalid} detected as InvalidShard",
        regions.len(),
        regions
    );
    assert!(other_errors.is_empty(), "{other_errors:?}");
    // The metadata is a fixed template: every flip in it is detected.
    let flips: usize = regions.iter().map(|r| r.len() * 2).sum();
    assert_eq!(
        invalid, flips,
        "only {invalid} of {flips} flips were detected"
    );

    // A sample through the loader, on the object file itself.
    let len = good.len();
    let picks = [
        0,
        3,
        5,
        regions[0].end - 30,
        regions[0].end - 5,
        regions[1].start + 2,
        regions[1].start + 40,
        len - 10 - 20,
        len - 9,
        len - 7,
        len - 1,
    ];
    let rows = fx.shard_rows();
    for at in picks {
        std::fs::write(&path, &good).unwrap();
        flip_byte(&path, at);
        let got = no_panic("patch", || {
            let ds = Dataset::open(&fx.store, "main")?;
            ds.patch(rows.start).map(|p| p.to_vec())
        });
        match got {
            Err(Error::InvalidShard { id, .. }) => assert_eq!(id, s.id.to_hex()),
            Ok(_) => {}
            Err(e) => panic!("flip at {at}: {e}"),
        }
        // With verification every flip is caught.
        match load(&fx, "shard", true) {
            Err(Error::HashMismatch { .. }) => {}
            other => panic!("flip at {at} with verify_shards: {other:?}"),
        }
    }
    // The magic and trailer flips at least are always caught.
    for at in [0, len - 1] {
        std::fs::write(&path, &good).unwrap();
        flip_byte(&path, at);
        assert!(
            matches!(load(&fx, "shard", false), Err(Error::InvalidShard { .. })),
            "flip at {at}"
        );
    }
}

#[test]
fn truncated_objects_give_size_mismatch() {
    let fx = fixture(Encoding::Raw);
    let path = fx.path("shard");
    let raw = std::fs::metadata(&path).unwrap().len();
    let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    file.set_len(raw - 100).unwrap();
    drop(file);
    for verify_shards in [false, true] {
        match load(&fx, "shard", verify_shards) {
            Err(Error::SizeMismatch {
                id,
                kind,
                expected,
                actual,
            }) => {
                assert_eq!(id, fx.object("shard").to_hex());
                assert_eq!(kind, "shard");
                assert_eq!((expected, actual), (raw, raw - 100));
            }
            other => panic!("verify_shards={verify_shards}: {other:?}"),
        }
    }
    assert_problem(&fx.problems(), &fx.object("shard"), "shard");

    // A truncated table too.
    let fx = fixture(Encoding::Raw);
    let path = fx.path("table:subjects");
    let raw = std::fs::metadata(&path).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(raw / 2)
        .unwrap();
    match Dataset::open(&fx.store, "main") {
        Err(e @ Error::SizeMismatch { .. }) => {
            assert_eq!(
                named(&e),
                Some((
                    fx.object("table:subjects").to_hex().as_str(),
                    "table:subjects"
                ))
            )
        }
        other => panic!("{other:?}"),
    }
    assert_problem(
        &fx.problems(),
        &fx.object("table:subjects"),
        "table:subjects",
    );
}

#[test]
fn missing_objects_give_object_missing() {
    for kind in KINDS {
        let fx = fixture(Encoding::Raw);
        let id = fx.object(kind);
        std::fs::remove_file(fx.path(kind)).unwrap();
        match load(&fx, kind, false) {
            Err(Error::ObjectMissing {
                id: got, kind: k, ..
            }) => {
                assert_eq!(got, id.to_hex());
                assert_eq!(k, kind);
            }
            other => panic!("{kind}: {other:?}"),
        }
        let problems = fx.problems();
        if kind == "manifest" {
            assert!(
                problems.iter().any(|p| p.object == "refs/main"
                    && p.kind == "ref"
                    && p.problem.contains(&id.to_hex())),
                "{problems:?}"
            );
        } else {
            assert_problem(&problems, &id, kind);
        }
    }
}

/// A zstd frame of RLE blocks that decodes to `blocks` × 128 KiB of `b'A'` (4 bytes a block).
fn zstd_bomb(blocks: usize) -> Vec<u8> {
    let mut out = vec![0x28, 0xb5, 0x2f, 0xfd, 0x00, 0x38]; // magic; no size; 128 KiB window
    for k in 0..blocks {
        let last = u32::from(k + 1 == blocks);
        let header = (128u32 << 10 << 3) | (1 << 1) | last; // RLE block of 128 KiB
        out.extend_from_slice(&header.to_le_bytes()[..3]);
        out.push(b'A');
    }
    out
}

#[test]
fn zstd_bomb_frame_is_valid() {
    use std::io::Read;
    let bomb = zstd_bomb(4);
    let mut decoded = Vec::new();
    zstd::stream::Decoder::new(&bomb[..])
        .unwrap()
        .read_to_end(&mut decoded)
        .unwrap();
    assert_eq!(decoded.len(), 4 << 17);
    assert!(decoded.iter().all(|&b| b == b'A'));
}

#[test]
fn zstd_corrupted_objects_are_reported() {
    for kind in KINDS {
        let fx = fixture(Encoding::Zstd);
        let id = fx.object(kind);
        let path = fx.path(kind);
        let len = std::fs::metadata(&path).unwrap().len() as usize;
        flip_byte(&path, len / 2);
        assert_problem(&fx.problems(), &id, kind);
        match load(&fx, kind, false) {
            Err(Error::BadCompression { id: got, .. }) => assert_eq!(got, id.to_hex()),
            Err(e @ (Error::HashMismatch { .. } | Error::SizeMismatch { .. })) => {
                assert_eq!(named(&e), Some((id.to_hex().as_str(), kind)))
            }
            other => panic!("{kind}: {other:?}"),
        }
        // A failed materialization leaves nothing in cache/ or tmp/.
        assert!(
            common::tree(&fx.store.root().join("cache")).is_empty(),
            "{kind}"
        );
        assert!(
            common::tree(&fx.store.root().join("tmp")).is_empty(),
            "{kind}"
        );
    }
}

/// `raw` as one zstd frame of raw blocks whose header declares a window of 2^`window_log` bytes
/// and no content size.
fn zstd_frame_with_window(raw: &[u8], window_log: u8) -> Vec<u8> {
    let mut out = vec![0x28, 0xb5, 0x2f, 0xfd, 0x00, (window_log - 10) << 3];
    let blocks: Vec<&[u8]> = raw.chunks(128 << 10).collect();
    for (k, block) in blocks.iter().enumerate() {
        let last = u32::from(k + 1 == blocks.len());
        let header = ((block.len() as u32) << 3) | last; // a raw block
        out.extend_from_slice(&header.to_le_bytes()[..3]);
        out.extend_from_slice(block);
    }
    out
}

/// A frame declaring a 128 MiB window for an object of a few KB is refused before the decoder
/// allocates it (SPEC.md §7), although its bytes are the object's own.
#[test]
fn zstd_frames_with_oversized_windows_are_refused() {
    for kind in KINDS {
        let fx = fixture(Encoding::Zstd);
        let id = fx.object(kind);
        let raw = zstd::decode_all(&std::fs::read(fx.path(kind)).unwrap()[..]).unwrap();
        let honest = zstd_frame_with_window(&raw, 20);
        std::fs::write(fx.path(kind), &honest).unwrap();
        assert!(
            load(&fx, kind, false).is_ok(),
            "{kind}: a 1 MiB window is fine"
        );
        std::fs::write(fx.path(kind), zstd_frame_with_window(&raw, 27)).unwrap();
        let _ = std::fs::remove_dir_all(fx.store.root().join("cache"));
        match load(&fx, kind, false) {
            Err(Error::BadCompression {
                id: got, reason, ..
            }) => {
                assert_eq!(got, id.to_hex());
                assert!(reason.contains("memory"), "{kind}: {reason}");
            }
            other => panic!("{kind}: {other:?}"),
        }
    }
}

#[test]
fn zstd_decompression_bombs_are_stopped() {
    // 1024 blocks = 128 MiB decoded: over every declared size and the 64 MiB manifest limit.
    let bomb = zstd_bomb(1024);
    for kind in KINDS {
        let fx = fixture(Encoding::Zstd);
        let id = fx.object(kind);
        std::fs::write(fx.path(kind), &bomb).unwrap();
        match load(&fx, kind, false) {
            Err(Error::BadCompression {
                id: got, reason, ..
            }) => {
                assert_eq!(got, id.to_hex());
                assert!(reason.contains("more than"), "{kind}: {reason}");
            }
            other => panic!("{kind}: expected BadCompression, got {other:?}"),
        }
        assert_problem(&fx.problems(), &id, kind);
        assert!(common::tree(&fx.store.root().join("cache")).is_empty());
    }
}

#[test]
fn damaged_zstd_cache_is_caught() {
    let fx = fixture(Encoding::Zstd);
    let e = expected(&hand_made());
    let rows = fx.shard_rows();
    {
        let ds = Dataset::open(&fx.store, "main").unwrap();
        assert_eq!(&ds.patch(rows.start).unwrap()[..], e.patch(rows.start));
    }
    let hex = fx.object("shard").to_hex();
    let cached = fx
        .store
        .root()
        .join("cache")
        .join(&hex[..2])
        .join(&hex[2..]);
    assert!(cached.is_file(), "shard materialized into cache/");
    let len = std::fs::metadata(&cached).unwrap().len() as usize;
    flip_byte(&cached, len / 2);
    // verify flags the damaged copy (and never writes).
    let problems = fx.problems();
    assert!(problems.iter().any(|p| p.kind == "cache"), "{problems:?}");
    // A reader never serves it: the copy is re-hashed, found bad and rebuilt from the object,
    // with or without verify_shards (SPEC.md §2.3).
    for verify in [false, true] {
        flip_byte(&cached, len / 2 + 1);
        let ds = Dataset::open_with(
            &fx.store,
            "main",
            OpenOptions::default().verify_shards(verify),
        )
        .unwrap();
        assert_eq!(&ds.patch(rows.start).unwrap()[..], e.patch(rows.start));
        assert_eq!(&ds.patch(rows.end - 1).unwrap()[..], e.patch(rows.end - 1));
    }
    assert!(fx.store.verify(&NoProgress).unwrap().is_ok());
    let ds = Dataset::open(&fx.store, "main").unwrap();
    assert_eq!(&ds.patch(rows.start).unwrap()[..], e.patch(rows.start));
}
