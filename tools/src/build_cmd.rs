//! `porepatch build`, `porepatch synth` and the synth → build demo.

use crate::stores;
use std::path::{Path, PathBuf};

use clap::Args;
use porepatch::build::pipeline::PipelineOptions;
use porepatch::build::subjects::read_subjects;
use porepatch::build::subjects::SubjectSpec;
use porepatch::build::timing::Stage;
use porepatch::build::units::{assignment, plan, Plan, Unit, UnitReport};
use porepatch::build::version::{
    build_unit, build_version, commit_version, BuildOptions, BuildReport, CommitReport,
};
use porepatch::format::manifest::Generator;
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{ObjectId, RefExpect, Result, Store};

use crate::progress::Bar;

/// Options of `porepatch build`.
#[derive(Args, Debug)]
pub struct BuildArgs {
    /// Workspace root holding `subjects.toml` (or pass --subjects).
    #[arg(long)]
    pub workspace: PathBuf,
    /// Store to write (a directory or a URL; created if missing).
    #[arg(long)]
    pub store: PathBuf,
    /// Ref to point at the new version (a whole build, or --commit).
    #[arg(long = "ref", required_unless_present_any = ["unit", "plan"])]
    pub reference: Option<String>,
    /// Build only the subjects of unit I (0-based) of --units N, store their results, and
    /// commit nothing (a Slurm array task, a Kubernetes Indexed Job pod, a Ray task).
    #[arg(long, value_name = "I", requires = "units", conflicts_with_all = ["commit", "plan", "no_cache", "reference"])]
    pub unit: Option<usize>,
    /// Number of units the build is split into (with --unit or --plan; with --commit, names
    /// the units to re-run when results are missing).
    #[arg(long, value_name = "N")]
    pub units: Option<usize>,
    /// The reducer: commit the version from the units' stored results (exit 5, naming the
    /// subjects, when any is missing).
    #[arg(long, conflicts_with_all = ["plan", "no_cache"])]
    pub commit: bool,
    /// Print the assignment of subjects to --units N units and which are done; build nothing.
    #[arg(long, requires = "units")]
    pub plan: bool,
    /// Print --plan, --unit or --commit as JSON.
    #[arg(long)]
    pub json: bool,
    /// Subject list (default: WORKSPACE/subjects.toml).
    #[arg(long)]
    pub subjects: Option<PathBuf>,
    /// Version label.
    #[arg(long, default_value = "v1")]
    pub label: String,
    /// Dataset name.
    #[arg(long, default_value = "PorePatch")]
    pub dataset: String,
    /// Source data set recorded in the provenance.
    #[arg(long, default_value = "NeRSemble")]
    pub source_dataset: String,
    /// Generating descriptor name.
    #[arg(long, default_value = "PSIFT")]
    pub generator: String,
    /// Generating descriptor architecture.
    #[arg(long, default_value = "handcrafted")]
    pub generator_arch: String,
    /// Weights file of the generating descriptor (hashed with BLAKE3).
    #[arg(long)]
    pub generator_weights: Option<PathBuf>,
    /// Ref or version id the descriptor was trained on (in this store).
    #[arg(long)]
    pub trained_on: Option<String>,
    /// Parent version (ref or id in this store); repeatable.
    #[arg(long)]
    pub parent: Vec<String>,
    /// Anchor threshold in pixels.
    #[arg(long, default_value_t = 5.0)]
    pub anchor_threshold: f64,
    /// Minimum views per point.
    #[arg(long, default_value_t = 2)]
    pub min_views: usize,
    /// Subjects with fewer dense points fail.
    #[arg(long, default_value_t = 100)]
    pub min_dense_points: usize,
    /// DoG contrast threshold (intensities in [0, 1]).
    #[arg(long, conflicts_with = "target_keypoints")]
    pub contrast_threshold: Option<f32>,
    /// Detect with PSIFT's detector (the paper's parameters), its threshold searched for this
    /// many keypoints on the frontal image, instead of the fixed-threshold DoG.
    #[arg(long, value_name = "N")]
    pub target_keypoints: Option<usize>,
    /// Verification pairs over the test split.
    #[arg(long, default_value_t = 100_000)]
    pub pairs: usize,
    /// Pair seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Recompute every subject (ignore and do not fill the build cache).
    #[arg(long)]
    pub no_cache: bool,
    /// Only update the ref if it currently holds this version id (compare-and-swap).
    #[arg(long)]
    pub expect: Option<String>,
}

fn resolve(store: &Store, name: &str) -> Result<ObjectId> {
    store.resolve(name)
}

/// BLAKE3 of a descriptor's weights file (`provenance.generator.weights_blake3`).
pub fn hash_weights(path: &Path) -> Result<ObjectId> {
    let bytes = std::fs::read(path).map_err(|e| porepatch::Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    Ok(ObjectId::of(&bytes))
}

/// The subject list and options of `porepatch build`.
fn build_inputs(args: &BuildArgs, store: &Store) -> Result<(Vec<SubjectSpec>, BuildOptions)> {
    let list = args
        .subjects
        .clone()
        .unwrap_or_else(|| args.workspace.join("subjects.toml"));
    let specs = read_subjects(&list)?;
    let weights = args
        .generator_weights
        .as_deref()
        .map(hash_weights)
        .transpose()?;
    let trained_on = args
        .trained_on
        .as_deref()
        .map(|r| resolve(store, r))
        .transpose()?;
    let parents = args
        .parent
        .iter()
        .map(|r| resolve(store, r))
        .collect::<Result<Vec<_>>>()?;
    let mut pipeline = PipelineOptions {
        anchor_threshold_px: args.anchor_threshold,
        min_views: args.min_views,
        min_dense_points: args.min_dense_points,
        ..Default::default()
    };
    if let Some(c) = args.contrast_threshold {
        pipeline.dog.contrast_threshold = c;
    }
    pipeline.psift = args
        .target_keypoints
        .map(|target| porepatch::build::psift::PsiftOptions {
            target,
            upsample: true,
        });
    let options = BuildOptions {
        pipeline,
        dataset: args.dataset.clone(),
        label: args.label.clone(),
        generator: Generator {
            name: args.generator.clone(),
            architecture: args.generator_arch.clone(),
            weights_blake3: weights,
            trained_on,
        },
        source_dataset: args.source_dataset.clone(),
        parents,
        pairs: args.pairs,
        pair_seed: args.seed,
        use_cache: !args.no_cache,
        ..Default::default()
    };
    Ok((specs, options))
}

fn expect_of(args: &BuildArgs) -> Result<RefExpect> {
    Ok(match &args.expect {
        Some(id) => RefExpect::Is(ObjectId::parse(id)?),
        None => RefExpect::Any,
    })
}

/// The ref of a whole build or a commit (clap requires it unless --unit or --plan).
fn reference(args: &BuildArgs) -> Result<&str> {
    args.reference.as_deref().ok_or_else(|| {
        porepatch::Error::input(
            "--ref",
            "<absent>",
            "a build or --commit names the ref to set",
        )
    })
}

/// Runs `porepatch build` (a whole build in this process).
pub fn run_build(args: &BuildArgs) -> Result<BuildReport> {
    let store = stores::open_or_create(&args.store)?;
    let (specs, options) = build_inputs(args, &store)?;
    let bar = Bar::new();
    let report = build_version(
        &store,
        &specs,
        &options,
        reference(args)?,
        expect_of(args)?,
        &bar,
    )?;
    drop(bar);
    Ok(report)
}

/// What `porepatch build` did in one of its modes.
pub enum BuildOutcome {
    /// A whole build.
    Built(BuildReport),
    /// One unit.
    Unit(Unit, UnitReport),
    /// The reducer.
    Committed(CommitReport),
    /// The plan.
    Planned(Plan),
}

/// Runs `porepatch build` in the mode its flags name.
pub fn run(args: &BuildArgs) -> Result<BuildOutcome> {
    if !(args.unit.is_some() || args.commit || args.plan) {
        return run_build(args).map(BuildOutcome::Built);
    }
    let store = stores::open_or_create(&args.store)?;
    let (specs, options) = build_inputs(args, &store)?;
    if args.plan {
        // Invariant: clap requires --units with --plan.
        let units = args.units.unwrap_or(1);
        let p = plan(
            &store,
            &specs,
            &options.pipeline,
            options.shard_bytes,
            units,
        )?;
        return Ok(BuildOutcome::Planned(p));
    }
    let bar = Bar::new();
    let outcome = if let Some(index) = args.unit {
        // Invariant: clap requires --units with --unit.
        let unit = Unit::new(index, args.units.unwrap_or(0))?;
        BuildOutcome::Unit(unit, build_unit(&store, &specs, &options, unit, &bar)?)
    } else {
        let committed = commit_version(
            &store,
            &specs,
            &options,
            reference(args)?,
            expect_of(args)?,
            &bar,
        );
        if let (Err(porepatch::Error::Incomplete { missing, .. }), Some(n)) =
            (&committed, args.units)
        {
            eprint!("{}", rerun_hint(&specs, missing, n));
        }
        BuildOutcome::Committed(committed?)
    };
    drop(bar);
    Ok(outcome)
}

/// Which units to re-run for the `missing` subjects of a build split into `n` units (from the
/// assignment alone: the reducer already derived the keys).
fn rerun_hint(specs: &[SubjectSpec], missing: &[(String, String)], n: usize) -> String {
    let ids: std::collections::BTreeSet<&str> = missing.iter().map(|(id, _)| id.as_str()).collect();
    let units: std::collections::BTreeSet<usize> = assignment(specs, n)
        .into_iter()
        .filter(|(id, _)| ids.contains(id.as_str()))
        .map(|(_, unit)| unit)
        .collect();
    let list: Vec<String> = units.iter().map(|u| u.to_string()).collect();
    format!(
        "re-run units {} of {n} (porepatch build ... --unit I --units {n}), then commit again\n",
        list.join(",")
    )
}

/// The text of a plan: one line per unit.
pub fn plan_text(p: &Plan) -> String {
    let mut out = format!(
        "{} subjects in {} units, {} done; units to run: {}\n",
        p.subjects.len(),
        p.units,
        p.done,
        if p.units_to_run.is_empty() {
            "none (commit)".to_string()
        } else {
            p.units_to_run
                .iter()
                .map(|u| u.to_string())
                .collect::<Vec<_>>()
                .join(",")
        }
    );
    for unit in 0..p.units {
        let mine: Vec<String> = p
            .subjects
            .iter()
            .filter(|s| s.unit == unit)
            .map(|s| format!("{}{}", s.id, if s.done { "" } else { "*" }))
            .collect();
        out += &format!("unit {unit}: {}\n", mine.join(" "));
    }
    out += "(* = not done)\n";
    out
}

/// A report as JSON.
pub fn to_value(value: &impl serde::Serialize) -> serde_json::Value {
    // Invariant: plans and commit reports are plain structs of strings and numbers.
    serde_json::to_value(value).expect("report serializes")
}

/// The text of a unit's report.
pub fn unit_text(unit: Unit, r: &UnitReport, wall: f64) -> String {
    let mut out = format!(
        "unit {} of {}: {} subjects ({} computed, {} reused, {} failed), {} patches in {wall:.1} s\n",
        unit.index,
        unit.count,
        r.parts.len(),
        r.computed,
        r.reused,
        r.failed.len(),
        r.patches
    );
    for (id, reason) in &r.failed {
        out += &format!("  failed {id}: {reason}\n");
    }
    out
}

/// A unit's report as JSON.
pub fn unit_json(unit: Unit, r: &UnitReport, wall: f64) -> serde_json::Value {
    serde_json::json!({
        "unit": unit.index,
        "units": unit.count,
        "subjects": r.parts.iter().map(|p| p.id.clone()).collect::<Vec<_>>(),
        "computed": r.computed,
        "reused": r.reused,
        "failed": r.failed.iter().map(|(id, why)| serde_json::json!({"id": id, "reason": why})).collect::<Vec<_>>(),
        "patches": r.patches,
        "seconds": wall,
    })
}

/// A one-paragraph summary of a build.
pub fn build_summary(report: &BuildReport, wall: f64) -> String {
    let mut out = format!(
        "built {} patches in {wall:.1} s ({:.0} patches/s): {} subjects computed, {} from cache, {} failed\n",
        report.patches,
        report.patches as f64 / wall.max(1e-9),
        report.computed,
        report.cached,
        report.failed.len()
    );
    for (id, reason) in &report.failed {
        out += &format!("  failed {id}: {reason}\n");
    }
    let stages: Vec<String> = Stage::ALL
        .iter()
        .map(|s| format!("{} {:.2}s", s.name(), report.timings.get(*s).as_secs_f64()))
        .collect();
    out += &format!("stage times (summed over threads): {}\n", stages.join(", "));
    out
}

/// Options of `porepatch synth`.
#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Workspace directory to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of subjects.
    #[arg(long, default_value_t = 4)]
    pub subjects: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Image width.
    #[arg(long)]
    pub width: Option<u32>,
    /// Image height.
    #[arg(long)]
    pub height: Option<u32>,
    /// Dense points per subject.
    #[arg(long)]
    pub dense_points: Option<usize>,
    /// Every k-th subject goes to the test split (0 = none).
    #[arg(long)]
    pub test_every: Option<usize>,
    /// Every k-th subject gets a broken reconstruction (0 = none).
    #[arg(long)]
    pub fail_every: Option<usize>,
}

/// Runs `porepatch synth`.
pub fn run_synth(args: &SynthArgs) -> Result<porepatch::synth::SynthSummary> {
    let mut options = SynthOptions {
        subjects: args.subjects,
        seed: args.seed,
        ..Default::default()
    };
    if let Some(w) = args.width {
        options.width = w;
    }
    if let Some(h) = args.height {
        options.height = h;
    }
    if let Some(d) = args.dense_points {
        options.dense_points = d;
    }
    if let Some(t) = args.test_every {
        options.test_every = t;
    }
    if let Some(f) = args.fail_every {
        options.fail_every = f;
    }
    let bar = Bar::new();
    let summary = generate_workspace(&args.out, &options, &bar)?;
    drop(bar);
    Ok(summary)
}

/// The demo: synth 4 small subjects next to the store, build v1 with PSIFT-style keypoints.
pub fn run_demo(
    store: &Path,
    workspace: &Path,
    reference: &str,
    subjects: usize,
    seed: u64,
) -> Result<BuildReport> {
    // Small enough to finish in well under a minute on 2 cores: ~1,500 dense points per subject.
    run_synth(&SynthArgs {
        out: workspace.to_path_buf(),
        subjects,
        seed,
        width: None,
        height: None,
        dense_points: Some(1500),
        test_every: None,
        fail_every: None,
    })?;
    run_build(&BuildArgs {
        workspace: workspace.to_path_buf(),
        store: store.to_path_buf(),
        reference: Some(reference.to_string()),
        unit: None,
        units: None,
        commit: false,
        plan: false,
        json: false,
        subjects: None,
        label: "v1".into(),
        dataset: "PorePatch-synthetic".into(),
        source_dataset: "porepatch synth".into(),
        generator: "PSIFT".into(),
        generator_arch: "handcrafted".into(),
        generator_weights: None,
        trained_on: None,
        parent: Vec::new(),
        anchor_threshold: 5.0,
        min_views: 2,
        min_dense_points: 100,
        contrast_threshold: None,
        target_keypoints: None,
        pairs: 100_000,
        seed,
        no_cache: false,
        expect: None,
    })
}
