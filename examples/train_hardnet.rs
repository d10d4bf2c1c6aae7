//! Trains an L2Net/HardNet-style descriptor with the HardNet loss on a PorePatch version, exports
//! it to TorchScript and evaluates FPR95 on the version's test pairs.
//!
//! ```text
//! source tools/setup-torch.sh
//! cargo run --release --features tch --example train_hardnet -- STORE REF [options]
//! porepatch eval STORE REF --descriptor model.pt        # the CLI built with --features tch
//! ```
//!
//! Options (defaults in brackets):
//!
//! * `--demo`: first build the demo version into STORE under REF (synth 4 subjects, ~1,500 dense
//!   points each, as `porepatch demo`; workspace in a temporary directory) unless REF exists.
//! * `--steps N` [300], `--batch B` [128 labels = 256 patches per step], `--lr X` [0.005, Adam],
//!   `--seed S` [0] (network init, dropout and sampler), `--width W` [8: channels of the first
//!   layers; HardNet is 32, which is ~16× slower on CPU], `--dim D` [128],
//!   `--input-size 32|64` [32], `--device cpu|cuda|cuda:N` [CUDA when available],
//!   `--threads N` [libtorch's default; 1 is often faster on a busy or 2-core machine, where
//!   libtorch's OpenMP pool competes with rayon], `--out FILE` [model.pt].
//! * `--stream`: take batches from `porepatch::stream` instead (a point stream of the train
//!   split, 2 views per point, cycle mode: prefetched shards, works on `s3://…` stores through the
//!   cache); `--resume STATE.json` continues a stopped run exactly, and `--save-state FILE`
//!   [stream-state.json] writes where the run stopped.
//!
//! Batches are HyNet-style point batches (B distinct 3D points × 2 patches from distinct images)
//! from the train split (`porepatch::sample::PointBatchSampler`); the loss takes the hardest
//! in-batch negative over rows and columns with margin 1 (`porepatch::tensor::
//! hardest_negative_loss`). The trained network is traced in eval mode into a TorchScript module
//! (`tch::CModule::create_by_tracing`, no Python involved) whose input is what
//! `porepatch::describe::torchscript` feeds a model: per-patch standardized f32 [B,1,S,S].

use std::path::PathBuf;
use std::time::Instant;

use porepatch::build::subjects::read_subjects;
use porepatch::build::version::{build_version, BuildOptions};
use porepatch::describe::torchscript::TorchScriptDescriptor;
use porepatch::describe::{Descriptor, ModelOptions};
use porepatch::eval::{evaluate_dataset, EvalOptions, PairSet};
use porepatch::sample::{PointBatchSampler, SamplerConfig};
use porepatch::stream::{LoaderOptions, StreamLoader, StreamOptions, StreamState, Topology};
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::tensor::net::{export_torchscript, L2Net, L2NetConfig};
use porepatch::tensor::{
    from_batch, from_stream_batch, hardest_negative_loss, parse_device, LossConfig, PatchFormat,
};
use porepatch::{Dataset, NoProgress, Normalize, RefExpect, Store};
use tch::nn::{self, ModuleT, OptimizerConfig};

type AnyResult<T> = Result<T, Box<dyn std::error::Error>>;

struct Args {
    store: PathBuf,
    reference: String,
    demo: bool,
    steps: usize,
    batch: usize,
    lr: f64,
    seed: u64,
    width: i64,
    dim: i64,
    input_size: usize,
    device: Option<String>,
    threads: Option<i32>,
    out: PathBuf,
    stream: bool,
    resume: Option<PathBuf>,
    save_state: PathBuf,
}

fn parse_args() -> AnyResult<Args> {
    let mut positional = Vec::new();
    let mut a = Args {
        store: PathBuf::new(),
        reference: String::new(),
        demo: false,
        steps: 300,
        batch: 128,
        lr: 0.005,
        seed: 0,
        width: 8,
        dim: 128,
        input_size: 32,
        device: None,
        threads: None,
        out: PathBuf::from("model.pt"),
        stream: false,
        resume: None,
        save_state: PathBuf::from("stream-state.json"),
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        let mut value = || it.next().ok_or_else(|| format!("{arg} needs a value"));
        match arg.as_str() {
            "--demo" => a.demo = true,
            "--steps" => a.steps = value()?.parse()?,
            "--batch" => a.batch = value()?.parse()?,
            "--lr" => a.lr = value()?.parse()?,
            "--seed" => a.seed = value()?.parse()?,
            "--width" => a.width = value()?.parse()?,
            "--dim" => a.dim = value()?.parse()?,
            "--input-size" => a.input_size = value()?.parse()?,
            "--device" => a.device = Some(value()?),
            "--threads" => a.threads = Some(value()?.parse()?),
            "--out" => a.out = PathBuf::from(value()?),
            "--stream" => a.stream = true,
            "--resume" => a.resume = Some(PathBuf::from(value()?)),
            "--save-state" => a.save_state = PathBuf::from(value()?),
            "-h" | "--help" => {
                println!("usage: train_hardnet STORE REF [--demo] [--steps N] [--batch B] [--lr X] [--seed S] [--width W] [--dim D] [--input-size 32|64] [--device DEV] [--threads N] [--out FILE] [--stream [--resume STATE] [--save-state FILE]]");
                std::process::exit(0);
            }
            s if s.starts_with("--") => return Err(format!("unknown option {s}").into()),
            _ => positional.push(arg),
        }
    }
    let [store, reference] = <[String; 2]>::try_from(positional)
        .map_err(|p| format!("expected STORE REF, got {p:?} (see --help)"))?;
    a.store = PathBuf::from(store);
    a.reference = reference;
    Ok(a)
}

/// Synth + build as `porepatch demo` does, into `store` under `reference`.
fn build_demo(store: &Store, reference: &str, seed: u64) -> AnyResult<()> {
    let ws = tempfile::tempdir()?;
    let synth = SynthOptions {
        subjects: 4,
        seed,
        dense_points: 1500,
        ..Default::default()
    };
    let start = Instant::now();
    generate_workspace(ws.path(), &synth, &NoProgress)?;
    let specs = read_subjects(&ws.path().join("subjects.toml"))?;
    let options = BuildOptions {
        dataset: "PorePatch-synthetic".into(),
        source_dataset: "porepatch synth".into(),
        pair_seed: seed,
        ..Default::default()
    };
    let report = build_version(
        store,
        &specs,
        &options,
        reference,
        RefExpect::Any,
        &NoProgress,
    )?;
    println!(
        "built demo version {} under {reference:?} in {:.1?}",
        report.version,
        start.elapsed()
    );
    Ok(())
}

/// Where batches come from: the random-access sampler, or a stream.
enum Batches {
    Sampler {
        sampler: Box<PointBatchSampler>,
        per_epoch: usize,
        step: usize,
    },
    Stream(Box<StreamLoader>),
}

impl Batches {
    fn new(ds: &Dataset, args: &Args, format: PatchFormat) -> AnyResult<Self> {
        if !args.stream {
            let config = SamplerConfig {
                labels_per_batch: args.batch,
                seed: args.seed,
                ..Default::default()
            };
            let sampler = PointBatchSampler::new(&ds.train(), config)?;
            let per_epoch = sampler.batches_per_epoch();
            if per_epoch == 0 {
                return Err(format!(
                    "the train split has fewer than {} usable labels",
                    args.batch
                )
                .into());
            }
            return Ok(Batches::Sampler {
                sampler: Box::new(sampler),
                per_epoch,
                step: 0,
            });
        }
        let ds = std::sync::Arc::new(Dataset::open(ds.store(), &ds.id().to_hex())?);
        let mut options = StreamOptions::seeded(args.seed);
        options.views = 2;
        options.split = Some(porepatch::format::Split::Train);
        let mut lo = LoaderOptions::default();
        if let PatchFormat::F32 { size, normalize } = format {
            lo.decode = porepatch::stream::Decode::F32 { size, normalize };
        }
        let topology = Topology::single(args.batch as u32);
        let state = match &args.resume {
            Some(path) => StreamState::from_json(&std::fs::read_to_string(path)?)?,
            None => StreamState::start(ds.id(), options, 0),
        };
        let loader = StreamLoader::resume(ds, &state, topology, 0, lo)?;
        if loader.plan().steps() == 0 && state.samples_seen == 0 {
            return Err(format!(
                "the train split has fewer than {} usable labels",
                args.batch
            )
            .into());
        }
        Ok(Batches::Stream(Box::new(loader)))
    }

    /// The next step's epoch, anchors and positives.
    fn next(
        &mut self,
        ds: &Dataset,
        format: PatchFormat,
        device: tch::Device,
    ) -> AnyResult<(u64, tch::Tensor, tch::Tensor)> {
        match self {
            Batches::Sampler {
                sampler,
                per_epoch,
                step,
            } => {
                let epoch = (*step / *per_epoch) as u64;
                let batch = sampler.batch(epoch, *step % *per_epoch)?;
                *step += 1;
                let (a, p) = from_batch(ds, &batch, format, device)?;
                Ok((epoch, a, p))
            }
            Batches::Stream(loader) => loop {
                match loader.next() {
                    Some(batch) => {
                        let batch = batch?;
                        let epoch = batch.epoch;
                        let views = from_stream_batch(&batch, device)?.chunk(2, 0);
                        loader.recycle(batch);
                        return Ok((epoch, views[0].shallow_clone(), views[1].shallow_clone()));
                    }
                    None => {
                        let next = loader.epoch() + 1;
                        loader.set_epoch(next)?;
                    }
                }
            },
        }
    }
}

fn main() -> AnyResult<()> {
    let args = parse_args()?;
    let store = Store::open_or_create(&args.store)?;
    if args.demo && Dataset::open(&store, &args.reference).is_err() {
        build_demo(&store, &args.reference, args.seed)?;
    }
    let ds = Dataset::open(&store, &args.reference)?;
    let device = parse_device(args.device.as_deref())?;
    println!(
        "{} patches, {} labels ({} train patches); device {device:?}",
        ds.len(),
        ds.num_labels(),
        ds.train().len()
    );

    if let Some(n) = args.threads {
        tch::set_num_threads(n);
    }
    tch::manual_seed(args.seed as i64);
    let vs = nn::VarStore::new(device);
    let config = L2NetConfig {
        width: args.width,
        dim: args.dim,
        input_size: args.input_size as i64,
        ..Default::default()
    };
    let net = L2Net::new(&vs.root(), config)?;
    let mut opt = nn::Adam::default().build(&vs, args.lr)?;
    let format = PatchFormat::F32 {
        size: args.input_size,
        normalize: Normalize::PerPatch,
    };
    let mut batches = Batches::new(&ds, &args, format)?;
    let loss_config = LossConfig::default();
    let start = Instant::now();
    for step in 0..args.steps {
        let (epoch, anchors, positives) = batches.next(&ds, format, device)?;
        let da = net.forward_t(&anchors, true);
        let dp = net.forward_t(&positives, true);
        let loss = hardest_negative_loss(&da, &dp, &loss_config)?;
        opt.backward_step(&loss);
        if step % 25 == 0 || step + 1 == args.steps {
            println!(
                "step {step:5}  epoch {epoch:3}  loss {:.4}  {:.1?}",
                loss.double_value(&[]),
                start.elapsed()
            );
        }
    }
    if let Batches::Stream(loader) = &batches {
        std::fs::write(&args.save_state, loader.state().to_json())?;
        println!(
            "stream state saved to {} (continue with --resume)",
            args.save_state.display()
        );
    }

    export_torchscript(&net, device, &args.out)?;
    println!("saved TorchScript to {}", args.out.display());
    let options = ModelOptions {
        input_size: args.input_size,
        device: args.device.clone(),
    };
    let model = TorchScriptDescriptor::load(&args.out, &options)?;
    let report = evaluate_dataset(
        &ds,
        &model as &dyn Descriptor,
        PairSet::Random,
        &EvalOptions::default(),
        &NoProgress,
    )?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    println!(
        "evaluate again with: porepatch eval {} {} --descriptor {}",
        args.store.display(),
        args.reference,
        args.out.display()
    );
    Ok(())
}
