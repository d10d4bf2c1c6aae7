//! The epoch order of `porepatch::stream` (module docs, steps 1–6): exactly-once with the stated
//! tail for every topology, determinism, resume, and the residency bound, over random layouts
//! and options.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;

use porepatch::format::VersionId;
use porepatch::stream::{
    EpochOrder, EpochPlan, Layout, StreamOptions, StreamState, Tail, Topology,
};
use proptest::prelude::*;

const WORLDS: [u32; 5] = [1, 2, 3, 4, 8];
const WORKERS: [u32; 3] = [1, 2, 3];

fn layout(sizes: &[u32]) -> Layout {
    let mut start = 0u32;
    let shards = sizes
        .iter()
        .enumerate()
        .map(|(s, &n)| {
            let r = start..start + n;
            start += n;
            (s as u32, r)
        })
        .collect();
    Layout {
        version: VersionId::of(b"layout"),
        shards,
    }
}

fn options(seed: u64, c: u32, block: u32, chunk: u32, pad: bool, shuffle: bool) -> StreamOptions {
    let mut o = StreamOptions::seeded(seed);
    o.partitions = c;
    o.block_shards = block;
    o.chunk = chunk;
    o.tail = if pad { Tail::Pad } else { Tail::Drop };
    o.shuffle = shuffle;
    o
}

/// Every (position, index, rank, worker) a topology consumes, in step order.
fn consume(order: &Arc<EpochOrder>, topo: Topology, start: u64) -> Vec<(u64, u32, u32, u32)> {
    let plan = EpochPlan::new(Arc::clone(order), topo, start).unwrap();
    let mut cursor = order.cursor();
    let mut out = Vec::new();
    for step in 0..plan.steps() {
        for rank in 0..topo.world_size {
            for p in plan.positions(rank, step) {
                out.push((p, cursor.index_at(p), rank, plan.worker_of(step)));
            }
        }
    }
    out
}

fn topo(w: u32, k: u32, b: u32) -> Topology {
    Topology {
        world_size: w,
        workers: k,
        batch_size: b,
    }
}

fn strategy() -> impl Strategy<Value = (Vec<u32>, StreamOptions, u32)> {
    (
        prop::collection::vec(1u32..60, 1..14),
        (
            any::<u64>(),
            1u32..5,
            1u32..4,
            1u32..6,
            any::<bool>(),
            any::<bool>(),
        ),
        1u32..7,
    )
        .prop_map(|(sizes, (seed, c, block, chunk, pad, shuffle), b)| {
            (sizes, options(seed, c, block, chunk, pad, shuffle), b)
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(120))]

    #[test]
    fn every_topology_consumes_a_prefix_of_one_order((sizes, opts, b) in strategy(), epoch in 0u64..4) {
        let lay = layout(&sizes);
        let Ok(order) = EpochOrder::new(&lay, &opts, epoch) else {
            // Only drop with fewer samples than partitions × chunk is refused.
            prop_assert!(opts.tail == Tail::Drop && lay.len() < u64::from(opts.partitions * opts.chunk));
            return Ok(());
        };
        let order = Arc::new(order);
        let n = lay.len();
        prop_assert_eq!(order.len() + order.dropped(), n + order.padded());
        // The global order itself: drop = distinct samples; pad = all samples, the rest repeats.
        let mut cursor = order.cursor();
        let global: Vec<u32> = (0..order.len()).map(|p| cursor.index_at(p)).collect();
        let distinct: HashSet<u32> = global.iter().copied().collect();
        if opts.tail == Tail::Drop {
            prop_assert_eq!(distinct.len() as u64, order.len());
        } else {
            prop_assert_eq!(distinct.len() as u64, n);
        }
        prop_assert!(global.iter().all(|&i| u64::from(i) < n));
        for w in WORLDS {
            for k in WORKERS {
                let t = topo(w, k, b);
                let got = consume(&order, t, 0);
                let plan = EpochPlan::new(Arc::clone(&order), t, 0).unwrap();
                // Positions are exactly [0, end), each once, and read the global order.
                prop_assert_eq!(got.len() as u64, plan.end());
                let mut positions: Vec<u64> = got.iter().map(|g| g.0).collect();
                positions.sort_unstable();
                prop_assert!(positions.iter().enumerate().all(|(i, &p)| p == i as u64));
                for &(p, idx, _, _) in &got {
                    prop_assert_eq!(idx, global[(p % order.len()) as usize]);
                }
                // Same samples and steps for every rank; each worker its own steps.
                let mut per_rank: HashMap<u32, u64> = HashMap::new();
                for g in &got {
                    *per_rank.entry(g.2).or_default() += 1;
                }
                prop_assert!(per_rank.values().all(|&c| c == plan.steps() * u64::from(b)));
                // The tail: drop leaves < W·b positions, pad reads < W·b again.
                prop_assert!(plan.tail_dropped() < t.global_batch());
                prop_assert!(plan.tail_padded() < t.global_batch());
                if opts.tail == Tail::Pad {
                    let union: HashSet<u32> = got.iter().map(|g| g.1).collect();
                    prop_assert_eq!(union.len() as u64, n, "pad covers every sample, whatever the topology");
                } else {
                    let union: HashSet<u32> = got.iter().map(|g| g.1).collect();
                    prop_assert_eq!(union.len(), got.len(), "drop uses each sample at most once");
                    prop_assert_eq!(
                        n - got.len() as u64,
                        order.dropped() + plan.tail_dropped(),
                        "the samples left out are exactly the stated tail"
                    );
                }
            }
        }
    }

    #[test]
    fn resuming_continues_the_uninterrupted_run((sizes, opts, b) in strategy(), cut in 0.0f64..1.0, w_i in 0usize..5, k_i in 0usize..3) {
        let lay = layout(&sizes);
        let Ok(order) = EpochOrder::new(&lay, &opts, 1) else { return Ok(()) };
        let order = Arc::new(order);
        let t = topo(WORLDS[w_i], WORKERS[k_i], b);
        let full = consume(&order, t, 0);
        let plan = EpochPlan::new(Arc::clone(&order), t, 0).unwrap();
        // Stop after some steps: the state counts every rank's consumed samples.
        let stop_step = (cut * plan.steps() as f64) as u64;
        let seen = stop_step * t.global_batch();
        let state = StreamState { samples_seen: seen, ..StreamState::start(lay.version, opts.clone(), 1) };
        let state = StreamState::from_json(&state.to_json()).unwrap();
        state.check(&lay.version, &opts).unwrap();
        // Workers count from the resume point (a new DataLoader starts at worker 0).
        let rest = consume(&order, t, state.samples_seen);
        let drop_worker = |v: &[(u64, u32, u32, u32)]| v.iter().map(|g| (g.0, g.1, g.2)).collect::<Vec<_>>();
        prop_assert_eq!(drop_worker(&full[(seen as usize)..]), drop_worker(&rest));
        // On one rank, a stop mid-batch (any sample count) resumes at that sample too.
        let one = topo(1, 1, b);
        let whole = consume(&order, one, 0);
        let mid = ((cut * whole.len() as f64) as usize).min(whole.len());
        let tail = consume(&order, one, mid as u64);
        let whole_idx: Vec<u32> = whole.iter().map(|g| g.1).collect();
        let tail_idx: Vec<u32> = tail.iter().map(|g| g.1).collect();
        prop_assert_eq!(&whole_idx[mid..mid + tail_idx.len().min(whole_idx.len() - mid)], &tail_idx[..tail_idx.len().min(whole_idx.len() - mid)]);
        // On another topology: the prefix and the rest together still use each position once.
        let other = topo(WORLDS[(w_i + 1) % 5], WORKERS[(k_i + 2) % 3], b);
        let moved = consume(&order, other, seen);
        let mut positions: Vec<u64> = full[..seen as usize].iter().chain(&moved).map(|g| g.0).collect();
        positions.sort_unstable();
        prop_assert!(positions.windows(2).all(|p| p[0] + 1 == p[1]));
    }

    #[test]
    fn a_consumer_never_needs_more_shards_than_the_bound((sizes, opts, b) in strategy(), w_i in 0usize..5, lookahead in 0u64..3) {
        let lay = layout(&sizes);
        let Ok(order) = EpochOrder::new(&lay, &opts, 2) else { return Ok(()) };
        let order = Arc::new(order);
        let t = topo(WORLDS[w_i], 1, b);
        let plan = EpochPlan::new(Arc::clone(&order), t, 0).unwrap();
        let bound = plan.resident_shards(lookahead);
        let shard_of = |i: u32| lay.shards.iter().position(|(_, r)| r.contains(&i)).unwrap();
        let mut cursor = order.cursor();
        for rank in 0..t.world_size {
            let steps: Vec<HashSet<usize>> = (0..plan.steps())
                .map(|s| plan.positions(rank, s).map(|p| shard_of(cursor.index_at(p))).collect())
                .collect();
            for window in steps.windows(lookahead as usize + 1) {
                let union: HashSet<usize> = window.iter().flatten().copied().collect();
                prop_assert!(union.len() as u64 <= bound, "{} shards in a window, bound {}", union.len(), bound);
            }
        }
        // A block reads at most block_shards shards.
        for c in 0..opts.partitions as usize {
            for blk in 0..order.blocks_in(c) {
                prop_assert!(order.block_shards(c, blk).len() <= opts.block_shards as usize);
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// The loader's run-at-a-time read equals the per-position one, wrapping past the end too.
    #[test]
    fn extend_indices_reads_what_index_at_reads(
        (sizes, opts, _) in strategy(),
        epoch in 0u64..3,
        ranges in prop::collection::vec((0u64..400, 0u64..90), 1..6),
    ) {
        let lay = layout(&sizes);
        let Ok(order) = EpochOrder::new(&lay, &opts, epoch) else { return Ok(()); };
        let order = Arc::new(order);
        let (mut by_run, mut by_position) = (order.cursor(), order.cursor());
        for (start, len) in ranges {
            let mut got = Vec::new();
            by_run.extend_indices(start..start + len, &mut got);
            let want: Vec<u32> = (start..start + len).map(|p| by_position.index_at(p)).collect();
            prop_assert_eq!(got, want);
        }
    }
}

#[test]
fn the_order_is_deterministic_and_changes_with_the_epoch_and_seed() {
    let lay = layout(&[500, 300, 700, 200, 400, 600]);
    let opts = StreamOptions::seeded(42);
    let read = |o: &StreamOptions, e: u64| {
        let order = Arc::new(EpochOrder::new(&lay, o, e).unwrap());
        let mut c = order.cursor();
        (0..order.len())
            .map(|p| c.index_at(p))
            .collect::<Vec<u32>>()
    };
    assert_eq!(read(&opts, 3), read(&opts, 3));
    assert_ne!(read(&opts, 3), read(&opts, 4));
    assert_ne!(read(&opts, 3), read(&StreamOptions::seeded(43), 3));
    let mut plain = StreamOptions::seeded(42);
    plain.shuffle = false;
    assert_eq!(
        read(&plain, 0),
        (0..2700).collect::<Vec<u32>>(),
        "no shuffle = dataset order"
    );
}

#[test]
fn partitions_aligned_with_ranks_give_each_rank_its_own_shards() {
    // C = W = 4, chunk = b: rank r reads only partition r, so ranks share no shard.
    let lay = layout(&[64; 32]);
    let mut opts = StreamOptions::seeded(5);
    opts.partitions = 4;
    opts.chunk = 16;
    let order = Arc::new(EpochOrder::new(&lay, &opts, 0).unwrap());
    let got = consume(&order, topo(4, 2, 16), 0);
    let mut shards_of_rank: Vec<HashSet<u32>> = vec![HashSet::new(); 4];
    for (_, idx, rank, _) in got {
        shards_of_rank[rank as usize].insert(idx / 64);
    }
    for a in 0..4 {
        for b in a + 1..4 {
            assert!(
                shards_of_rank[a].is_disjoint(&shards_of_rank[b]),
                "ranks {a} and {b}"
            );
        }
    }
}

#[test]
fn options_that_would_blow_up_a_tiny_epoch_are_refused() {
    // A (hostile) state could name 2^16 partitions × chunks of 2^24 with pad: 2^40 positions.
    let lay = layout(&[3, 4]);
    let huge = options(1, 1 << 16, 1, 1 << 24, true, true);
    let err = EpochOrder::new(&lay, &huge, 0).unwrap_err().to_string();
    assert!(err.contains("positions"), "{err}");
    // A resumed state with an absurd epoch and position ends cleanly.
    let order = Arc::new(EpochOrder::new(&lay, &StreamOptions::seeded(1), u64::MAX).unwrap());
    let plan = EpochPlan::new(order, topo(3, 1, 2), u64::MAX).unwrap();
    assert_eq!(plan.steps(), 0);
    assert!(plan.resident_shards(4) <= 2);
}

#[test]
fn a_state_of_another_stream_is_refused_saying_what_differs() {
    let version = VersionId::of(b"one");
    let opts = StreamOptions::seeded(1);
    let state = StreamState::start(version, opts.clone(), 0);
    let mut other = opts.clone();
    other.block_shards = 8;
    other.tail = Tail::Pad;
    let err = state.check(&version, &other).unwrap_err().to_string();
    assert!(
        err.contains("block_shards: state 4, stream 8")
            && err.contains("tail: state drop, stream pad"),
        "{err}"
    );
    let err = state
        .check(&VersionId::of(b"two"), &opts)
        .unwrap_err()
        .to_string();
    assert!(err.contains("version: state"), "{err}");
    // Hostile or foreign JSON.
    for bad in [
        "{}".to_string(),
        state.to_json().replace("porepatch-stream/1", "mosaic/1"),
        state
            .to_json()
            .replace("\"epoch\"", "\"extra\":1,\"epoch\""),
        state
            .to_json()
            .replace("\"partitions\":1", "\"partitions\":0"),
        " ".repeat(5000),
    ] {
        assert!(StreamState::from_json(&bad).is_err(), "{bad:.80}");
    }
}
