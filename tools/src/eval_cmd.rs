//! `porepatch eval`: FPR95, its bootstrap interval, ROC AUC and AP of a descriptor on a
//! version's verification pairs, or of distances computed elsewhere (SPEC.md §8).

use crate::stores;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::ValueEnum;
use porepatch::describe::{open, ModelOptions};
use porepatch::eval::{
    evaluate, evaluate_dataset, read_distances, Compat, DatasetReport, EvalOptions, GroupReport,
    PairSet, Report,
};
use porepatch::{Dataset, Error};

/// Which FPR definition (`--compat`).
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum CompatArg {
    /// d* = the ceil(r·P)-th smallest positive distance; FPR = negatives with d ≤ d* / N.
    Exact,
    /// DagnyT/hardnet ErrorRateAt95Recall with a stable sort (ties split by input order).
    Hardnet,
    /// yuruntian/HyNet cal_fpr95 (the paper's FPR95): d* at 0-based index ceil(r·P) of the
    /// sorted positives, one later than exact.
    Hynet,
}

/// Which pairs table (`--pairs`).
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PairsArg {
    /// table:pairs (random test-split pairs, half matching).
    Random,
    /// table:pairs_hard (mined hard pairs; `porepatch mine` adds them).
    Hard,
}

/// Arguments of `porepatch eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Store directory (omit with --distances).
    #[arg(required_unless_present = "distances", conflicts_with = "distances")]
    pub store: Option<PathBuf>,
    /// Ref name or full version id (default: the only ref, or `main`).
    pub reference: Option<String>,
    /// Descriptor: raw, sift, rootsift, psift, psift-m3, or a TorchScript FILE.pt (needs --features tch).
    #[arg(long, required_unless_present = "distances")]
    pub descriptor: Option<String>,
    /// Pairs table to evaluate on.
    #[arg(long, value_enum, default_value = "random")]
    pub pairs: PairsArg,
    /// TorchScript models: input patch size.
    #[arg(long, default_value_t = 32, value_parser = input_size)]
    pub input_size: usize,
    /// TorchScript models: device (cpu, cuda, cuda:N; default cuda when available).
    #[arg(long)]
    pub device: Option<String>,
    /// Evaluate a distance file instead: CSV `distance,is_match` (with header) or .npy N×2 float.
    #[arg(long, value_name = "FILE")]
    pub distances: Option<PathBuf>,
    /// FPR definition.
    #[arg(long, value_enum, default_value = "exact")]
    pub compat: CompatArg,
    /// Recall at which FPR is reported.
    #[arg(long, default_value_t = 0.95)]
    pub recall: f64,
    /// Bootstrap replicates for the 95 % interval (0 = none).
    #[arg(long, default_value_t = 1000)]
    pub bootstrap: usize,
    /// Bootstrap seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

fn input_size(s: &str) -> Result<usize, String> {
    match s {
        "32" => Ok(32),
        "64" => Ok(64),
        _ => Err(format!("{s:?} is not 32 or 64")),
    }
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{:.2}", 100.0 * v))
}

fn num(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.4}"))
}

/// One table row: descriptor, pairs, FPR95 (%), 95 % CI, AUC, AP, patches/s.
fn row(cells: [String; 7]) -> String {
    format!(
        "{:<24} {:<8} {:>9} {:>17} {:>7} {:>7} {:>11}\n",
        cells[0], cells[1], cells[2], cells[3], cells[4], cells[5], cells[6]
    )
}

/// The text report: the header, the overall row, then one row per subject.
pub fn table(descriptor: &str, pairs: &str, speed: Option<f64>, r: &Report) -> String {
    let fpr_head = format!("FPR{} (%)", (r.recall * 100.0).round());
    let mut out = row([
        "descriptor".into(),
        "pairs".into(),
        fpr_head,
        "95 % CI".into(),
        "AUC".into(),
        "AP".into(),
        "patches/s".into(),
    ]);
    let ci = r.ci95.map_or("-".into(), |[lo, hi]| {
        format!("[{}, {}]", pct(Some(lo)), pct(Some(hi)))
    });
    out += &row([
        descriptor.into(),
        pairs.into(),
        pct(Some(r.fpr95)),
        ci,
        num(Some(r.auc)),
        num(Some(r.ap)),
        speed.map_or("-".into(), |s| format!("{s:.0}")),
    ]);
    for g in &r.per_subject {
        out += &subject_row(g);
    }
    out += &format!(
        "\n{} pairs ({} positives, {} negatives); compat {}; threshold {}; bootstrap {} (seed {})\n",
        r.pairs,
        r.positives,
        r.negatives,
        match r.compat {
            Compat::Exact => "exact",
            Compat::HardNet => "hardnet",
            Compat::HyNet => "hynet",
        },
        r.threshold,
        r.bootstrap,
        r.seed
    );
    out
}

fn subject_row(g: &GroupReport) -> String {
    let mut s = row([
        format!("  subject {}", g.subject),
        g.pairs.to_string(),
        pct(g.fpr95),
        "-".into(),
        num(g.auc),
        num(g.ap),
        "-".into(),
    ]);
    if let Some(note) = &g.note {
        s = format!("{}  ({note})\n", s.trim_end());
    }
    s
}

fn json_error(e: serde_json::Error) -> Error {
    Error::InvalidInput {
        what: "report".into(),
        value: "JSON".into(),
        rule: e.to_string(),
    }
}

/// Runs `porepatch eval`.
pub fn run(args: &EvalArgs) -> porepatch::Result<ExitCode> {
    let options = EvalOptions {
        compat: match args.compat {
            CompatArg::Exact => Compat::Exact,
            CompatArg::Hardnet => Compat::HardNet,
            CompatArg::Hynet => Compat::HyNet,
        },
        bootstrap: args.bootstrap,
        seed: args.seed,
        recall: args.recall,
    };
    if let Some(file) = &args.distances {
        let (d, m) = read_distances(file)?;
        let report = evaluate(&d, &m, None, &options)?;
        if args.json {
            crate::print_json(&serde_json::to_value(&report).map_err(json_error)?);
        } else {
            let name = file.file_name().map_or_else(
                || file.display().to_string(),
                |n| n.to_string_lossy().into_owned(),
            );
            print!("{}", table(&name, "file", None, &report));
        }
        return Ok(ExitCode::SUCCESS);
    }
    let (Some(store), Some(spec)) = (&args.store, &args.descriptor) else {
        return Err(Error::InvalidInput {
            what: "arguments".into(),
            value: "eval".into(),
            rule: "give STORE [REF] --descriptor D, or --distances FILE".into(),
        });
    };
    let store = stores::open(store)?;
    let name = crate::pick_ref(&store, args.reference.clone())?;
    let ds = Dataset::open(&store, &name)?;
    let descriptor = open(
        spec,
        &ModelOptions {
            input_size: args.input_size,
            device: args.device.clone(),
        },
    )?;
    let pairs = match args.pairs {
        PairsArg::Random => PairSet::Random,
        PairsArg::Hard => PairSet::Hard,
    };
    let bar = crate::progress::Bar::new();
    let report: DatasetReport = evaluate_dataset(&ds, descriptor.as_ref(), pairs, &options, &bar)?;
    drop(bar);
    if args.json {
        crate::print_json(&serde_json::to_value(&report).map_err(json_error)?);
    } else {
        print!(
            "{}",
            table(
                &report.descriptor,
                pairs.name(),
                Some(report.patches_per_second),
                &report.metrics
            )
        );
    }
    Ok(ExitCode::SUCCESS)
}
