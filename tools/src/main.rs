//! `porepatch`: a thin command-line layer over the `porepatch` library.

mod build_cmd;
mod convert_cmd;
mod diff_cmd;
mod dmce_cmd;
mod dmce_round_cmd;
mod eval_cmd;
mod exit;
mod mine_cmd;
mod progress;
mod report;
mod stores;
mod stream_cmd;
mod transfer_cmd;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::{Dataset, Encoding, Progress, Store};

#[derive(Parser)]
#[command(
    name = "porepatch",
    version,
    about = "PorePatch datasets: content-addressed, sharded, memory-mapped pore-scale face patches"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// A setting for remote stores, KEY=VALUE (repeatable): object_store's keys (endpoint,
    /// region, allow_http, access_key_id, timeout, …) and porepatch's retries, retry_timeout_s,
    /// concurrency. The backend's environment variables (AWS_*, GOOGLE_*, AZURE_*) apply too.
    #[arg(long = "store-option", global = true, value_name = "KEY=VALUE")]
    store_options: Vec<String>,
    /// Where remote stores' objects are cached (default $XDG_CACHE_HOME/porepatch).
    #[arg(long, global = true, value_name = "DIR")]
    cache_dir: Option<PathBuf>,
    /// Most bytes the cache may hold, e.g. 20g (least recently used objects are evicted; never
    /// one in use).
    #[arg(long, global = true, value_name = "SIZE")]
    cache_limit: Option<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Show a version: the paper's Table-2 statistics, provenance and objects.
    #[command(
        after_help = "Example:\n  porepatch info demo-store demo\n  porepatch info demo-store --json | jq .manifest.stats"
    )]
    Info {
        /// Store directory (or file:// URL).
        store: PathBuf,
        /// Ref name or full version id (default: the only ref, or `main`).
        reference: Option<String>,
        /// Print JSON (version id, store, full manifest) instead of text.
        #[arg(long)]
        json: bool,
    },
    /// List the versions reachable from refs, newest first, with parents and generator.
    #[command(after_help = "Example:\n  porepatch log demo-store")]
    Log {
        /// Store directory.
        store: PathBuf,
    },
    /// Re-hash every object and check every ref and manifest; exit 1 if anything is wrong.
    #[command(after_help = "Example:\n  porepatch verify demo-store")]
    Verify {
        /// Store directory.
        store: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Delete objects unreachable from refs (and temp files of interrupted writers).
    #[command(
        after_help = "Example:\n  porepatch gc demo-store\n  porepatch gc s3://bucket/pp --dry-run --grace 2h"
    )]
    Gc {
        /// Store directory or URL.
        store: PathBuf,
        /// Count what would be deleted; delete nothing.
        #[arg(long)]
        dry_run: bool,
        /// Remote stores: keep unreachable objects younger than this (a push in flight).
        #[arg(long, default_value = "1h")]
        grace: humantime::Duration,
    },
    /// Send versions to another store (only objects it lacks), then move its refs.
    #[command(
        after_help = "Example:\n  porepatch push demo-store s3://bucket/porepatch demo\n  porepatch push demo-store s3://bucket/porepatch --dry-run"
    )]
    Push(transfer_cmd::TransferArgs),
    /// Fetch versions from another store (the same copy as push, the other way).
    #[command(after_help = "Example:\n  porepatch pull s3://bucket/porepatch local-store demo")]
    Pull(transfer_cmd::TransferArgs),
    /// Copy a store's refs and what they need into a new local store.
    #[command(after_help = "Example:\n  porepatch clone s3://bucket/porepatch local-store")]
    Clone(transfer_cmd::CloneArgs),
    /// Build a version from COLMAP workspaces (the paper's ConstructPatchDataset).
    #[command(
        after_help = "Example:\n  porepatch synth --out ws\n  porepatch build --workspace ws --store store --ref v1 --generator PSIFT\n\nAcross machines (README, \"Building on a cluster\"):\n  porepatch build --workspace ws --store s3://bucket/pp --plan --units 8\n  porepatch build --workspace ws --store s3://bucket/pp --unit 3 --units 8\n  porepatch build --workspace ws --store s3://bucket/pp --ref v1 --commit"
    )]
    Build(Box<build_cmd::BuildArgs>),
    /// Generate synthetic multi-view face workspaces (images, sparse model, fused.ply + .vis).
    #[command(after_help = "Example:\n  porepatch synth --out ws --subjects 4 --seed 7")]
    Synth(build_cmd::SynthArgs),
    /// Mine hard verification pairs with a descriptor into a derived version (table pairs_hard).
    #[command(
        after_help = "Example:\n  porepatch mine demo-store demo --descriptor sift --k 4 --ref demo-hard\n  porepatch eval demo-store demo-hard --descriptor sift --pairs hard"
    )]
    Mine(mine_cmd::MineArgs),
    /// FPR95 (95 % bootstrap CI), ROC AUC and AP of a descriptor on a version's pairs, or of a distance file.
    #[command(
        after_help = "Example:\n  porepatch eval demo-store demo --descriptor sift\n  porepatch eval demo-store demo --descriptor raw --pairs random --compat hardnet --json\n  porepatch eval --distances dists.npy --compat hardnet"
    )]
    Eval(eval_cmd::EvalArgs),
    /// Export a version to another layout (UBC PhotoTour for torchvision, HardNet, HyNet).
    #[command(
        after_help = "Example:\n  porepatch export ubc demo-store demo --out ubc/liberty\n  porepatch export ubc demo-store demo --out ubc/liberty --split test --pairs 1000,100000 --force"
    )]
    Export(convert_cmd::ExportArgs),
    /// Import another layout (UBC PhotoTour: Liberty, Notre Dame, Yosemite) as a version.
    #[command(
        after_help = "Example:\n  porepatch import ubc ubc/liberty --store ubc-store --ref liberty --name liberty"
    )]
    Import(convert_cmd::ImportArgs),
    /// What changed between two versions: lineage, Table 2, subjects, objects and push cost,
    /// persisted 3D points, patch centres, verification pairs.
    #[command(
        after_help = "Example:\n  porepatch diff demo-store demo v2 --stat\n  porepatch diff demo-store demo v2 --md > CHANGELOG.md\n  porepatch diff s3://bucket/pp v1 v2 --json --pixels"
    )]
    Diff(diff_cmd::DiffArgs),
    /// Reconstruction metrics of a COLMAP workspace (ETH benchmark / the paper's Tables 4, 6):
    /// registered images, sparse points, track length, reprojection error, dense points, inliers.
    #[command(
        after_help = "Example:\n  porepatch recon-metrics ws/s000\n  porepatch recon-metrics ws/s000/sparse/0 --db ws/s000/database.db --json\n  porepatch recon-metrics --subjects ws/subjects.toml --json > hynet.json"
    )]
    ReconMetrics(dmce_cmd::ReconMetricsArgs),
    /// Detect, describe and match a workspace's images with any descriptor into a COLMAP
    /// database (mutual nearest neighbours, ratio 0.8, ≥ 15 matches; the ETH recipe).
    #[command(
        after_help = "Example:\n  porepatch features --workspace ws/s000 --descriptor sift --db ws/s000/database.db\n  porepatch features --workspace ws/s000 --descriptor hynet.pt --db hynet.db --overwrite --json"
    )]
    Features(dmce_cmd::FeaturesArgs),
    /// Pick the next version's descriptor from recon-metrics JSON (the paper's rule: dense
    /// points, within 5 % sparse points, then reprojection error).
    #[command(
        after_help = "Example:\n  porepatch select hynet=hynet.json afsrnet=afsrnet.json\n  porepatch select a=a.json b=b.json --tolerance 0.05 --json"
    )]
    Select(dmce_cmd::SelectArgs),
    /// One DMCE round: each candidate's features, pycolmap mapping and metrics per subject, the
    /// selection rule, and the next version built from the winner's reconstructions.
    #[command(
        after_help = "Example:\n  porepatch dmce --workspace ws --store demo-store --from demo --candidates untrained.pt,trained.pt --ref v2\n  porepatch dmce --workspace ws --store demo-store --from demo --candidates sift,raw --ref v2 --target-keypoints 1500 --json"
    )]
    Dmce(dmce_round_cmd::DmceArgs),
    /// Print an epoch's streaming order: `position index rank worker` per sample.
    #[command(
        after_help = "Example:\n  porepatch stream-order demo-store demo --seed 7 --epoch 2 --world-size 2 --workers 3 --batch-size 64\n  porepatch stream-order demo-store demo --world-size 4 --batch-size 64 --from state.json"
    )]
    StreamOrder(stream_cmd::StreamOrderArgs),
    /// Synthesize 4 small subjects, build v1 from them with PSIFT-style keypoints and show it.
    #[command(
        after_help = "Example:\n  porepatch demo --out /tmp/pp-demo\n  porepatch demo --procedural --out /tmp/pp-fast --subjects 8"
    )]
    Demo {
        /// Store directory to write (created if missing).
        #[arg(long, default_value = "demo-store")]
        out: PathBuf,
        /// Workspace directory for the synthetic subjects (default: OUT-workspace).
        #[arg(long)]
        workspace: Option<PathBuf>,
        /// Ref to point at the new version.
        #[arg(long = "ref", default_value = "demo")]
        reference: String,
        /// Number of subjects.
        #[arg(long, default_value_t = 4)]
        subjects: usize,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Skip synth + build: write procedurally generated patches directly (fast; for format
        /// tests).
        #[arg(long)]
        procedural: bool,
        /// With --procedural: 3D points per subject.
        #[arg(long, default_value_t = 500)]
        labels: usize,
        /// With --procedural: views (patches) per point, 2-16.
        #[arg(long, default_value_t = 6)]
        views: usize,
        /// With --procedural: create the store zstd-compressed instead of raw.
        #[arg(long)]
        zstd: bool,
    },
}

fn pick_ref(store: &Store, given: Option<String>) -> porepatch::Result<String> {
    if let Some(r) = given {
        return Ok(r);
    }
    let refs = store.refs()?;
    match refs.as_slice() {
        [(only, _)] => Ok(only.clone()),
        _ if refs.iter().any(|(n, _)| n == "main") => Ok("main".into()),
        _ => Err(porepatch::Error::RefNotFound {
            name: format!(
                "<none given; refs: {}>",
                refs.iter()
                    .map(|(n, _)| n.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            store: store.location().into(),
        }),
    }
}

fn print_json(value: &serde_json::Value) {
    // Invariant: a serde_json::Value always serializes.
    println!(
        "{}",
        serde_json::to_string_pretty(value).expect("JSON value serializes")
    );
}

/// The global store flags as library options.
fn store_options(cli: &Cli) -> porepatch::Result<porepatch::StoreOptions> {
    let mut options = porepatch::StoreOptions::default();
    for text in &cli.store_options {
        let (k, v) = porepatch::StoreOptions::parse_setting(text)?;
        options = options.setting(k, v);
    }
    if let Some(dir) = &cli.cache_dir {
        options = options.cache_dir(dir);
    }
    if let Some(limit) = &cli.cache_limit {
        options = options.cache_limit(Some(porepatch::store::parse_bytes(limit)?));
    }
    Ok(options)
}

fn run(cli: Cli) -> porepatch::Result<ExitCode> {
    stores::configure(store_options(&cli)?);
    match cli.command {
        Command::Info {
            store,
            reference,
            json,
        } => {
            let store = stores::open(&store)?;
            let name = pick_ref(&store, reference)?;
            let id = store.resolve(&name)?;
            let manifest = store.manifest(&id)?;
            if json {
                print_json(&report::info_json(&store, &id, &manifest));
            } else {
                print!("{}", report::info_text(&store, &id, &manifest));
            }
        }
        Command::Log { store } => {
            let store = stores::open(&store)?;
            let refs = store.refs()?;
            for (id, manifest) in store.versions()? {
                let names: Vec<String> = refs
                    .iter()
                    .filter(|(_, v)| *v == id)
                    .map(|(n, _)| n.clone())
                    .collect();
                println!("{}", report::log_line(&id, &manifest, &names));
            }
        }
        Command::Verify { store, json } => {
            let store = match stores::open(&store) {
                Ok(s) => s,
                // A store whose config exists but is unusable failed the check; a path that is
                // not a store at all is bad input (exit 2).
                Err(e @ porepatch::Error::InvalidStore { .. })
                    if store.join("porepatch-store.json").is_file() =>
                {
                    println!("BAD  store {}: {e}", store.display());
                    println!("FAILED: the store configuration is unusable");
                    return Ok(ExitCode::from(exit::CHECK_FAILED));
                }
                Err(e) => return Err(e),
            };
            let bar = progress::Bar::new();
            let rep = porepatch::load::verify_store(&store, &bar)?;
            drop(bar);
            if json {
                let problems: Vec<_> = rep.problems.iter().map(|p| serde_json::json!({"object": p.object, "kind": p.kind, "problem": p.problem})).collect();
                print_json(&serde_json::json!({
                    "ok": rep.is_ok(), "refs": rep.refs, "versions": rep.versions, "objects": rep.objects,
                    "bytes": rep.bytes, "stale_temp_files": rep.stale_temp_files, "problems": problems,
                    "ignored_ref_entries": rep.ignored_ref_entries,
                }));
            } else {
                for p in &rep.problems {
                    println!("BAD  {} {}: {}", p.kind, p.object, p.problem);
                }
                for name in &rep.ignored_ref_entries {
                    println!(
                        "note: ignored {name:?} in refs/: not a ref name (1-128 of A-Z a-z 0-9 . _ -, not starting with '.' or '-'; SPEC.md §2.5)"
                    );
                }
                println!(
                    "{}: {} refs, {} versions, {} objects ({:.1} MiB) checked, {} problems, {} stale temp files",
                    if rep.is_ok() { "ok" } else { "FAILED" },
                    rep.refs, rep.versions, rep.objects, rep.bytes as f64 / (1 << 20) as f64, rep.problems.len(), rep.stale_temp_files
                );
            }
            if !rep.is_ok() {
                return Ok(ExitCode::from(exit::CHECK_FAILED));
            }
        }
        Command::Gc {
            store,
            dry_run,
            grace,
        } => {
            let store = stores::open(&store)?;
            let options = porepatch::store::GcOptions::default()
                .dry_run(dry_run)
                .grace(grace.into());
            let rep = store.gc_with(&options)?;
            println!(
                "kept {} objects ({} unreachable but recent), {} {} ({:.1} MiB), {} temp entries, {} cache entries",
                rep.kept,
                rep.recent_kept,
                if dry_run { "would remove" } else { "removed" },
                rep.removed,
                rep.bytes_freed as f64 / (1 << 20) as f64,
                rep.temp_removed,
                rep.cache_removed
            );
        }
        Command::Push(args) | Command::Pull(args) => transfer_cmd::run_transfer(&args)?,
        Command::StreamOrder(args) => stream_cmd::run(&args)?,
        Command::Diff(args) => diff_cmd::run(&args)?,
        Command::ReconMetrics(args) => dmce_cmd::run_recon_metrics(&args)?,
        Command::Features(args) => dmce_cmd::run_features(&args)?,
        Command::Select(args) => dmce_cmd::run_select(&args)?,
        Command::Dmce(args) => dmce_round_cmd::run(&args)?,
        Command::Clone(args) => transfer_cmd::run_clone(&args)?,
        Command::Build(args) => {
            let start = std::time::Instant::now();
            let wall = || start.elapsed().as_secs_f64();
            match build_cmd::run(&args)? {
                build_cmd::BuildOutcome::Built(report) => {
                    let store = stores::open(&args.store)?;
                    let manifest = store.manifest(&report.version)?;
                    print!("{}", report::info_text(&store, &report.version, &manifest));
                    print!("\n{}", build_cmd::build_summary(&report, wall()));
                }
                build_cmd::BuildOutcome::Unit(unit, r) if args.json => {
                    print_json(&build_cmd::unit_json(unit, &r, wall()))
                }
                build_cmd::BuildOutcome::Unit(unit, r) => {
                    print!("{}", build_cmd::unit_text(unit, &r, wall()))
                }
                build_cmd::BuildOutcome::Committed(c) if args.json => {
                    print_json(&build_cmd::to_value(&c))
                }
                build_cmd::BuildOutcome::Committed(c) => {
                    let store = stores::open(&args.store)?;
                    let manifest = store.manifest(&c.version)?;
                    print!("{}", report::info_text(&store, &c.version, &manifest));
                    println!(
                        "\ncommitted {} subjects ({} failed) from their results: {} record bytes read, no shard read, {:.1} s (the units took {:.1} s)",
                        c.subjects, c.failed, c.record_bytes, wall(), c.unit_seconds
                    );
                }
                build_cmd::BuildOutcome::Planned(p) if args.json => {
                    print_json(&build_cmd::to_value(&p))
                }
                build_cmd::BuildOutcome::Planned(p) => print!("{}", build_cmd::plan_text(&p)),
            }
        }
        Command::Mine(args) => mine_cmd::run(&args)?,
        Command::Eval(args) => return eval_cmd::run(&args),
        Command::Export(args) => convert_cmd::run_export(&args)?,
        Command::Import(args) => convert_cmd::run_import(&args)?,
        Command::Synth(args) => {
            let summary = build_cmd::run_synth(&args)?;
            println!(
                "wrote {} synthetic subjects to {} (subject list: {})",
                summary.subjects.len(),
                args.out.display(),
                args.out.join("subjects.toml").display()
            );
        }
        Command::Demo {
            out,
            workspace,
            reference,
            subjects,
            seed,
            procedural,
            labels,
            views,
            zstd,
        } => {
            let start = std::time::Instant::now();
            let (store, id, summary) = if procedural {
                let store = if zstd {
                    stores::create(&out, Encoding::Zstd)?
                } else {
                    stores::open_or_create(&out)?
                };
                let spec = ProceduralSpec {
                    subjects,
                    labels_per_subject: labels,
                    views,
                    test_every: 4,
                    seed,
                };
                let bar = progress::Bar::new();
                let id =
                    write_procedural_version(&store, &spec, &reference, &bar as &dyn Progress)?;
                drop(bar);
                (store, id, String::new())
            } else {
                let workspace = workspace
                    .unwrap_or_else(|| PathBuf::from(format!("{}-workspace", out.display())));
                let report = build_cmd::run_demo(&out, &workspace, &reference, subjects, seed)?;
                let summary = build_cmd::build_summary(&report, start.elapsed().as_secs_f64());
                (
                    stores::open(&out)?,
                    report.version,
                    format!(
                        "\nsynthetic workspace at {}\n{summary}",
                        workspace.display()
                    ),
                )
            };
            let manifest = store.manifest(&id)?;
            print!("{}", report::info_text(&store, &id, &manifest));
            print!("{summary}");
            let ds = Dataset::open(&store, &reference)?;
            println!(
                "\nwrote {} patches in {:.1} s; store at {} (ref {reference}); index {} bytes ({:.1} B/patch)",
                ds.len(),
                start.elapsed().as_secs_f64(),
                if store.is_remote() { store.location() } else { std::fs::canonicalize(store.root()).unwrap_or_else(|_| store.root().to_path_buf()).display().to_string() },
                ds.index_bytes(),
                ds.index_bytes() as f64 / ds.len().max(1) as f64
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `porepatch … | head` closes stdout early; `println!` then panics with "Broken pipe". Exit
/// quietly with the conventional status 141 (128 + SIGPIPE) instead, as Unix tools do.
fn quiet_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if message.contains("failed printing to stdout") && message.contains("Broken pipe") {
            std::process::exit(i32::from(exit::BROKEN_PIPE));
        }
        default(info);
    }));
}

fn main() -> ExitCode {
    quiet_broken_pipe();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(exit::of(&e))
        }
    }
}
