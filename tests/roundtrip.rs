//! Write versions with `VersionWriter`, open them with `Dataset`, and check that everything comes
//! back exactly as written, in the documented canonical order.

mod common;

use std::collections::BTreeSet;

use common::{expected, hand_made, options, temp_store, write_version, Expected, Input};
use porepatch::format::{PairRow, Split, SubjectStatus, PATCH_BYTES};
use porepatch::procedural::{procedural_subject, write_procedural_version, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::{
    Dataset, Encoding, NoProgress, Normalize, PairSource, RefExpect, Store, VersionId,
};

fn open_ref(store: &Store, id: &VersionId) -> Dataset {
    store.set_ref("main", id, RefExpect::Any).expect("set_ref");
    Dataset::open(store, "main").expect("open")
}

/// Every patch byte and meta field, label index, and the subject/camera/point tables.
fn assert_matches(ds: &Dataset, e: &Expected) {
    assert_eq!(ds.len(), e.len(), "patch count");
    assert_eq!(ds.num_labels(), e.points.len(), "label count");
    for i in 0..e.len() {
        assert_eq!(&ds.patch(i).unwrap()[..], e.patch(i), "pixels of patch {i}");
        let m = ds.meta(i).unwrap();
        let w = e.metas[i];
        assert_eq!(m.label, w.label, "label of patch {i}");
        assert_eq!(m.point_id, w.point_id, "point_id of patch {i}");
        assert_eq!(m.image_id, w.image_id, "image_id of patch {i}");
        assert_eq!(m.x.to_bits(), w.x.to_bits(), "x of patch {i}");
        assert_eq!(m.y.to_bits(), w.y.to_bits(), "y of patch {i}");
        assert_eq!(ds.label_of(i).unwrap(), w.label, "label_of({i})");
    }
    // patches_of: contiguous, consistent with label_of, partitioning 0..len in label order.
    let by_label = e.label_patches();
    let mut next = 0u32;
    for (l, want) in by_label.iter().enumerate() {
        let got: Vec<u32> = ds.patches_of(l as u32).unwrap().collect();
        assert_eq!(got, &want[..], "patches_of({l})");
        for (k, &p) in got.iter().enumerate() {
            assert_eq!(p, next + k as u32, "patches_of({l}) is contiguous");
            assert_eq!(ds.label_of(p as usize).unwrap(), l as u32);
        }
        next += got.len() as u32;
    }
    assert_eq!(next as usize, e.len());
    // labels_in: label_of over any range, one pass; out-of-range ends refused.
    let all: Vec<u32> = (0..e.len()).map(|i| e.metas[i].label).collect();
    let n = e.len();
    for range in [0..n, 0..0, n / 3..n / 3 + 1, n / 4..n - n / 5, n..n] {
        assert_eq!(
            ds.labels_in(range.clone()).unwrap(),
            &all[range.clone()],
            "labels_in({range:?})"
        );
    }
    assert!(ds.labels_in(0..n + 1).is_err());
    assert!(ds.labels_in(n + 1..n + 2).is_err());
    assert_eq!(ds.subjects(), &e.subjects[..], "subjects table");
    assert_eq!(ds.cameras().unwrap(), e.cameras, "cameras table");
    assert_eq!(ds.points().unwrap(), e.points, "points table");
    let st = &ds.manifest().stats;
    let count = |s: SubjectStatus| e.subjects.iter().filter(|r| r.status == s).count() as u64;
    assert_eq!(st.subjects_ok, count(SubjectStatus::Ok));
    assert_eq!(st.subjects_failed, count(SubjectStatus::Failed));
    assert_eq!(st.dense_points, e.points.len() as u64);
    assert_eq!(st.patches_total, e.len() as u64);
    assert_eq!(st.patches_train, e.split_indices(Split::Train).len() as u64);
    assert_eq!(st.patches_test, e.split_indices(Split::Test).len() as u64);
    assert_eq!(
        st.patches_holdout,
        e.split_indices(Split::Holdout).len() as u64
    );
    let mut ids: Vec<String> = e.subjects.iter().map(|s| s.id.clone()).collect();
    ids.sort();
    assert_eq!(ds.manifest().provenance.source.subjects, ids);
}

fn procedural_inputs(spec: &ProceduralSpec) -> Vec<Input> {
    (0..spec.subjects)
        .rev()
        .map(|i| Input::Ok(procedural_subject(spec, i)))
        .collect()
}

fn small_spec() -> ProceduralSpec {
    ProceduralSpec {
        subjects: 3,
        labels_per_subject: 40,
        views: 3,
        test_every: 2,
        seed: 9,
    }
}

/// Every u64 seed fits a canonical manifest: as a decimal string (SPEC.md §5.1), since a JSON
/// number holds integers only up to 2^53 - 1.
#[test]
fn procedural_version_records_a_full_u64_seed() {
    let (_dir, store) = temp_store(Encoding::Raw);
    let spec = ProceduralSpec {
        seed: u64::MAX,
        ..small_spec()
    };
    let id = write_procedural_version(&store, &spec, "big-seed", &NoProgress).unwrap();
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(store.object_path(&id)).unwrap()).unwrap();
    let seed = u64::MAX.to_string();
    assert_eq!(
        json["provenance"]["builder"]["options"]["seed"],
        seed.as_str()
    );
    assert_eq!(json["pair_source"]["seed"], seed.as_str());
    assert!(!Dataset::open(&store, "big-seed").unwrap().is_empty());
}

#[test]
fn hand_made_round_trips_exactly() {
    let (_dir, store) = temp_store(Encoding::Raw);
    let inputs = hand_made();
    let e = expected(&inputs);
    let pairs = vec![
        PairRow {
            patch_a: 0,
            patch_b: 1,
            is_match: true,
        },
        PairRow {
            patch_a: 30,
            patch_b: 2,
            is_match: false,
        },
        PairRow {
            patch_a: 5,
            patch_b: 5,
            is_match: true,
        },
    ];
    let id = write_version(
        &store,
        &inputs,
        options("v1", PairSource::Explicit(pairs.clone())),
        None,
    );
    let ds = open_ref(&store, &id);
    assert_eq!(ds.id(), id);
    assert_matches(&ds, &e);
    assert_eq!(ds.pairs().unwrap(), pairs, "explicit pairs");

    // The hand model itself: subjects sorted by id with the failed one in place.
    let order: Vec<&str> = ds.subjects().iter().map(|s| s.id.as_str()).collect();
    assert_eq!(order, ["alpha", "beta", "delta", "gamma", "zeta"]);
    let delta = &ds.subjects()[2];
    assert_eq!(delta.status, SubjectStatus::Failed);
    assert_eq!(delta.reason.as_deref(), Some("no dense reconstruction"));
    assert_eq!(delta.split, Split::Test);
    assert_eq!(ds.subjects()[0].split, Split::Train, "default split");
    assert!(ds.subjects()[0].reason.is_none());
    // alpha: point ids 3,17,42,900 -> labels 0..4; the (3, 5) tie keeps input order.
    let alpha: Vec<(u32, u64, u32)> = (0..10)
        .map(|i| {
            let m = ds.meta(i).unwrap();
            (m.label, m.point_id, m.image_id)
        })
        .collect();
    assert_eq!(
        alpha,
        [
            (0, 3, 2),
            (0, 3, 5),
            (0, 3, 5),
            (0, 3, 10),
            (1, 17, 2),
            (1, 17, 10),
            (2, 42, 2),
            (2, 42, 5),
            (2, 42, 10),
            (3, 900, 2)
        ]
    );
    // Tie (3, 5): input patches 1 then 9, so x = 100.25 + 1.5 then 100.25 + 13.5.
    assert_eq!(ds.meta(1).unwrap().x, 101.75);
    assert_eq!(ds.meta(2).unwrap().x, 113.75);
    // Cameras: every model with its parameters, sorted by (subject, image_id).
    let cams = ds.cameras().unwrap();
    let models: BTreeSet<(&str, usize)> = cams
        .iter()
        .map(|c| (c.model_name.as_str(), c.params.len()))
        .collect();
    assert!(models.contains(&("OPENCV", 8)));
    assert!(models.contains(&("SIMPLE_PINHOLE", 3)));
    assert!(models.contains(&("RADIAL", 5)));
    let keys: Vec<(String, u32)> = cams
        .iter()
        .map(|c| (c.subject.clone(), c.image_id))
        .collect();
    let mut sorted = keys.clone();
    sorted.sort();
    assert_eq!(keys, sorted);
    assert_eq!(cams[0].subject, "alpha");
    // Shards: one per ok subject, ordered by subject id, labels continuing.
    let shards = &ds.manifest().shards;
    let subj: Vec<&str> = shards.iter().map(|s| s.subject.as_str()).collect();
    assert_eq!(subj, ["alpha", "beta", "gamma", "zeta"]);
    let mut next = 0;
    for s in shards {
        assert_eq!(s.first_label, next);
        next += s.labels;
    }
    assert_eq!(next as usize, ds.num_labels());
}

#[test]
fn procedural_round_trips_with_random_pairs() {
    let spec = small_spec();
    let inputs = procedural_inputs(&spec);
    let e = expected(&inputs);
    let (_dir, store) = temp_store(Encoding::Raw);
    let pairs = PairSource::Random {
        count: 200,
        seed: 5,
    };
    let id = write_version(&store, &inputs, options("v1", pairs.clone()), None);
    let ds = open_ref(&store, &id);
    assert_matches(&ds, &e);

    let got = ds.pairs().unwrap();
    assert_eq!(got.len(), 200);
    let test: BTreeSet<u32> = e.split_indices(Split::Test).into_iter().collect();
    assert!(!test.is_empty());
    for (i, p) in got.iter().enumerate() {
        assert!(
            test.contains(&p.patch_a) && test.contains(&p.patch_b),
            "pair {i} in test split"
        );
        assert_eq!(p.is_match, i % 2 == 0, "pair {i} alternates");
        let same =
            ds.label_of(p.patch_a as usize).unwrap() == ds.label_of(p.patch_b as usize).unwrap();
        assert_eq!(same, p.is_match, "pair {i} label agreement");
        if p.is_match {
            assert_ne!(p.patch_a, p.patch_b, "positive pair {i} uses two patches");
        }
    }
    // Same seed in another store: the same pairs. Another seed: different pairs.
    let (_d2, other) = temp_store(Encoding::Raw);
    let id2 = write_version(&other, &inputs, options("v1", pairs), None);
    assert_eq!(id2, id);
    let id3 = write_version(
        &other,
        &inputs,
        options(
            "v1",
            PairSource::Random {
                count: 200,
                seed: 6,
            },
        ),
        None,
    );
    assert_ne!(id3, id);
    let ds3 = Dataset::open(&other, &id3.to_hex()).unwrap();
    assert_ne!(ds3.pairs().unwrap(), got);
    // No pairs requested: an empty table.
    let id4 = write_version(&other, &inputs, options("v1", PairSource::None), None);
    assert!(Dataset::open(&other, &id4.to_hex())
        .unwrap()
        .pairs()
        .unwrap()
        .is_empty());
}

#[test]
fn views_have_the_right_lengths_and_global_indices() {
    let (_dir, store) = temp_store(Encoding::Raw);
    let inputs = hand_made();
    let e = expected(&inputs);
    let id = write_version(&store, &inputs, options("v1", PairSource::None), None);
    let ds = open_ref(&store, &id);

    let all: Vec<u32> = (0..e.len() as u32).collect();
    let cases = [
        ("all", ds.all(), all),
        ("train", ds.train(), e.split_indices(Split::Train)),
        ("test", ds.test(), e.split_indices(Split::Test)),
        (
            "holdout",
            ds.split(Split::Holdout),
            e.split_indices(Split::Holdout),
        ),
    ];
    for (name, view, want) in &cases {
        assert_eq!(view.len(), want.len(), "{name} length");
        assert_eq!(view.is_empty(), want.is_empty());
        assert_eq!(&view.indices().collect::<Vec<_>>(), want, "{name} indices");
        for (j, &g) in want.iter().enumerate() {
            assert_eq!(view.global(j).unwrap(), g, "{name}.global({j})");
            assert_eq!(&view.patch(j).unwrap()[..], e.patch(g as usize));
        }
        assert!(view.global(want.len()).is_err(), "{name}.global(len)");
        // Gathers through the view use local indices.
        let local: Vec<u32> = (0..want.len() as u32).rev().collect();
        let mut out = vec![0u8; local.len() * PATCH_BYTES];
        view.gather(&local, &mut out).unwrap();
        for (k, &j) in local.iter().enumerate() {
            let g = want[j as usize] as usize;
            assert_eq!(&out[k * PATCH_BYTES..(k + 1) * PATCH_BYTES], e.patch(g));
        }
        let mut f = vec![0f32; local.len() * 32 * 32];
        view.gather_f32(&local, 32, Normalize::Unit, &mut f)
            .unwrap();
        for (k, &j) in local.iter().enumerate() {
            let g = want[j as usize] as usize;
            let want = common::reference_f32(e.patch(g), 32, Normalize::Unit);
            common::assert_close(&f[k * 1024..(k + 1) * 1024], &want, 0.0, "view gather_f32");
        }
    }
    // train = alpha + zeta: two ranges with beta/gamma between them.
    assert_eq!(ds.train().ranges().len(), 2);
    assert_eq!(ds.split(Split::Train).len(), 14);
    assert_eq!(ds.test().len(), 13);
    assert_eq!(ds.split(Split::Holdout).len(), 6);
    // Label ranges of a view: the labels of alpha (0..4) and zeta (11..13).
    assert_eq!(ds.train().label_ranges().unwrap(), vec![0..4, 11..13]);

    for (id, range) in &e.ranges {
        let view = ds.subject(id).expect("subject view");
        assert_eq!(view.len(), range.len(), "subject {id} length");
        let got: Vec<usize> = view.indices().map(|i| i as usize).collect();
        assert_eq!(
            got,
            range.clone().collect::<Vec<_>>(),
            "subject {id} indices"
        );
    }
    assert!(
        ds.subject("delta").unwrap().is_empty(),
        "failed subject has no patches"
    );
    assert!(ds.subject("nobody").is_none());
}

#[test]
fn label_ranges_of_a_failed_subject_view_are_empty() {
    // A failed subject's view holds no patches, so it spans no labels; asking must not panic or
    // fail. "aaa" sorts first (patch range 0..0), "zzz" last (range len..len).
    let (_dir, store) = temp_store(Encoding::Raw);
    let mut inputs = hand_made();
    for id in ["aaa", "zzz"] {
        inputs.push(Input::Failed {
            id: id.into(),
            split: Split::Train,
            reason: "missing".into(),
        });
    }
    let id = write_version(&store, &inputs, options("v1", PairSource::None), None);
    let ds = open_ref(&store, &id);
    for name in ["aaa", "delta", "zzz"] {
        let view = ds.subject(name).unwrap();
        assert!(view.is_empty());
        let got = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| view.label_ranges()));
        match got {
            Ok(Ok(ranges)) => assert!(
                ranges.iter().all(|r| r.is_empty()),
                "{name}: {ranges:?} should span no labels"
            ),
            Ok(Err(e)) => panic!("label_ranges of failed subject {name} errored: {e}"),
            Err(_) => panic!("label_ranges of failed subject {name} panicked"),
        }
    }
}

#[test]
fn gather_matches_patch_by_patch() {
    let spec = small_spec();
    let inputs = procedural_inputs(&spec);
    let e = expected(&inputs);
    let (_dir, store) = temp_store(Encoding::Raw);
    let id = write_version(&store, &inputs, options("v1", PairSource::None), None);
    let ds = open_ref(&store, &id);
    let mut rng = SplitMix64::new(77);
    // Enough indices to span several parallel chunks, with duplicates.
    let idx: Vec<u32> = (0..300).map(|_| rng.below(e.len() as u64) as u32).collect();
    let mut idx = idx;
    idx.extend_from_slice(&[0, 0, e.len() as u32 - 1, 0]);
    let mut out = vec![0u8; idx.len() * PATCH_BYTES];
    ds.gather(&idx, &mut out).unwrap();
    for (k, &i) in idx.iter().enumerate() {
        assert_eq!(
            &out[k * PATCH_BYTES..(k + 1) * PATCH_BYTES],
            e.patch(i as usize),
            "slot {k}"
        );
    }
    let mut empty: [u8; 0] = [];
    ds.gather(&[], &mut empty).unwrap();
}

#[test]
fn gather_f32_matches_reference() {
    let (_dir, store) = temp_store(Encoding::Raw);
    let inputs = hand_made();
    let e = expected(&inputs);
    let id = write_version(&store, &inputs, options("v1", PairSource::None), None);
    let ds = open_ref(&store, &id);
    let mut idx: Vec<u32> = (0..e.len() as u32).collect();
    idx.extend_from_slice(&[3, 3, 9, 0]);
    // Patch 9 of alpha (point 900) is the constant one.
    assert!(e.patch(9).iter().all(|&p| p == 128));
    for size in [64usize, 32] {
        for normalize in [Normalize::None, Normalize::Unit, Normalize::PerPatch] {
            let per = size * size;
            let mut out = vec![f32::NAN; idx.len() * per];
            ds.gather_f32(&idx, size, normalize, &mut out).unwrap();
            let tol = if normalize == Normalize::PerPatch {
                1e-5
            } else {
                0.0
            };
            for (k, &i) in idx.iter().enumerate() {
                let want = common::reference_f32(e.patch(i as usize), size, normalize);
                let got = &out[k * per..(k + 1) * per];
                common::assert_close(got, &want, tol, &format!("{size} {normalize:?} slot {k}"));
                if normalize == Normalize::PerPatch && i != 9 {
                    let n = per as f64;
                    let mean = got.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
                    let var = got
                        .iter()
                        .map(|&v| (f64::from(v) - mean).powi(2))
                        .sum::<f64>()
                        / n;
                    assert!(
                        mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-3,
                        "{mean} {var}"
                    );
                }
            }
            if normalize == Normalize::PerPatch {
                let k = idx.iter().position(|&i| i == 9).unwrap();
                assert!(
                    out[k * per..(k + 1) * per].iter().all(|&v| v == 0.0),
                    "constant patch"
                );
            }
        }
    }
    // 32x32 really is the 2x2 mean: spot-check one value by hand.
    let p = e.patch(4);
    let mut out = vec![0f32; 1024];
    ds.gather_f32(&[4], 32, Normalize::None, &mut out).unwrap();
    let manual = (f32::from(p[64 * 10 + 6])
        + f32::from(p[64 * 10 + 7])
        + f32::from(p[64 * 11 + 6])
        + f32::from(p[64 * 11 + 7]))
        / 4.0;
    assert_eq!(out[32 * 5 + 3], manual);
}

#[test]
fn zstd_store_gives_identical_ids_and_data() {
    let spec = small_spec();
    let mut inputs = procedural_inputs(&spec);
    inputs.extend(hand_made());
    let e = expected(&inputs);
    let pairs = PairSource::Random { count: 50, seed: 3 };
    let (_d1, raw) = temp_store(Encoding::Raw);
    let (_d2, zst) = temp_store(Encoding::Zstd);
    assert_eq!(zst.encoding(), Encoding::Zstd);
    let raw_id = write_version(&raw, &inputs, options("v1", pairs.clone()), None);
    let zst_id = write_version(
        &zst,
        &inputs,
        options("v1", pairs),
        Some(64 * PATCH_BYTES as u64),
    );
    let zst_id_default = write_version(
        &zst,
        &inputs,
        options("v1", PairSource::Random { count: 50, seed: 3 }),
        None,
    );
    assert_eq!(
        zst_id_default, raw_id,
        "same version id in raw and zstd stores"
    );
    assert_ne!(
        zst_id, raw_id,
        "the shard cap changes the layout, hence the id"
    );
    let manifest = raw.manifest(&raw_id).unwrap();
    assert_eq!(zst.manifest(&zst_id_default).unwrap(), manifest);

    // Every object of the zstd store is a zstd frame decoding to the raw store's bytes.
    let mut objs = manifest.objects();
    objs.push(porepatch::format::manifest::ObjectRef {
        id: raw_id,
        kind: porepatch::format::ObjectKind::Manifest,
        raw_size: std::fs::metadata(raw.object_path(&raw_id)).unwrap().len(),
    });
    for obj in &objs {
        let raw_bytes = std::fs::read(raw.object_path(&obj.id)).unwrap();
        let frame = std::fs::read(zst.object_path(&obj.id)).unwrap();
        assert_eq!(
            &frame[..4],
            &[0x28, 0xb5, 0x2f, 0xfd],
            "{} is a zstd frame",
            obj.id
        );
        assert_eq!(zstd::decode_all(&frame[..]).unwrap(), raw_bytes);
        assert_eq!(raw_bytes.len() as u64, obj.raw_size);
    }

    let cache = zst.root().join("cache");
    let cached = || common::tree(&cache);
    assert!(cached().is_empty(), "nothing materialized before reading");
    zst.set_ref("main", &zst_id_default, RefExpect::Any)
        .unwrap();
    let ds = Dataset::open(&zst, "main").unwrap();
    assert!(cached().is_empty(), "opening maps no shard");
    assert_matches(&ds, &e);
    assert_eq!(
        ds.pairs().unwrap(),
        Dataset::open(&raw, &raw_id.to_hex())
            .unwrap()
            .pairs()
            .unwrap()
    );
    // Every shard was materialized into cache/, byte-identical to the raw object.
    let tree = cached();
    assert_eq!(tree.len(), manifest.shards.len());
    for s in &manifest.shards {
        let hex = s.id.to_hex();
        let rel = std::path::Path::new(&hex[..2]).join(&hex[2..]);
        assert_eq!(
            tree[&rel],
            std::fs::read(raw.object_path(&s.id)).unwrap(),
            "cache/{hex}"
        );
    }
    // A second open reads the cache (same data) and the store still verifies.
    let again = Dataset::open_with(
        &zst,
        "main",
        porepatch::OpenOptions::default().verify_shards(true),
    )
    .unwrap();
    assert_matches(&again, &e);
    let report = zst.verify(&porepatch::NoProgress).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    // The split-shard version reads the same too.
    let split = Dataset::open(&zst, &zst_id.to_hex()).unwrap();
    assert!(split.num_shards() > ds.num_shards());
    assert_matches(&split, &e);
}

#[test]
fn small_shard_cap_splits_subjects_at_label_boundaries() {
    let spec = small_spec();
    let mut inputs = procedural_inputs(&spec);
    inputs.extend(hand_made());
    let e = expected(&inputs);
    let (_dir, store) = temp_store(Encoding::Raw);
    let whole = write_version(&store, &inputs, options("v1", PairSource::None), None);
    // 8 patches per shard at most, unless one label alone is bigger.
    let cap = 8 * PATCH_BYTES as u64;
    let split_id = write_version(&store, &inputs, options("v1", PairSource::None), Some(cap));
    let ds_whole = Dataset::open(&store, &whole.to_hex()).unwrap();
    let ds = Dataset::open(&store, &split_id.to_hex()).unwrap();
    assert_matches(&ds, &e);
    assert_eq!(ds.points().unwrap(), ds_whole.points().unwrap());
    assert_eq!(ds.cameras().unwrap(), ds_whole.cameras().unwrap());
    assert_eq!(ds.subjects(), ds_whole.subjects());

    let shards = &ds.manifest().shards;
    assert_eq!(ds.num_shards(), shards.len());
    assert_eq!(
        ds_whole.num_shards(),
        e.subjects.iter().filter(|s| s.n_patches > 0).count()
    );
    for s in &e.subjects {
        let n = shards.iter().filter(|r| r.subject == s.id).count();
        if s.n_patches > 8 {
            assert!(
                n >= 2,
                "subject {} ({} patches) in {n} shards",
                s.id,
                s.n_patches
            );
        }
    }
    let mut start = 0u64;
    let mut next_label = 0u64;
    for (k, s) in shards.iter().enumerate() {
        assert_eq!(s.first_label, next_label);
        let labels = s.first_label..s.first_label + s.labels;
        // Each label of the shard lies wholly inside the shard's row range.
        let mut rows = 0;
        for l in labels.clone() {
            let p = ds.patches_of(l as u32).unwrap();
            assert!(
                u64::from(p.start) >= start && u64::from(p.end) <= start + s.rows,
                "label {l} split"
            );
            rows += p.len() as u64;
        }
        assert_eq!(
            rows, s.rows,
            "shard {k} rows are exactly its labels' patches"
        );
        assert!(
            s.rows <= 8 || s.labels == 1,
            "shard {k} over the cap with {} labels",
            s.labels
        );
        // Shard pixels are the concatenated patches of its range.
        let bytes = ds.shard_pixels(k).unwrap();
        assert_eq!(
            bytes,
            &e.pixels[start as usize * PATCH_BYTES..(start + s.rows) as usize * PATCH_BYTES]
        );
        start += s.rows;
        next_label += s.labels;
    }
    assert_eq!(start as usize, e.len());
    // Shards are distinct objects in the store.
    let ids: BTreeSet<_> = shards.iter().map(|s| s.id).collect();
    assert_eq!(ids.len(), shards.len());
    assert!(ids.iter().all(|id| store.contains(id)));
}

#[test]
fn index_is_at_most_20_bytes_per_patch() {
    let spec = ProceduralSpec {
        subjects: 3,
        labels_per_subject: 120,
        views: 4,
        test_every: 3,
        seed: 2,
    };
    let inputs = procedural_inputs(&spec);
    let (_dir, store) = temp_store(Encoding::Raw);
    let id = write_version(&store, &inputs, options("v1", PairSource::None), None);
    let ds = open_ref(&store, &id);
    assert_eq!(ds.len(), 3 * 120 * 4);
    assert!(ds.index_bytes() > 0);
    assert!(
        ds.index_bytes() <= 20 * ds.len(),
        "index {} bytes for {} patches",
        ds.index_bytes(),
        ds.len()
    );
    // Reading patches maps shards but does not grow the index.
    let before = ds.index_bytes();
    for i in (0..ds.len()).step_by(97) {
        ds.patch(i).unwrap();
    }
    assert_eq!(ds.index_bytes(), before);
}

#[test]
fn dataset_is_send_sync_and_shared_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Dataset>();
    assert_send_sync::<porepatch::View<'static>>();

    let spec = small_spec();
    let mut inputs = procedural_inputs(&spec);
    inputs.extend(hand_made());
    let e = expected(&inputs);
    let (_dir, store) = temp_store(Encoding::Raw);
    let id = write_version(
        &store,
        &inputs,
        options("v1", PairSource::None),
        Some(16 * PATCH_BYTES as u64),
    );
    let ds = open_ref(&store, &id);
    let n = ds.len();
    // No shard is mapped yet: the threads race to map them.
    std::thread::scope(|scope| {
        for t in 0..4u64 {
            let (ds, e) = (&ds, &e);
            scope.spawn(move || {
                let mut rng = SplitMix64::new(t);
                for k in 0..n {
                    let i = if t % 2 == 0 {
                        (k + t as usize * 37) % n
                    } else {
                        n - 1 - k
                    };
                    assert_eq!(
                        &ds.patch(i).unwrap()[..],
                        e.patch(i),
                        "thread {t} patch {i}"
                    );
                    assert_eq!(ds.meta(i).unwrap().label, e.metas[i].label);
                }
                let idx: Vec<u32> = (0..100).map(|_| rng.below(n as u64) as u32).collect();
                let mut out = vec![0u8; idx.len() * PATCH_BYTES];
                ds.gather(&idx, &mut out).unwrap();
                for (k, &i) in idx.iter().enumerate() {
                    assert_eq!(
                        &out[k * PATCH_BYTES..(k + 1) * PATCH_BYTES],
                        e.patch(i as usize)
                    );
                }
            });
        }
    });
}
