//! Property tests: random small subjects round-trip with a consistent label index, and gathers
//! equal patch-by-patch reads.

mod common;

use common::{expected, options, temp_store, write_version, Input};
use porepatch::format::PATCH_BYTES;
use porepatch::rng::SplitMix64;
use porepatch::writer::{PatchInput, PointInput};
use porepatch::{Dataset, Encoding, Normalize, PairSource, RefExpect, SubjectInput};
use proptest::prelude::*;

/// Shape of one random subject: number of points and a seed for everything else.
fn subject_shape() -> impl Strategy<Value = (usize, u64)> {
    (1usize..8, any::<u64>())
}

/// A random subject: point ids random and unique, 1..=5 patches per point, random image ids
/// (repeats included, so (label, image_id) ties occur), patches in shuffled order.
fn random_subject(index: usize, points: usize, seed: u64) -> SubjectInput {
    let mut rng = SplitMix64::new(seed);
    let mut ids = std::collections::BTreeSet::new();
    while ids.len() < points {
        ids.insert(rng.below(1_000_000));
    }
    let ids: Vec<u64> = ids.into_iter().collect();
    let mut patches = Vec::new();
    for &pid in &ids {
        for _ in 0..1 + rng.below(5) {
            patches.push(PatchInput {
                point_id: pid,
                image_id: rng.below(6) as u32,
                x: rng.below(100_000) as f32 / 16.0,
                y: rng.below(100_000) as f32 / 16.0,
            });
        }
    }
    for i in (1..patches.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        patches.swap(i, j);
    }
    let mut point_list: Vec<PointInput> = ids.iter().map(|&p| common::point(p)).collect();
    for i in (1..point_list.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        point_list.swap(i, j);
    }
    let mut pixels = common::pixels(rng.next_u64(), patches.len());
    // Now and then a constant patch (per-patch normalization's special case).
    if rng.below(3) == 0 {
        pixels[..PATCH_BYTES].fill(rng.below(256) as u8);
    }
    SubjectInput {
        id: format!("subj-{index}"),
        split: Some(match rng.below(3) {
            0 => porepatch::format::Split::Train,
            1 => porepatch::format::Split::Test,
            _ => porepatch::format::Split::Holdout,
        }),
        cameras: Vec::new(),
        points: point_list,
        patches,
        pixels,
    }
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 20,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn label_index_is_consistent(
        shapes in prop::collection::vec(subject_shape(), 1..4),
        shard_patches in prop::option::of(1u64..6),
    ) {
        let mut inputs: Vec<Input> = shapes
            .iter()
            .enumerate()
            .map(|(i, &(n, seed))| Input::Ok(random_subject(i, n, seed)))
            .collect();
        inputs.reverse();
        let e = expected(&inputs);
        let (_dir, store) = temp_store(Encoding::Raw);
        let id = write_version(
            &store,
            &inputs,
            options("p", PairSource::None),
            shard_patches.map(|n| n * PATCH_BYTES as u64),
        );
        store.set_ref("main", &id, RefExpect::Any).unwrap();
        let ds = Dataset::open(&store, "main").unwrap();
        prop_assert_eq!(ds.len(), e.len());
        prop_assert_eq!(ds.num_labels(), e.points.len());
        // patches_of ranges partition 0..len, in label order.
        let mut next = 0u32;
        for l in 0..ds.num_labels() as u32 {
            let p = ds.patches_of(l).unwrap();
            prop_assert!(!p.is_empty(), "label {} has no patch", l);
            for (k, i) in p.clone().enumerate() {
                prop_assert_eq!(i, next + k as u32);
            }
            next += p.len() as u32;
        }
        prop_assert_eq!(next as usize, ds.len());
        for i in 0..ds.len() {
            let label = ds.label_of(i).unwrap();
            prop_assert!(ds.patches_of(label).unwrap().contains(&(i as u32)));
            let m = ds.meta(i).unwrap();
            prop_assert_eq!(m.label, label, "meta.label of patch {}", i);
            prop_assert_eq!(m, e.metas[i]);
            prop_assert_eq!(&ds.patch(i).unwrap()[..], e.patch(i));
        }
        prop_assert_eq!(ds.points().unwrap(), e.points);
        prop_assert!(ds.label_of(ds.len()).is_err());
        prop_assert!(ds.patches_of(ds.num_labels() as u32).is_err());
    }

    #[test]
    fn gathers_equal_patch_reads(
        shapes in prop::collection::vec(subject_shape(), 1..3),
        picks in prop::collection::vec(any::<u32>(), 0..150),
        size in prop::sample::select(vec![64usize, 32]),
        normalize in prop::sample::select(vec![Normalize::None, Normalize::Unit, Normalize::PerPatch]),
    ) {
        let inputs: Vec<Input> = shapes
            .iter()
            .enumerate()
            .map(|(i, &(n, seed))| Input::Ok(random_subject(i, n, seed)))
            .collect();
        let e = expected(&inputs);
        let (_dir, store) = temp_store(Encoding::Raw);
        let id = write_version(&store, &inputs, options("p", PairSource::None), Some(3 * PATCH_BYTES as u64));
        let ds = Dataset::open(&store, &id.to_hex()).unwrap();
        // Random indices with duplicates (the modulus folds many picks together).
        let idx: Vec<u32> = picks.iter().map(|&p| p % ds.len() as u32).collect();
        let mut out = vec![0u8; idx.len() * PATCH_BYTES];
        ds.gather(&idx, &mut out).unwrap();
        let mut want = Vec::with_capacity(out.len());
        for &i in &idx {
            want.extend_from_slice(ds.patch(i as usize).unwrap());
        }
        prop_assert_eq!(&out, &want);

        let per = size * size;
        let mut f = vec![f32::NAN; idx.len() * per];
        ds.gather_f32(&idx, size, normalize, &mut f).unwrap();
        let tol = if normalize == Normalize::PerPatch { 1e-5 } else { 0.0 };
        for (k, &i) in idx.iter().enumerate() {
            let reference = common::reference_f32(e.patch(i as usize), size, normalize);
            let got = &f[k * per..(k + 1) * per];
            for (g, w) in got.iter().zip(&reference) {
                if tol == 0.0 {
                    prop_assert_eq!(g.to_bits(), w.to_bits(), "slot {} patch {}", k, i);
                } else {
                    prop_assert!((g - w).abs() <= tol, "slot {} patch {}: {} vs {}", k, i, g, w);
                }
            }
        }
        // An index past the end fails the whole gather.
        let mut bad = idx.clone();
        bad.push(ds.len() as u32);
        let mut out = vec![0u8; bad.len() * PATCH_BYTES];
        prop_assert!(ds.gather(&bad, &mut out).is_err());
    }
}
