//! `porepatch dmce`: one Data-Model Co-Evolution round (library: `porepatch::dmce`): every
//! candidate's features, pycolmap mapping and metrics per subject, the selection rule, and the
//! build of the next version with the winner recorded as its generator.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Args;
use porepatch::build::subjects::read_subjects;
use porepatch::build::version::{build_version, BuildOptions};
use porepatch::dmce::{
    evaluate_candidates, prepare_next_build, render_selection, render_table, RoundCandidate,
    RoundOptions,
};
use porepatch::format::manifest::Generator;
use porepatch::{Error, RefExpect, Result};
use serde_json::json;

use crate::dmce_cmd::MatchingArgs;
use crate::progress::Bar;
use crate::stores;

/// Arguments of `porepatch dmce`.
#[derive(Args, Debug)]
pub struct DmceArgs {
    /// Workspace root holding `subjects.toml` (one COLMAP workspace per subject).
    #[arg(long)]
    workspace: PathBuf,
    /// Subject list (default: WORKSPACE/subjects.toml).
    #[arg(long)]
    subjects: Option<PathBuf>,
    /// Store holding the version the candidates were trained on; the next version goes there.
    #[arg(long)]
    store: PathBuf,
    /// The version (ref or id) the candidates were trained on: the next version's parent and,
    /// for trained models, its generator's `trained_on`.
    #[arg(long = "from", value_name = "REF")]
    from: String,
    /// Candidate descriptors, comma-separated: TorchScript FILE.pt (needs --features tch) or
    /// built-in names (raw, sift, rootsift, psift, psift-m3).
    #[arg(long, value_delimiter = ',', required = true)]
    candidates: Vec<String>,
    /// Ref for the next version.
    #[arg(long = "ref", value_name = "NEXT")]
    reference: String,
    /// Label of the next version.
    #[arg(long, default_value = "next")]
    label: String,
    /// Architecture recorded for a .pt winner (built-ins are `handcrafted`).
    #[arg(long, default_value = "torchscript")]
    arch: String,
    /// Work directory for databases, models and the next build's workspaces [default:
    /// WORKSPACE/dmce].
    #[arg(long)]
    work: Option<PathBuf>,
    /// The mapper command: program and leading arguments (whitespace-separated); `--db`,
    /// `--images`, `--out` follow.
    #[arg(long, default_value = "python3 tools/dmce_map.py")]
    mapper: String,
    /// Selection tolerance τ (the paper's 5 %).
    #[arg(long, default_value_t = 0.05)]
    tolerance: f64,
    /// Sparse points need this many views to enter the next version's point cloud.
    #[arg(long, default_value_t = 2)]
    min_views: usize,
    /// Verification pairs over the next version's test split.
    #[arg(long, default_value_t = 100_000)]
    pairs: usize,
    #[command(flatten)]
    matching: MatchingArgs,
    /// Print the round's report as JSON.
    #[arg(long)]
    json: bool,
}

fn is_model_file(spec: &str) -> bool {
    spec.to_ascii_lowercase().ends_with(".pt")
}

/// The name a candidate goes by: a model file's stem, or the built-in's name.
fn candidate_name(spec: &str) -> String {
    if is_model_file(spec) {
        Path::new(spec)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| spec.to_string())
    } else {
        spec.to_string()
    }
}

/// Runs `porepatch dmce`.
pub fn run(args: &DmceArgs) -> Result<()> {
    let store = stores::open(&args.store)?;
    let from = store.resolve(&args.from)?;
    let list = args
        .subjects
        .clone()
        .unwrap_or_else(|| args.workspace.join("subjects.toml"));
    let subjects = read_subjects(&list)?;
    let names: Vec<String> = args.candidates.iter().map(|c| candidate_name(c)).collect();
    if let Some(dup) = names
        .iter()
        .enumerate()
        .find(|(i, n)| names[..*i].contains(n))
    {
        return Err(Error::input("--candidates", dup.1, "names must differ"));
    }
    let model_options = args.matching.model_options();
    let descriptors = args
        .candidates
        .iter()
        .map(|c| porepatch::describe::open(c, &model_options))
        .collect::<Result<Vec<_>>>()?;
    let candidates: Vec<RoundCandidate<'_>> = names
        .iter()
        .zip(&descriptors)
        .map(|(name, d)| RoundCandidate {
            name: name.clone(),
            descriptor: d.as_ref(),
        })
        .collect();
    let work = args
        .work
        .clone()
        .unwrap_or_else(|| args.workspace.join("dmce"));
    let options = RoundOptions {
        work: work.clone(),
        mapper: args.mapper.split_whitespace().map(String::from).collect(),
        features: args.matching.feature_options(true)?,
        tolerance: args.tolerance,
    };
    let bar = Bar::new();
    let round = evaluate_candidates(&subjects, &candidates, &options, &bar)?;
    drop(bar);

    let t = Instant::now();
    let (specs, cloud) = prepare_next_build(&subjects, &work, round.winner, args.min_views)?;
    let spec = &args.candidates[round.winner];
    let trained = is_model_file(spec);
    let weights = trained
        .then(|| crate::build_cmd::hash_weights(Path::new(spec)))
        .transpose()?;
    let mut recorded = BTreeMap::new();
    recorded.insert(
        "dmce".to_string(),
        json!({
            "candidates": names,
            "selected": round.selection.winner,
            "tolerance": args.tolerance,
            "point_cloud": "sparse points of the winner's reconstruction, visibility from their tracks (no dense MVS)",
            "min_views": args.min_views,
        }),
    );
    let build = BuildOptions {
        label: args.label.clone(),
        generator: Generator {
            name: round.selection.winner.clone(),
            architecture: if trained {
                args.arch.clone()
            } else {
                "handcrafted".into()
            },
            weights_blake3: weights,
            trained_on: trained.then_some(from),
        },
        parents: vec![from],
        pairs: args.pairs,
        recorded,
        ..Default::default()
    };
    let bar = Bar::new();
    let built = build_version(
        &store,
        &specs,
        &build,
        &args.reference,
        RefExpect::Any,
        &bar,
    )?;
    drop(bar);
    let build_seconds = t.elapsed().as_secs_f64();

    if args.json {
        let value = json!({
            "round": round,
            "cloud": cloud,
            "next": {
                "ref": args.reference,
                "version": built.version.to_hex(),
                "patches": built.patches,
                "failed": built.failed,
                "seconds": build_seconds,
            },
        });
        // Invariant: the report is numbers, strings and lists.
        println!(
            "{}",
            serde_json::to_string_pretty(&value).expect("report serializes")
        );
        return Ok(());
    }
    for c in &round.candidates {
        let s = &c.seconds;
        println!(
            "== {} (features {:.1} s, mapping {:.1} s, metrics {:.1} s)",
            c.name, s.features, s.mapping, s.metrics
        );
        print!("{}", render_table(&c.table));
    }
    print!("{}", render_selection(&round.selection));
    println!(
        "next version {} at ref {}: {} patches from {} sparse points ({} with fewer than {} views left out), built in {:.1} s; generator {}",
        built.version,
        args.reference,
        built.patches,
        cloud.points,
        cloud.skipped,
        args.min_views,
        build_seconds,
        round.selection.winner
    );
    for (id, reason) in &built.failed {
        println!("  failed {id}: {reason}");
    }
    Ok(())
}
