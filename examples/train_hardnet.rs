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
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::tensor::net::{export_torchscript, L2Net, L2NetConfig};
use porepatch::tensor::{from_batch, hardest_negative_loss, parse_device, LossConfig, PatchFormat};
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
            "-h" | "--help" => {
                println!("usage: train_hardnet STORE REF [--demo] [--steps N] [--batch B] [--lr X] [--seed S] [--width W] [--dim D] [--input-size 32|64] [--device DEV] [--threads N] [--out FILE]");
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
    let sampler = PointBatchSampler::new(
        &ds.train(),
        SamplerConfig {
            labels_per_batch: args.batch,
            seed: args.seed,
            ..Default::default()
        },
    )?;
    let per_epoch = sampler.batches_per_epoch();
    if per_epoch == 0 {
        return Err(format!(
            "the train split has fewer than {} usable labels",
            args.batch
        )
        .into());
    }
    let mut opt = nn::Adam::default().build(&vs, args.lr)?;
    let format = PatchFormat::F32 {
        size: args.input_size,
        normalize: Normalize::PerPatch,
    };
    let loss_config = LossConfig::default();
    let start = Instant::now();
    for step in 0..args.steps {
        let batch = sampler.batch((step / per_epoch) as u64, step % per_epoch)?;
        let (anchors, positives) = from_batch(&ds, &batch, format, device)?;
        let da = net.forward_t(&anchors, true);
        let dp = net.forward_t(&positives, true);
        let loss = hardest_negative_loss(&da, &dp, &loss_config)?;
        opt.backward_step(&loss);
        if step % 25 == 0 || step + 1 == args.steps {
            println!(
                "step {step:5}  epoch {:3}  loss {:.4}  {:.1?}",
                step / per_epoch,
                loss.double_value(&[]),
                start.elapsed()
            );
        }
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
