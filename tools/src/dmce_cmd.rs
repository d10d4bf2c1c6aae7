//! `porepatch recon-metrics` and `porepatch select`: the measuring and choosing steps of the
//! Data-Model Co-Evolution loop (library: `porepatch::colmap::recon_metrics`, `porepatch::dmce`).

use std::path::PathBuf;

use clap::Args;
use porepatch::build::subjects::read_subjects;
use porepatch::colmap::{recon_metrics, MetricsInputs, ReconMetrics};
use porepatch::dmce::{
    compare, metrics_table, read_metrics_file, render_selection, render_table, Comparison,
};
use porepatch::{Error, Result};

/// Arguments of `porepatch recon-metrics`.
#[derive(Args, Debug)]
pub struct ReconMetricsArgs {
    /// A COLMAP workspace (sparse/N, sparse or dense/sparse; dense/fused.ply; database.db) or a
    /// bare sparse model directory.
    #[arg(required_unless_present = "subjects", conflicts_with = "subjects")]
    workspace: Option<PathBuf>,
    /// The COLMAP database for the inlier pairs and matches [default: WS/database.db when
    /// present].
    #[arg(long, value_name = "FILE", conflicts_with = "subjects")]
    db: Option<PathBuf>,
    /// A subject list (subjects.toml): one row per subject and the "All Subjects" mean.
    #[arg(long, value_name = "FILE")]
    subjects: Option<PathBuf>,
    /// Print JSON (the input of `porepatch select`).
    #[arg(long)]
    json: bool,
}

/// Runs `porepatch recon-metrics`.
pub fn run_recon_metrics(args: &ReconMetricsArgs) -> Result<()> {
    if let Some(list) = &args.subjects {
        let table = metrics_table(&read_subjects(list)?)?;
        if args.json {
            print_json(&table);
        } else {
            print!("{}", render_table(&table));
        }
        return Ok(());
    }
    // clap: WORKSPACE is required unless --subjects, which returned above.
    let workspace = args.workspace.as_deref().expect("clap requires WORKSPACE");
    let inputs = MetricsInputs {
        database: args.db.clone(),
    };
    let metrics = recon_metrics(workspace, &inputs)?;
    if args.json {
        print_json(&metrics);
    } else {
        print!("{}", render_metrics(&metrics));
    }
    Ok(())
}

fn render_metrics(m: &ReconMetrics) -> String {
    let s = &m.sparse;
    let mut out = format!(
        "model                 {} (largest of {})\n\
         registered images     {}\n\
         sparse points         {}\n\
         observations          {}\n\
         mean track length     {:.4}\n\
         observations/image    {:.2}\n\
         mean reproj. error    {:.4} px\n",
        m.model.display(),
        m.models,
        s.registered_images,
        s.sparse_points,
        s.observations,
        s.mean_track_length,
        s.observations_per_image,
        s.mean_reprojection_error,
    );
    match (m.dense_points, &m.dense_ply) {
        (Some(n), Some(ply)) => out += &format!("dense points          {n} ({})\n", ply.display()),
        _ => out += "dense points          - (no fused.ply)\n",
    }
    match &m.database {
        Some(db) => {
            out += &format!(
                "database images       {}\ninlier pairs          {}\ninlier matches        {}\n",
                db.images, db.inlier_pairs, db.inlier_matches
            )
        }
        None => out += "inlier pairs/matches  - (no database)\n",
    }
    out
}

/// Arguments of `porepatch select`.
#[derive(Args, Debug)]
pub struct SelectArgs {
    /// Candidates as NAME=FILE, FILE the `recon-metrics --json` output of that descriptor's
    /// reconstruction (one workspace, or a --subjects table).
    #[arg(required = true, value_name = "NAME=FILE")]
    candidates: Vec<String>,
    /// The tolerance τ of the dense and sparse steps (the paper's is 5 %).
    #[arg(long, default_value_t = 0.05)]
    tolerance: f64,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `porepatch select`.
pub fn run_select(args: &SelectArgs) -> Result<()> {
    let mut candidates = Vec::with_capacity(args.candidates.len());
    for text in &args.candidates {
        let Some((name, file)) = text
            .split_once('=')
            .filter(|(n, f)| !n.is_empty() && !f.is_empty())
        else {
            return Err(Error::input("candidate", text, "must be NAME=FILE"));
        };
        if candidates.iter().any(|(n, _)| n == name) {
            return Err(Error::input("candidate", name, "named twice"));
        }
        candidates.push((name.to_string(), read_metrics_file(&PathBuf::from(file))?));
    }
    let comparison = compare(&candidates, args.tolerance)?;
    if args.json {
        print_json(&comparison);
    } else {
        print!("{}", render_comparison(&comparison));
    }
    Ok(())
}

fn render_comparison(c: &Comparison) -> String {
    let mut out = String::from("overall (the All Subjects rows):\n");
    out += &render_selection(&c.overall);
    if !c.per_subject.is_empty() {
        out += "\nper subject:\n";
        for (subject, s) in &c.per_subject {
            let how = s
                .steps
                .last()
                .map(|step| step.criterion.label())
                .unwrap_or("only candidate");
            out += &format!("  {subject:<14} {:<24} (decided by {how})\n", s.winner);
        }
        out += "wins:";
        for (name, n) in &c.wins {
            out += &format!(" {name} {n}");
        }
        out += "\n";
    }
    out
}

fn print_json(value: &impl serde::Serialize) {
    // Invariant: metrics and selections are numbers, strings and lists (serde_json refuses
    // only non-string map keys, which these types do not have; NaN becomes null).
    println!(
        "{}",
        serde_json::to_string_pretty(value).expect("metrics serialize")
    );
}

/// Detection, description and matching flags shared by `features` and `dmce`.
#[derive(Args, Debug)]
pub struct MatchingArgs {
    /// Ratio test: nearest / second-nearest distance at most this (1 disables it).
    #[arg(long, default_value_t = 0.8)]
    ratio: f32,
    /// Keep matches that are not mutual nearest neighbours.
    #[arg(long)]
    no_mutual: bool,
    /// Drop pairs with fewer matches.
    #[arg(long, default_value_t = 15)]
    min_matches: usize,
    /// Keypoint detector: psift (the paper's: adaptive threshold for --target-keypoints per
    /// image) or dog (the builder's fixed-threshold DoG, --contrast-threshold).
    #[arg(long, default_value = "psift", value_parser = ["psift", "dog"])]
    detector: String,
    /// psift: keypoints wanted per image (the paper's 10,000 is for 7.1 MP images).
    #[arg(long, value_name = "N", default_value_t = porepatch::build::psift::PSIFT_TARGET)]
    target_keypoints: usize,
    /// psift: detect without the ×2 upsampling (about 4× faster, coarser pores only).
    #[arg(long)]
    no_upsample: bool,
    /// Keep at most this many keypoints per image (the strongest).
    #[arg(long, value_name = "N")]
    max_keypoints: Option<usize>,
    /// dog: minimum DoG contrast of a keypoint, on [0, 1] intensities.
    #[arg(long, value_name = "C")]
    contrast_threshold: Option<f32>,
    /// TorchScript models: input patch size (32 or 64).
    #[arg(long, default_value_t = 32)]
    input_size: usize,
    /// TorchScript models: device (cpu, cuda, cuda:N).
    #[arg(long)]
    device: Option<String>,
}

impl MatchingArgs {
    /// How TorchScript descriptors are run.
    pub fn model_options(&self) -> porepatch::describe::ModelOptions {
        porepatch::describe::ModelOptions {
            input_size: self.input_size,
            device: self.device.clone(),
        }
    }

    /// The library's options for these flags.
    pub fn feature_options(&self, overwrite: bool) -> Result<porepatch::dmce::FeatureOptions> {
        use porepatch::build::psift::{KeypointDetector, PsiftOptions};
        if let (Some(c), "psift") = (self.contrast_threshold, self.detector.as_str()) {
            return Err(Error::input(
                "--contrast-threshold",
                c,
                "applies to --detector dog only (psift searches its threshold)",
            ));
        }
        let detector = if self.detector == "dog" {
            let mut dog = porepatch::build::detect::DogOptions::default();
            if let Some(c) = self.contrast_threshold {
                dog.contrast_threshold = c;
            }
            KeypointDetector::Dog(dog)
        } else {
            KeypointDetector::Psift(PsiftOptions {
                target: self.target_keypoints,
                upsample: !self.no_upsample,
            })
        };
        let mut options = porepatch::dmce::FeatureOptions {
            detector,
            max_keypoints: self.max_keypoints,
            overwrite,
            ..Default::default()
        };
        options.matching.ratio = self.ratio;
        options.matching.mutual = !self.no_mutual;
        options.matching.min_matches = self.min_matches;
        Ok(options)
    }
}

/// Arguments of `porepatch features`.
#[derive(Args, Debug)]
pub struct FeaturesArgs {
    /// One subject's COLMAP workspace: `images/` and a sparse model (for the intrinsics and the
    /// image list).
    #[arg(long, value_name = "WS")]
    workspace: PathBuf,
    /// Descriptor: raw, sift, rootsift, psift, psift-m3, or a TorchScript FILE.pt (needs --features tch).
    #[arg(long, default_value = "sift")]
    descriptor: String,
    /// The database to write (COLMAP 4.2 schema).
    #[arg(long, value_name = "FILE")]
    db: PathBuf,
    /// Replace an existing database (only once the new one is complete).
    #[arg(long)]
    overwrite: bool,
    #[command(flatten)]
    matching: MatchingArgs,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `porepatch features`.
pub fn run_features(args: &FeaturesArgs) -> Result<()> {
    let descriptor = porepatch::describe::open(&args.descriptor, &args.matching.model_options())?;
    let options = args.matching.feature_options(args.overwrite)?;
    let report = porepatch::dmce::extract_and_match(
        &args.workspace,
        descriptor.as_ref(),
        &args.db,
        &options,
        &crate::progress::Bar::new(),
    )?;
    if args.json {
        print_json(&report);
    } else {
        let s = &report.seconds;
        println!(
            "{}: {} images, {} keypoints ({} {}-d{}), {} of {} pairs with ≥ {} matches, {} matches\n\
             describe {:.2} s, match {:.2} s, write {:.2} s",
            report.database.display(),
            report.images,
            report.keypoints,
            report.descriptor,
            report.dim,
            if report.descriptors_stored { ", stored" } else { ", not stored" },
            report.matched_pairs,
            report.pairs,
            args.matching.min_matches,
            report.matches,
            s.describe,
            s.matching,
            s.write
        );
    }
    Ok(())
}
