//! `porepatch stream-order`: print an epoch's order as each consumer receives it.

use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::Arc;

use clap::Args;
use porepatch::format::Split;
use porepatch::stream::{
    EpochOrder, EpochPlan, Layout, StreamOptions, StreamState, Tail, Topology, ViewMode,
};
use porepatch::{Dataset, Error, Result};

use crate::stores;

/// Arguments of `stream-order`.
#[derive(Args, Debug)]
pub struct StreamOrderArgs {
    /// Store directory or URL.
    store: PathBuf,
    /// Ref name or full version id.
    #[arg(value_name = "REF")]
    reference: String,
    /// Epoch (ignored with --from, which names its own).
    #[arg(long, default_value_t = 0)]
    epoch: u64,
    /// Ranks (processes × GPUs).
    #[arg(long, default_value_t = 1)]
    world_size: u32,
    /// Loader workers per rank (DataLoader num_workers; 0 counts as 1).
    #[arg(long, default_value_t = 1)]
    workers: u32,
    /// Samples per rank per step.
    #[arg(long, default_value_t = 1)]
    batch_size: u32,
    /// Resume from this state (a JSON file, or the JSON itself): print what the resumed
    /// stream yields. Order options given as flags must match it.
    #[arg(long, value_name = "STATE")]
    from: Option<String>,
    /// Seed [default: 0].
    #[arg(long)]
    seed: Option<u64>,
    /// Canonical partitions [default: 1].
    #[arg(long)]
    partitions: Option<u32>,
    /// Shards per shuffle block [default: 4].
    #[arg(long)]
    block_shards: Option<u32>,
    /// Positions per chunk when interleaving partitions [default: 1].
    #[arg(long)]
    chunk: Option<u32>,
    /// Tail rule: drop or pad [default: drop].
    #[arg(long)]
    tail: Option<String>,
    /// Dataset order: no shard or block shuffle.
    #[arg(long)]
    no_shuffle: bool,
    /// Only this split's subjects: train, test or holdout [default: all].
    #[arg(long)]
    split: Option<String>,
    /// Point stream: k views per sample (a sample is then a label; 0 = patches) [default: 0].
    #[arg(long)]
    views: Option<u32>,
    /// Point stream views: cycle (HyNet: each patch once per cycle of epochs) or random
    /// (HardNet) [default: cycle].
    #[arg(long)]
    view_mode: Option<String>,
    /// Steps in flight per consumer, for the residency bound printed on stderr.
    #[arg(long, default_value_t = 5)]
    lookahead: u64,
}

impl StreamOrderArgs {
    /// The options from the flags, on top of `base`.
    fn options(&self, base: StreamOptions) -> Result<StreamOptions> {
        let mut o = base;
        if let Some(v) = self.seed {
            o.seed = v;
        }
        if let Some(v) = self.partitions {
            o.partitions = v;
        }
        if let Some(v) = self.block_shards {
            o.block_shards = v;
        }
        if let Some(v) = self.chunk {
            o.chunk = v;
        }
        if let Some(t) = &self.tail {
            o.tail = match t.as_str() {
                "drop" => Tail::Drop,
                "pad" => Tail::Pad,
                other => return Err(Error::input("--tail", other, "must be drop or pad")),
            };
        }
        if self.no_shuffle {
            o.shuffle = false;
        }
        if let Some(s) = &self.split {
            o.split = match s.as_str() {
                "all" => None,
                text => Some(Split::parse(text).ok_or_else(|| {
                    Error::input("--split", text, "must be train, test, holdout or all")
                })?),
            };
        }
        if let Some(v) = self.views {
            o.views = v;
        }
        if let Some(m) = &self.view_mode {
            o.view_mode = match m.as_str() {
                "cycle" => ViewMode::Cycle,
                "random" => ViewMode::Random,
                other => {
                    return Err(Error::input(
                        "--view-mode",
                        other,
                        "must be cycle or random",
                    ))
                }
            };
        }
        o.check()?;
        Ok(o)
    }
}

/// Bytes of a state file read at most (`StreamState::from_json` accepts 4 KiB).
const STATE_LIMIT: u64 = 4096;

fn io_error(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Error {
    move |source| Error::Io {
        path: path.into(),
        source,
    }
}

fn read_state(text: &str) -> Result<StreamState> {
    use std::io::Read;
    if text.trim_start().starts_with('{') {
        return StreamState::from_json(text);
    }
    let path = PathBuf::from(text);
    let file = std::fs::File::open(&path).map_err(io_error(&path))?;
    // One byte past the limit, so that from_json reports an oversized file.
    let mut body = String::new();
    file.take(STATE_LIMIT + 1)
        .read_to_string(&mut body)
        .map_err(io_error(&path))?;
    StreamState::from_json(&body)
}

/// Prints `position index rank worker` for every position the topology consumes (`index` is
/// the label for a point stream).
pub fn run(args: &StreamOrderArgs) -> Result<()> {
    let store = stores::open(&args.store)?;
    let ds = Dataset::open(&store, &args.reference)?;
    let (options, epoch, start) = match &args.from {
        Some(text) => {
            let state = read_state(text)?;
            let options = args.options(state.options.clone())?;
            state.check(&ds.id(), &options)?;
            (options, state.epoch, state.samples_seen)
        }
        None => (args.options(StreamOptions::default())?, args.epoch, 0),
    };
    let topology = Topology {
        world_size: args.world_size,
        workers: args.workers.max(1),
        batch_size: args.batch_size,
    };
    let layout = Layout::for_options(&ds, &options)?;
    let order = Arc::new(EpochOrder::new(&layout, &options, epoch)?);
    let plan = EpochPlan::new(Arc::clone(&order), topology, start)?;
    eprintln!(
        "epoch {epoch} of {}: {} samples in {} shards; {} partitions × {} positions (dropped {}, padded {}); \
         {} steps × {} ranks × {} from position {start} (tail: dropped {}, padded {}); \
         a consumer holds ≤ {} shards with {} steps in flight",
        ds.id().short(),
        order.samples(),
        layout.shards.len(),
        options.partitions,
        order.partition_len(),
        order.dropped(),
        order.padded(),
        plan.steps(),
        topology.world_size,
        topology.batch_size,
        plan.tail_dropped(),
        plan.tail_padded(),
        plan.resident_shards(args.lookahead),
        args.lookahead,
    );
    let mut cursor = order.cursor();
    let stdout = std::io::stdout();
    let mut out = BufWriter::with_capacity(1 << 20, stdout.lock());
    let written = (|| {
        for step in 0..plan.steps() {
            let worker = plan.worker_of(step);
            for rank in 0..topology.world_size {
                for p in plan.positions(rank, step) {
                    writeln!(out, "{p} {} {rank} {worker}", cursor.index_at(p))?;
                }
            }
        }
        out.flush()
    })();
    match written {
        // `stream-order … | head`: the reader has what it wanted.
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        other => other.map_err(io_error("<stdout>")),
    }
}
