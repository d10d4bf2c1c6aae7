//! `StreamLoader` on a local store: batches equal the plan's positions and the dataset's pixels;
//! resume counts consumed (not prefetched) batches and continues exactly; residency stays under
//! the stated bound; a bad shard is an error naming it; dropping mid-epoch does not hang.

use std::sync::Arc;

use porepatch::format::PATCH_BYTES;
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::stream::{
    point_views_of, BatchData, Decode, EpochOrder, EpochPlan, Layout, LoaderOptions, StreamBatch,
    StreamLoader, StreamOptions, StreamState, Topology, ViewMode,
};
use porepatch::{Dataset, Encoding, NoProgress, Normalize, Store};

/// 12 subjects, one ~1 MB shard each.
fn version(dir: &std::path::Path) -> Arc<Dataset> {
    let store = Store::create(dir, Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 12,
        labels_per_subject: 60,
        views: 4,
        test_every: 3,
        seed: 5,
    };
    write_procedural_version(&store, &spec, "main", &NoProgress).unwrap();
    Arc::new(Dataset::open(&store, "main").unwrap())
}

fn opts(seed: u64) -> StreamOptions {
    let mut o = StreamOptions::seeded(seed);
    o.block_shards = 2;
    o
}

fn u8_loader() -> LoaderOptions {
    let mut l = LoaderOptions::default();
    l.decode = Decode::U8;
    l
}

fn topo(w: u32, b: u32) -> Topology {
    Topology {
        world_size: w,
        workers: 1,
        batch_size: b,
    }
}

#[test]
fn batches_are_the_planned_samples_with_their_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    let o = opts(3);
    let t = topo(3, 32);
    let layout = Layout::of(&ds, None).unwrap();
    let order = Arc::new(EpochOrder::new(&layout, &o, 0).unwrap());
    let plan = EpochPlan::new(Arc::clone(&order), t, 0).unwrap();
    let mut cursor = order.cursor();
    let mut seen = Vec::new();
    for rank in 0..3 {
        let loader = StreamLoader::new(Arc::clone(&ds), o.clone(), t, rank, u8_loader()).unwrap();
        let mut steps = 0;
        for batch in loader {
            let batch = batch.unwrap();
            let want: Vec<u32> = plan
                .positions(rank, batch.step)
                .map(|p| cursor.index_at(p))
                .collect();
            assert_eq!(batch.indices, want, "rank {rank} step {}", batch.step);
            let mut pixels = vec![0u8; want.len() * PATCH_BYTES];
            ds.gather(&want, &mut pixels).unwrap();
            assert_eq!(batch.data, BatchData::U8(pixels));
            seen.extend(batch.indices);
            steps += 1;
        }
        assert_eq!(steps, plan.steps(), "every rank runs the same steps");
    }
    let mut sorted = seen.clone();
    sorted.sort_unstable();
    sorted.dedup();
    assert_eq!(
        sorted.len(),
        seen.len(),
        "no sample twice in an epoch (drop)"
    );
    assert_eq!(seen.len() as u64, plan.end());
    // f32 batches go through the same conversion as Dataset::gather_f32.
    let mut f32_loader = LoaderOptions::default();
    f32_loader.decode = Decode::F32 {
        size: 32,
        normalize: Normalize::PerPatch,
    };
    let mut l = StreamLoader::new(Arc::clone(&ds), o, t, 1, f32_loader).unwrap();
    let b = l.next().unwrap().unwrap();
    let mut want = vec![0f32; b.indices.len() * 1024];
    ds.gather_f32(&b.indices, 32, Normalize::PerPatch, &mut want)
        .unwrap();
    assert_eq!(b.data, BatchData::F32(want));
}

#[test]
fn resume_counts_consumed_batches_and_continues_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    let o = opts(9);
    for (w, b, stop) in [(1, 50, 7), (2, 16, 30), (4, 8, 1), (3, 20, 0)] {
        let t = topo(w, b);
        for rank in [0, w - 1] {
            let full: Vec<Vec<u32>> =
                StreamLoader::new(Arc::clone(&ds), o.clone(), t, rank, u8_loader())
                    .unwrap()
                    .map(|b| b.unwrap().indices)
                    .collect();
            let mut first =
                StreamLoader::new(Arc::clone(&ds), o.clone(), t, rank, u8_loader()).unwrap();
            let mut got: Vec<Vec<u32>> = first
                .by_ref()
                .take(stop)
                .map(|b| b.unwrap().indices)
                .collect();
            // The pipeline has prefetched ahead; the state counts only what was taken.
            let state = first.state();
            assert_eq!(state.samples_seen, stop as u64 * t.global_batch());
            drop(first);
            let state = StreamState::from_json(&state.to_json()).unwrap();
            let resumed =
                StreamLoader::resume(Arc::clone(&ds), &state, t, rank, u8_loader()).unwrap();
            got.extend(resumed.map(|b| b.unwrap().indices));
            assert_eq!(got, full, "W={w} b={b} rank={rank} stop={stop}");
        }
    }
}

#[test]
fn the_end_of_an_epoch_is_the_start_of_the_next_and_epochs_differ() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    let mut l = StreamLoader::new(Arc::clone(&ds), opts(1), topo(1, 100), 0, u8_loader()).unwrap();
    let e0: Vec<u32> = l.by_ref().flat_map(|b| b.unwrap().indices).collect();
    let state = l.state();
    assert_eq!((state.epoch, state.samples_seen), (1, 0));
    l.set_epoch(1).unwrap();
    let e1: Vec<u32> = l.by_ref().flat_map(|b| b.unwrap().indices).collect();
    assert_eq!(e0.len(), e1.len());
    assert_ne!(e0, e1);
    let mut resumed =
        StreamLoader::resume(Arc::clone(&ds), &state, topo(1, 100), 0, u8_loader()).unwrap();
    let r1: Vec<u32> = resumed.by_ref().flat_map(|b| b.unwrap().indices).collect();
    assert_eq!(r1, e1);
}

#[test]
fn residency_stays_under_the_stated_bound() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    for prefetch in [1, 3] {
        let mut lo = u8_loader();
        lo.prefetch = prefetch;
        let mut l = StreamLoader::new(Arc::clone(&ds), opts(4), topo(1, 64), 0, lo).unwrap();
        let bound = l.resident_bound();
        let mut batches = 0;
        for b in l.by_ref() {
            b.unwrap();
            batches += 1;
        }
        let stats = l.stats();
        assert!(batches > 20);
        assert!(
            stats.peak_resident() <= bound,
            "peak {} > bound {bound}",
            stats.peak_resident()
        );
        assert!(
            bound < ds.num_shards() as u64,
            "the bound is below the whole version"
        );
        assert_eq!(stats.resident(), 0, "everything released at the end");
        // Blocks of 2 shards: each shard is loaded about once per epoch, not once per batch.
        assert!(
            stats.loads() <= 2 * ds.num_shards() as u64,
            "{} loads",
            stats.loads()
        );
    }
}

#[test]
fn an_epoch_over_mapped_shards_runs_inline_and_yields_the_same_batches() {
    let dir = tempfile::tempdir().unwrap();
    version(dir.path());
    let fresh = || {
        let store = Store::open(dir.path()).unwrap();
        Arc::new(Dataset::open(&store, "main").unwrap())
    };
    for o in [opts(6), point_opts(6, ViewMode::Random)] {
        let run = |ds: &Arc<Dataset>, lo: LoaderOptions| {
            let mut l = StreamLoader::new(Arc::clone(ds), o.clone(), topo(1, 24), 0, lo).unwrap();
            let batches: Vec<StreamBatch> = l.by_ref().map(Result::unwrap).collect();
            let inline = l.stats().inline_steps();
            (batches, inline)
        };
        let ds = fresh();
        let (first, inline) = run(&ds, u8_loader());
        assert_eq!(inline, 0, "nothing mapped yet: a fetch thread maps ahead");
        assert!((0..ds.num_shards()).all(|s| ds.is_mapped(s)), "kept mapped");
        let (again, inline) = run(&ds, u8_loader());
        assert_eq!(
            inline,
            again.len() as u64,
            "every step made on the decode thread"
        );
        assert_eq!(again, first);
        let mut released = u8_loader();
        released.keep_mapped = Some(false);
        let (threaded, inline) = run(&ds, released);
        assert_eq!(
            inline, 0,
            "shards not kept (remote default): each epoch fetches"
        );
        assert_eq!(threaded, first);
    }
}

#[test]
fn a_damaged_shard_is_an_error_naming_it_and_dropping_mid_epoch_returns() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    // Dropping with batches prefetched returns promptly (the threads are joined).
    let mut l = StreamLoader::new(Arc::clone(&ds), opts(2), topo(1, 16), 0, u8_loader()).unwrap();
    l.next().unwrap().unwrap();
    drop(l);
    // Truncate one shard file; a fresh dataset sees it when the stream reaches it.
    let victim = &ds.manifest().shards[5];
    let hex = victim.id.to_hex();
    let path = dir.path().join("objects").join(&hex[..2]).join(&hex[2..]);
    let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    file.set_len(victim.raw_size / 2).unwrap();
    let store = Store::open(dir.path()).unwrap();
    let fresh = Arc::new(Dataset::open(&store, "main").unwrap());
    let l = StreamLoader::new(fresh, opts(2), topo(1, 16), 0, u8_loader()).unwrap();
    let mut errors = Vec::new();
    let mut ok = 0;
    for b in l {
        match b {
            Ok(_) => ok += 1,
            Err(e) => {
                errors.push(e.to_string());
                break;
            }
        }
    }
    assert_eq!(errors.len(), 1, "an error after {ok} batches, not a hang");
    assert!(errors[0].contains(&hex), "{}", errors[0]);
}

fn point_opts(seed: u64, mode: ViewMode) -> StreamOptions {
    let mut o = opts(seed);
    o.views = 2;
    o.view_mode = mode;
    o
}

#[test]
fn point_batches_hold_distinct_labels_with_views_of_each() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    for mode in [ViewMode::Cycle, ViewMode::Random] {
        let o = point_opts(6, mode);
        let t = topo(2, 24);
        let mut labels_seen = Vec::new();
        for rank in 0..2 {
            for batch in
                StreamLoader::new(Arc::clone(&ds), o.clone(), t, rank, u8_loader()).unwrap()
            {
                let batch = batch.unwrap();
                let b = batch.labels.len();
                assert_eq!(b, 24);
                assert_eq!(batch.indices.len(), 2 * b);
                for (i, &label) in batch.labels.iter().enumerate() {
                    let (a, p) = (batch.indices[i], batch.indices[b + i]);
                    assert_ne!(a, p);
                    let range = ds.patches_of(label).unwrap();
                    assert!(
                        range.contains(&a) && range.contains(&p),
                        "views of label {label}"
                    );
                    assert_ne!(
                        ds.meta(a as usize).unwrap().image_id,
                        ds.meta(p as usize).unwrap().image_id
                    );
                    assert_eq!(vec![a, p], point_views_of(&ds, &o, 0, label).unwrap());
                }
                labels_seen.extend(batch.labels);
            }
        }
        let n = labels_seen.len();
        labels_seen.sort_unstable();
        labels_seen.dedup();
        assert_eq!(
            labels_seen.len(),
            n,
            "{mode:?}: a label at most once per epoch, over all ranks"
        );
        assert_eq!(n, ds.num_labels() / 48 * 48);
    }
}

#[test]
fn cycle_mode_uses_each_patch_once_over_a_cycle_of_epochs() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    // 4 views from distinct images, k = 2: t = 2 groups, so epochs 0 and 1 use every patch once.
    let o = point_opts(2, ViewMode::Cycle);
    let mut used: Vec<u32> = Vec::new();
    for epoch in 0..2 {
        for label in 0..ds.num_labels() as u32 {
            used.extend(point_views_of(&ds, &o, epoch, label).unwrap());
        }
    }
    used.sort_unstable();
    assert_eq!(used, (0..ds.len() as u32).collect::<Vec<_>>());
    // Random mode differs between epochs but repeats patches across them.
    let r = point_opts(2, ViewMode::Random);
    let e0: Vec<Vec<u32>> = (0..50)
        .map(|l| point_views_of(&ds, &r, 0, l).unwrap())
        .collect();
    let e1: Vec<Vec<u32>> = (0..50)
        .map(|l| point_views_of(&ds, &r, 1, l).unwrap())
        .collect();
    assert_ne!(e0, e1);
}

#[test]
fn a_point_stream_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    let o = point_opts(13, ViewMode::Cycle);
    let t = topo(1, 10);
    let mut l = StreamLoader::new(Arc::clone(&ds), o.clone(), t, 0, u8_loader()).unwrap();
    l.set_epoch(3).unwrap();
    let full: Vec<Vec<u32>> = l.map(|b| b.unwrap().indices).collect();
    let mut first = StreamLoader::new(Arc::clone(&ds), o.clone(), t, 0, u8_loader()).unwrap();
    first.set_epoch(3).unwrap();
    let mut got: Vec<Vec<u32>> = first
        .by_ref()
        .take(11)
        .map(|b| b.unwrap().indices)
        .collect();
    let state = first.state();
    drop(first);
    got.extend(
        StreamLoader::resume(Arc::clone(&ds), &state, t, 0, u8_loader())
            .unwrap()
            .map(|b| b.unwrap().indices),
    );
    assert_eq!(got, full);
    // Pad is refused for point streams (a label could repeat within an epoch).
    let mut bad = o;
    bad.tail = porepatch::stream::Tail::Pad;
    assert!(StreamLoader::new(ds, bad, t, 0, u8_loader()).is_err());
}

#[test]
fn workers_yield_their_steps_and_in_turn_make_the_rank_stream() {
    let dir = tempfile::tempdir().unwrap();
    let ds = version(dir.path());
    let o = opts(4);
    for (w, k, b, start) in [(1, 2, 40, 0), (2, 3, 16, 96), (3, 1, 20, 0), (1, 4, 8, 8)] {
        let t = Topology {
            world_size: w,
            workers: k,
            batch_size: b,
        };
        let state = StreamState {
            samples_seen: start,
            ..StreamState::start(ds.id(), o.clone(), 2)
        };
        for rank in [0, w - 1] {
            let whole: Vec<StreamBatch> =
                StreamLoader::resume(Arc::clone(&ds), &state, t, rank, u8_loader())
                    .unwrap()
                    .map(Result::unwrap)
                    .collect();
            // Each worker on a pool of its own, as each DataLoader worker process has.
            let mut workers: Vec<StreamLoader> = (0..k)
                .map(|wk| {
                    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build();
                    StreamLoader::resume(Arc::clone(&ds), &state, t, rank, u8_loader())
                        .unwrap()
                        .for_worker(wk)
                        .unwrap()
                        .on_pool(Arc::new(pool.unwrap()))
                })
                .collect();
            // A DataLoader's consumer: one batch from each worker in turn.
            let mut turn = Vec::new();
            for (step, want) in whole.iter().enumerate() {
                let wk = step % k as usize;
                let got = workers[wk].next().unwrap().unwrap();
                assert_eq!(
                    got.step, step as u64,
                    "worker {wk} yields step t ≡ {wk} mod {k}"
                );
                assert_eq!(&got, want, "W={w} K={k} rank {rank} step {step}");
                let consumer = start + (step as u64 + 1) * t.global_batch();
                let s = workers[wk].state();
                if step + 1 < whole.len() {
                    assert_eq!((s.epoch, s.samples_seen), (2, consumer));
                }
                turn.push(got);
            }
            for (wk, l) in workers.iter_mut().enumerate() {
                assert!(l.next().is_none(), "worker {wk} has no step left");
                let s = l.state();
                assert_eq!((s.epoch, s.samples_seen), (3, 0), "then the next epoch");
            }
            assert_eq!(turn.len(), whole.len());
        }
    }
    let t = Topology {
        world_size: 1,
        workers: 2,
        batch_size: 8,
    };
    let l = StreamLoader::new(Arc::clone(&ds), o, t, 0, u8_loader()).unwrap();
    let err = l.for_worker(2).unwrap_err().to_string();
    assert!(err.contains("must be < workers = 2"), "{err}");
}
