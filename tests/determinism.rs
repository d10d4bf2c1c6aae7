//! Output depends only on the set of subjects and the commit options: not on the order subjects
//! are added, nor on the number of threads.

mod common;

use common::{hand_made, options, temp_store, tree, write_version, Input};
use porepatch::format::manifest::created_now;
use porepatch::format::PATCH_BYTES;
use porepatch::procedural::{procedural_subject, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::{CommitOptions, Dataset, Encoding, Error, PairSource, Store, VersionId};

fn inputs() -> Vec<Input> {
    let spec = ProceduralSpec {
        subjects: 4,
        labels_per_subject: 30,
        views: 3,
        test_every: 2,
        seed: 21,
    };
    let mut v: Vec<Input> = (0..spec.subjects)
        .map(|i| Input::Ok(procedural_subject(&spec, i)))
        .collect();
    v.extend(hand_made());
    v
}

fn shuffled(mut v: Vec<Input>, seed: u64) -> Vec<Input> {
    let mut rng = SplitMix64::new(seed);
    for i in (1..v.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        v.swap(i, j);
    }
    v
}

fn opts() -> CommitOptions {
    options("v1", PairSource::Random { count: 64, seed: 8 })
}

/// Commits `inputs` into a fresh store of `encoding` on a rayon pool of `threads` threads.
fn build(
    inputs: &[Input],
    threads: usize,
    encoding: Encoding,
) -> (tempfile::TempDir, Store, VersionId) {
    let (dir, store) = temp_store(encoding);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    // A small shard cap gives many shards, written in parallel.
    let id = pool.install(|| write_version(&store, inputs, opts(), Some(8 * PATCH_BYTES as u64)));
    (dir, store, id)
}

#[test]
fn order_and_thread_count_do_not_change_bytes() {
    for encoding in [Encoding::Raw, Encoding::Zstd] {
        let base = inputs();
        let (_d1, s1, id1) = build(&base, 1, encoding);
        let (_d2, s2, id2) = build(&shuffled(base.clone(), 1), 2, encoding);
        let mut reversed = base.clone();
        reversed.reverse();
        let (_d3, s3, id3) = build(&reversed, 2, encoding);
        assert_eq!(id1, id2, "{encoding:?}: shuffled input on 2 threads");
        assert_eq!(id1, id3, "{encoding:?}: reversed input on 2 threads");
        let t1 = tree(&s1.root().join("objects"));
        assert!(t1.len() > 10, "many objects: {}", t1.len());
        assert_eq!(
            t1,
            tree(&s2.root().join("objects")),
            "{encoding:?}: object files"
        );
        assert_eq!(
            t1,
            tree(&s3.root().join("objects")),
            "{encoding:?}: object files"
        );
        // The version is really the data it claims to be (not, say, empty in both).
        let ds = Dataset::open(&s2, &id2.to_hex()).unwrap();
        assert_eq!(ds.len(), 4 * 30 * 3 + 33);
        assert_eq!(ds.pairs().unwrap().len(), 64);
    }
}

#[test]
fn different_content_gives_different_ids() {
    let base = inputs();
    let (_d1, _s1, id1) = build(&base, 2, Encoding::Raw);
    // One pixel of one patch differs.
    let mut changed = base.clone();
    if let Input::Ok(s) = &mut changed[0] {
        s.pixels[100] ^= 1;
    }
    let (_d2, _s2, id2) = build(&changed, 2, Encoding::Raw);
    assert_ne!(id1, id2);
    // Another pair seed changes only the pairs table.
    let (_d3, store) = temp_store(Encoding::Raw);
    let a = write_version(&store, &base, opts(), None);
    let b = write_version(
        &store,
        &base,
        options("v1", PairSource::Random { count: 64, seed: 9 }),
        None,
    );
    assert_ne!(a, b);
    let (ma, mb) = (store.manifest(&a).unwrap(), store.manifest(&b).unwrap());
    assert_eq!(ma.shards, mb.shards);
    assert_eq!(ma.tables.points, mb.tables.points);
    assert_ne!(ma.tables.pairs.id, mb.tables.pairs.id);
}

#[test]
fn created_comes_from_commit_options() {
    let base = inputs();
    let (_d, store) = temp_store(Encoding::Raw);
    let a = write_version(&store, &base, opts(), None);
    let mut later = opts();
    later.created = Some("2030-01-01T00:00:00Z".into());
    let b = write_version(&store, &base, later, None);
    let (ma, mb) = (store.manifest(&a).unwrap(), store.manifest(&b).unwrap());
    assert_eq!(ma.created, common::CREATED);
    assert_eq!(mb.created, "2030-01-01T00:00:00Z");
    assert_ne!(a, b, "created is part of the manifest, hence of the id");
    assert_eq!(ma.shards, mb.shards, "but no data object changes");
    assert_eq!(ma.tables, mb.tables);
    // Committing the same thing twice gives the same id.
    assert_eq!(write_version(&store, &base, opts(), None), a);
}

/// The only test touching the process environment (env vars are process-global and tests run
/// in parallel threads; every other commit in this file passes `created` explicitly).
#[test]
fn source_date_epoch_fixes_created() {
    let saved = std::env::var_os("SOURCE_DATE_EPOCH");
    std::env::set_var("SOURCE_DATE_EPOCH", "1700000000");
    assert_eq!(created_now().unwrap(), "2023-11-14T22:13:20Z");
    std::env::set_var("SOURCE_DATE_EPOCH", "0");
    assert_eq!(created_now().unwrap(), "1970-01-01T00:00:00Z");
    std::env::set_var("SOURCE_DATE_EPOCH", " 86400\n");
    assert_eq!(created_now().unwrap(), "1970-01-02T00:00:00Z");

    // A commit without `created` records SOURCE_DATE_EPOCH, so two commits agree.
    std::env::set_var("SOURCE_DATE_EPOCH", "1700000000");
    let base = vec![hand_made().remove(1)];
    let (_d, store) = temp_store(Encoding::Raw);
    let mut o = opts();
    o.created = None;
    let a = write_version(&store, &base, o.clone(), None);
    let b = write_version(&store, &base, o.clone(), None);
    assert_eq!(a, b);
    assert_eq!(store.manifest(&a).unwrap().created, "2023-11-14T22:13:20Z");

    for bad in ["yesterday", "-5", "1.5", ""] {
        std::env::set_var("SOURCE_DATE_EPOCH", bad);
        match created_now() {
            Err(Error::InvalidInput { what, .. }) => assert!(what.contains("SOURCE_DATE_EPOCH")),
            other => panic!("SOURCE_DATE_EPOCH={bad:?}: {other:?}"),
        }
        let mut w = porepatch::VersionWriter::new(&store).unwrap();
        common::add_all(&mut w, &base);
        assert!(matches!(
            w.commit(o.clone(), &porepatch::NoProgress),
            Err(Error::InvalidInput { .. })
        ));
    }

    std::env::remove_var("SOURCE_DATE_EPOCH");
    let now = created_now().unwrap();
    let parsed = humantime::parse_rfc3339(&now).expect("RFC 3339");
    let age = std::time::SystemTime::now()
        .duration_since(parsed)
        .unwrap_or_default();
    assert!(age.as_secs() < 120, "created_now() = {now} is not now");
    assert!(now.ends_with('Z') && now.len() == 20, "{now}");

    match saved {
        Some(v) => std::env::set_var("SOURCE_DATE_EPOCH", v),
        None => std::env::remove_var("SOURCE_DATE_EPOCH"),
    }
}
