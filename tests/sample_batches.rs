//! Point batch sampler: batch structure, eligibility and skipped labels, determinism, epoch
//! variation, restarts, rank partitions, HyNet's without-replacement epochs, HardNet's
//! with-replacement draws, geometric filling, typed errors, and an independent
//! reimplementation of the documented algorithms.

mod common;

use std::collections::{BTreeMap, BTreeSet, HashSet};

use common::{subject, temp_store, write_ref, Input};
use porepatch::format::Split;
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::sample::{
    Batch, GeometricConfig, GeometricNegatives, PointBatchSampler, SamplerConfig, SamplerMode,
};
use porepatch::{Dataset, Encoding, NoProgress, PairSource, Store, View};

/// Two train subjects and a test subject; point p has 1–7 patches over 8 images, every fifth
/// point repeats its first image, so some labels have < 2 (or < 3) distinct images.
fn store() -> (tempfile::TempDir, Store) {
    let (dir, store) = temp_store(Encoding::Raw);
    let mut inputs = Vec::new();
    for (s, (id, split)) in [("a", Split::Train), ("b", Split::Train), ("z", Split::Test)]
        .into_iter()
        .enumerate()
    {
        let mut rng = SplitMix64::new(100 + s as u64);
        let points: Vec<u64> = (1..=70).collect();
        let mut patches = Vec::new();
        for &p in &points {
            let n = 1 + rng.below(7) as u32;
            for i in 0..n {
                let mut image = 1 + (i + p as u32) % 8;
                if p % 5 == 0 && i == 1 {
                    image = 1 + p as u32 % 8; // same image as patch 0
                }
                patches.push((p, image));
            }
        }
        inputs.push(Input::Ok(subject(
            id,
            Some(split),
            Vec::new(),
            &points,
            &patches,
            s as u64,
        )));
    }
    write_ref(&store, "v", &inputs, PairSource::None);
    (dir, store)
}

/// Per train label: its patches' image ids.
fn label_images(view: &View<'_>) -> BTreeMap<u32, Vec<u32>> {
    let ds = view.dataset();
    let mut out: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
    for i in view.indices() {
        let m = ds.meta(i as usize).unwrap();
        out.entry(m.label).or_default().push(m.image_id);
    }
    out
}

fn distinct(images: &[u32]) -> usize {
    images.iter().collect::<BTreeSet<_>>().len()
}

/// Capacity by brute force: the largest t with Σ_m min(c_m, t) ≥ k·t.
fn capacity(images: &[u32], k: usize) -> usize {
    let mut counts: BTreeMap<u32, usize> = BTreeMap::new();
    for &m in images {
        *counts.entry(m).or_default() += 1;
    }
    (0..=images.len())
        .rev()
        .find(|&t| counts.values().map(|&c| c.min(t)).sum::<usize>() >= k * t)
        .unwrap()
}

fn config(b: usize, k: usize, mode: SamplerMode) -> SamplerConfig {
    SamplerConfig {
        labels_per_batch: b,
        patches_per_label: k,
        mode,
        seed: 77,
        ..SamplerConfig::default()
    }
}

fn epoch(s: &PointBatchSampler, e: u64) -> Vec<Batch> {
    s.epoch(e).collect::<porepatch::Result<_>>().unwrap()
}

fn check_structure(ds: &Dataset, batch: &Batch, b: usize, k: usize, eligible: &HashSet<u32>) {
    assert_eq!(batch.labels.len(), b);
    assert_eq!(batch.indices.len(), b * k);
    assert_eq!(
        batch.labels.iter().collect::<HashSet<_>>().len(),
        b,
        "distinct labels"
    );
    for (i, &label) in batch.labels.iter().enumerate() {
        assert!(eligible.contains(&label), "label {label} is eligible");
        let mut images = HashSet::new();
        for j in 0..k {
            let p = batch.indices[j * b + i] as usize;
            assert_eq!(ds.label_of(p).unwrap(), label);
            assert!(
                images.insert(ds.meta(p).unwrap().image_id),
                "distinct images"
            );
        }
    }
}

#[test]
fn batches_have_distinct_labels_and_images_and_skip_short_labels() {
    let (_dir, store) = store();
    let ds = Dataset::open(&store, "v").unwrap();
    let train = ds.train();
    let images = label_images(&train);
    for k in [2usize, 3] {
        let eligible: Vec<u32> = images
            .iter()
            .filter(|(_, im)| distinct(im) >= k)
            .map(|(&l, _)| l)
            .collect();
        let skipped = images.len() - eligible.len();
        assert!(skipped > 5, "the fixture skips labels: {skipped}");
        let set: HashSet<u32> = eligible.iter().copied().collect();
        for mode in [SamplerMode::HyNet, SamplerMode::HardNet] {
            let s = PointBatchSampler::new(&train, config(8, k, mode)).unwrap();
            assert_eq!(s.skipped_labels(), skipped);
            assert_eq!(s.eligible_labels(), &eligible[..]);
            assert!(s.batches_per_epoch() > 0);
            for e in 0..2 {
                let batches = epoch(&s, e);
                assert_eq!(batches.len(), s.batches_per_epoch());
                for (step, batch) in batches.iter().enumerate() {
                    assert_eq!((batch.epoch, batch.step), (e, step));
                    check_structure(&ds, batch, 8, k, &set);
                }
            }
        }
    }
}

#[test]
fn deterministic_per_seed_and_varying_across_epochs() {
    let (_dir, store) = store();
    let ds = Dataset::open(&store, "v").unwrap();
    let train = ds.train();
    for mode in [SamplerMode::HyNet, SamplerMode::HardNet] {
        let a = PointBatchSampler::new(&train, config(8, 2, mode)).unwrap();
        let b = PointBatchSampler::new(&train, config(8, 2, mode)).unwrap();
        assert_eq!(epoch(&a, 3), epoch(&b, 3));
        assert_ne!(epoch(&a, 0), epoch(&a, 1));
        let other = PointBatchSampler::new(
            &train,
            SamplerConfig {
                seed: 78,
                ..config(8, 2, mode)
            },
        )
        .unwrap();
        assert_ne!(epoch(&a, 0), epoch(&other, 0));
        // Restart: random access equals the iterator, in any access order.
        let e2 = epoch(&a, 2);
        let mut steps: Vec<usize> = (0..e2.len()).rev().collect();
        steps.push(0);
        for s in steps {
            assert_eq!(a.batch(2, s).unwrap(), e2[s]);
            assert_eq!(a.batch(0, s).unwrap(), a.epoch(0).nth(s).unwrap().unwrap());
        }
        let err = a.batch(0, a.batches_per_epoch()).unwrap_err().to_string();
        assert!(err.contains("batches_per_epoch"), "{err}");
    }
}

#[test]
fn ranks_are_disjoint_and_their_union_is_the_global_batch() {
    let (_dir, store) = store();
    let ds = Dataset::open(&store, "v").unwrap();
    let train = ds.train();
    for mode in [SamplerMode::HyNet, SamplerMode::HardNet] {
        let (b, w, k) = (4usize, 3usize, 2usize);
        let ranks: Vec<PointBatchSampler> = (0..w)
            .map(|rank| {
                let c = SamplerConfig {
                    rank,
                    world_size: w,
                    ..config(b, k, mode)
                };
                PointBatchSampler::new(&train, c).unwrap()
            })
            .collect();
        let global = PointBatchSampler::new(&train, config(b * w, k, mode)).unwrap();
        assert_eq!(ranks[0].batches_per_epoch(), global.batches_per_epoch());
        for step in 0..global.batches_per_epoch() {
            let g = global.batch(1, step).unwrap();
            let parts: Vec<Batch> = ranks.iter().map(|r| r.batch(1, step).unwrap()).collect();
            let mut seen = HashSet::new();
            for (r, part) in parts.iter().enumerate() {
                for &l in &part.labels {
                    assert!(seen.insert(l), "label {l} on two ranks at step {step}");
                }
                assert_eq!(part.labels[..], g.labels[r * b..(r + 1) * b]);
                for j in 0..k {
                    assert_eq!(
                        part.indices[j * b..(j + 1) * b],
                        g.indices[j * b * w + r * b..j * b * w + (r + 1) * b]
                    );
                }
            }
        }
    }
}

#[test]
fn hynet_uses_each_patch_at_most_once_per_epoch() {
    let (_dir, store) = store();
    let ds = Dataset::open(&store, "v").unwrap();
    let train = ds.train();
    let images = label_images(&train);
    for (k, g) in [(2usize, 8usize), (3, 5), (2, 20)] {
        let s = PointBatchSampler::new(&train, config(g, k, SamplerMode::HyNet)).unwrap();
        let caps: Vec<usize> = images
            .values()
            .filter(|im| distinct(im) >= k)
            .map(|im| capacity(im, k))
            .collect();
        assert_eq!(
            s.capacities()
                .iter()
                .map(|&t| t as usize)
                .collect::<Vec<_>>(),
            caps
        );
        let rounds = caps.iter().max().copied().unwrap_or(0);
        let want: usize = (0..rounds)
            .map(|r| caps.iter().filter(|&&t| t > r).count() / g)
            .sum();
        assert_eq!(s.batches_per_epoch(), want, "k={k} G={g}");
        assert_eq!(s.patches_per_epoch(), want * g * k);
        let mut ever = HashSet::new();
        for e in 0..12 {
            let mut used = HashSet::new();
            let mut per_label: BTreeMap<u32, usize> = BTreeMap::new();
            for batch in epoch(&s, e) {
                for &p in &batch.indices {
                    assert!(used.insert(p), "patch {p} twice in epoch {e}");
                    ever.insert(p);
                }
                for &l in &batch.labels {
                    *per_label.entry(l).or_default() += 1;
                }
            }
            assert_eq!(used.len(), s.patches_per_epoch());
            for (l, n) in per_label {
                assert!(n <= capacity(&images[&l], k), "label {l} used {n} times");
            }
        }
        // Over epochs the random leftovers rotate: most usable patches get used.
        let usable: usize = images
            .values()
            .filter(|im| distinct(im) >= k)
            .map(|im| im.len())
            .sum();
        assert!(
            ever.len() * 10 >= usable * 8,
            "coverage {} of {usable}",
            ever.len()
        );
    }
}

#[test]
fn hardnet_draws_labels_with_replacement_across_batches() {
    let (_dir, store) = store();
    let ds = Dataset::open(&store, "v").unwrap();
    let train = ds.train();
    let s = PointBatchSampler::new(&train, config(16, 2, SamplerMode::HardNet)).unwrap();
    let eligible_patches: usize = s
        .eligible_labels()
        .iter()
        .map(|&l| ds.patches_of(l).unwrap().len())
        .sum();
    assert_eq!(s.batches_per_epoch(), eligible_patches / 32);
    let mut count: BTreeMap<u32, usize> = BTreeMap::new();
    let mut pairs: BTreeMap<u32, BTreeSet<(u32, u32)>> = BTreeMap::new();
    for e in 0..4 {
        for batch in epoch(&s, e) {
            for (i, &l) in batch.labels.iter().enumerate() {
                *count.entry(l).or_default() += 1;
                pairs
                    .entry(l)
                    .or_default()
                    .insert((batch.indices[i], batch.indices[16 + i]));
            }
        }
    }
    assert!(
        count.values().any(|&n| n >= 3),
        "labels recur across batches"
    );
    assert!(
        pairs.values().any(|p| p.len() >= 3),
        "patches are random per draw"
    );
}

#[test]
fn configuration_errors_name_the_value_and_rule() {
    let (_dir, store) = store();
    let ds = Dataset::open(&store, "v").unwrap();
    let train = ds.train();
    let err = |c: SamplerConfig| PointBatchSampler::new(&train, c).unwrap_err().to_string();
    let e = err(config(8, 1, SamplerMode::HyNet));
    assert!(
        e.contains("patches_per_label = 1") && e.contains("≥ 2"),
        "{e}"
    );
    assert!(err(config(8, 0, SamplerMode::HardNet)).contains("patches_per_label = 0"));
    let e = err(SamplerConfig {
        world_size: 0,
        ..config(8, 2, SamplerMode::HyNet)
    });
    assert!(e.contains("world_size = 0"), "{e}");
    let e = err(SamplerConfig {
        rank: 2,
        world_size: 2,
        ..config(8, 2, SamplerMode::HyNet)
    });
    assert!(
        e.contains("rank = 2") && e.contains("world_size = 2"),
        "{e}"
    );
    let e = err(SamplerConfig {
        world_size: 40,
        ..config(8, 2, SamplerMode::HyNet)
    });
    assert!(e.contains("8 × 40 = 320") && e.contains("eligible"), "{e}");
    let e = err(SamplerConfig {
        geometric: Some(GeometricConfig::new(-1.0, 0.5)),
        ..config(8, 2, SamplerMode::HyNet)
    });
    assert!(e.contains("radius = -1"), "{e}");
    let e = err(SamplerConfig {
        geometric: Some(GeometricConfig::new(1.0, 1.0)),
        ..config(8, 2, SamplerMode::HyNet)
    });
    assert!(e.contains("fraction = 1"), "{e}");
}

/// Labels of `batch` that have another batch label of the same subject within `radius`.
fn clustered(geo: &GeometricNegatives, batch: &Batch, radius: f64) -> usize {
    let set: HashSet<u32> = batch.labels.iter().copied().collect();
    batch
        .labels
        .iter()
        .filter(|&&l| {
            geo.within(l, radius)
                .unwrap()
                .iter()
                .any(|n| set.contains(n))
        })
        .count()
}

#[test]
fn geometric_mode_fills_batches_with_spatial_neighbours() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::create(dir.path().join("store"), Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 2,
        labels_per_subject: 400,
        views: 4,
        test_every: 0,
        seed: 2,
    };
    write_procedural_version(&store, &spec, "p", &NoProgress).unwrap();
    let ds = Dataset::open(&store, "p").unwrap();
    let geo = GeometricNegatives::new(&ds.points().unwrap()).unwrap();
    let train = ds.train();
    let radius = 1.5e-3;
    for mode in [SamplerMode::HyNet, SamplerMode::HardNet] {
        let plain = PointBatchSampler::new(&train, config(32, 2, mode)).unwrap();
        let c = SamplerConfig {
            geometric: Some(GeometricConfig::new(radius, 0.5)),
            ..config(32, 2, mode)
        };
        let s = PointBatchSampler::new(&train, c).unwrap();
        let again = PointBatchSampler::new(&train, c).unwrap();
        assert_eq!(s.batches_per_epoch(), plain.batches_per_epoch());
        let all: HashSet<u32> = s.eligible_labels().iter().copied().collect();
        let (mut near_geo, mut near_plain) = (0, 0);
        let mut used = HashSet::new();
        let batches = epoch(&s, 0);
        assert_eq!(batches, epoch(&again, 0), "deterministic");
        for (step, batch) in batches.iter().enumerate() {
            check_structure(&ds, batch, 32, 2, &all);
            assert_eq!(s.batch(0, step).unwrap(), *batch, "restart");
            near_geo += clustered(&geo, batch, radius);
            near_plain += clustered(&geo, &plain.batch(0, step).unwrap(), radius);
            if mode == SamplerMode::HyNet {
                assert!(batch.indices.iter().all(|&p| used.insert(p)));
            }
        }
        let total = batches.len() * 32;
        assert!(
            near_geo * 100 >= total * 40,
            "{mode:?}: {near_geo} of {total} clustered"
        );
        assert!(
            near_plain * 3 < near_geo,
            "{mode:?}: plain {near_plain} vs {near_geo}"
        );
    }
}

// ---- An independent implementation of the documented algorithms (module docs of
// porepatch::sample and porepatch::sample::batch), written from the text. ----

fn derive(seed: u64, words: &[u64]) -> u64 {
    let mut h = seed;
    for &w in words {
        h = SplitMix64::new(h ^ w).next_u64();
    }
    h
}

fn fy<T>(v: &mut [T], rng: &mut SplitMix64) {
    if v.len() <= 1 {
        return;
    }
    for i in 0..v.len() - 1 {
        let j = i + rng.below((v.len() - i) as u64) as usize;
        v.swap(i, j);
    }
}

/// (label, patches sorted by (image, index), images) of each eligible train label.
fn eligible(ds: &Dataset, k: usize) -> Vec<(u32, Vec<u32>, Vec<u32>)> {
    let mut out = Vec::new();
    for r in ds.train().label_ranges().unwrap() {
        for l in r {
            let mut list: Vec<(u32, u32)> = ds
                .patches_of(l)
                .unwrap()
                .map(|p| (ds.meta(p as usize).unwrap().image_id, p))
                .collect();
            list.sort();
            let ims: Vec<u32> = list.iter().map(|x| x.0).collect();
            if distinct(&ims) >= k {
                out.push((l, list.iter().map(|x| x.1).collect(), ims));
            }
        }
    }
    out
}

fn hynet_epoch(ds: &Dataset, g: usize, k: usize, seed: u64, epoch: u64) -> Vec<Vec<u32>> {
    let labels = eligible(ds, k);
    let caps: Vec<usize> = labels.iter().map(|(_, _, im)| capacity(im, k)).collect();
    let groups: Vec<Vec<u32>> = labels
        .iter()
        .zip(&caps)
        .map(|((l, patches, ims), &t)| {
            let mut rng = SplitMix64::new(derive(seed, &[4, epoch, u64::from(*l)]));
            let mut runs: Vec<Vec<u32>> = Vec::new();
            for (q, &p) in patches.iter().enumerate() {
                if q == 0 || ims[q] != ims[q - 1] {
                    runs.push(Vec::new());
                }
                runs.last_mut().unwrap().push(p);
            }
            fy(&mut runs, &mut rng);
            let mut list = Vec::new();
            for mut run in runs {
                fy(&mut run, &mut rng);
                list.extend(run.into_iter().take(t));
            }
            list.truncate(k * t);
            (0..t)
                .flat_map(|gi| (0..k).map(move |j| gi + j * t))
                .map(|q| list[q])
                .collect()
        })
        .collect();
    let mut batches = Vec::new();
    for r in 0.. {
        let mut members: Vec<usize> = (0..labels.len()).filter(|&e| caps[e] > r).collect();
        if members.len() < g {
            break;
        }
        fy(
            &mut members,
            &mut SplitMix64::new(derive(seed, &[3, epoch, r as u64])),
        );
        for w in 0..members.len() / g {
            let mut batch = vec![0u32; g * k];
            for (i, &e) in members[w * g..(w + 1) * g].iter().enumerate() {
                for j in 0..k {
                    batch[j * g + i] = groups[e][r * k + j];
                }
            }
            batches.push(batch);
        }
    }
    batches
}

fn hardnet_batch(ds: &Dataset, g: usize, k: usize, seed: u64, epoch: u64, step: u64) -> Vec<u32> {
    let labels = eligible(ds, k);
    let mut v: Vec<usize> = (0..labels.len()).collect();
    let mut rng = SplitMix64::new(derive(seed, &[1, epoch, step]));
    let mut chosen = Vec::new();
    for pos in 0..g {
        let j = pos + rng.below((v.len() - pos) as u64) as usize;
        v.swap(pos, j);
        chosen.push(v[pos]);
    }
    let mut batch = vec![0u32; g * k];
    for (q, &e) in chosen.iter().enumerate() {
        let (_, patches, ims) = &labels[e];
        let mut rng = SplitMix64::new(derive(seed, &[2, epoch, step, q as u64]));
        let mut w: Vec<usize> = (0..patches.len()).collect();
        let mut kept: Vec<usize> = Vec::new();
        for i in 0..w.len() {
            let j = i + rng.below((w.len() - i) as u64) as usize;
            w.swap(i, j);
            if kept.iter().all(|&x| ims[x] != ims[w[i]]) {
                kept.push(w[i]);
                if kept.len() == k {
                    break;
                }
            }
        }
        for (j, &x) in kept.iter().enumerate() {
            batch[j * g + q] = patches[x];
        }
    }
    batch
}

#[test]
fn documented_algorithms_reproduce_batches() {
    let (_dir, store) = store();
    let ds = Dataset::open(&store, "v").unwrap();
    let train = ds.train();
    for (g, k) in [(8usize, 2usize), (5, 3)] {
        let s = PointBatchSampler::new(&train, config(g, k, SamplerMode::HyNet)).unwrap();
        for e in [0u64, 5] {
            let want = hynet_epoch(&ds, g, k, 77, e);
            let got: Vec<Vec<u32>> = epoch(&s, e).into_iter().map(|b| b.indices).collect();
            assert_eq!(got, want, "HyNet G={g} k={k} epoch {e}");
        }
        let s = PointBatchSampler::new(&train, config(g, k, SamplerMode::HardNet)).unwrap();
        for (e, step) in [(0u64, 0usize), (3, 2)] {
            let want = hardnet_batch(&ds, g, k, 77, e, step as u64);
            assert_eq!(
                s.batch(e, step).unwrap().indices,
                want,
                "HardNet G={g} k={k}"
            );
        }
    }
}
