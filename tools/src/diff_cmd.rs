//! `porepatch diff`: what changed between two versions (library: `porepatch::diff`).

use std::path::PathBuf;

use clap::Args;
use porepatch::diff::{diff, DiffOptions};
use porepatch::{Dataset, Error, Result};

use crate::progress::Bar;
use crate::stores;

/// Arguments of `porepatch diff`.
#[derive(Args, Debug)]
pub struct DiffArgs {
    /// Store directory or URL holding A (and B unless --store-b).
    store: PathBuf,
    /// The old version: a ref name or version id.
    a: String,
    /// The new version: a ref name or version id.
    b: String,
    /// B's store, when it is another one.
    #[arg(long, value_name = "STORE")]
    store_b: Option<PathBuf>,
    /// Print JSON (schema/diff.schema.json).
    #[arg(long, conflicts_with_all = ["md", "stat"])]
    json: bool,
    /// Print a Markdown changelog section.
    #[arg(long, conflicts_with = "stat")]
    md: bool,
    /// Print one screen: a line per section.
    #[arg(long)]
    stat: bool,
    /// Also compare the pixels of the patches compared (reads those shards' pixels).
    #[arg(long)]
    pixels: bool,
    /// Geometric point matching tolerance, in A's world units [default: per subject, half the
    /// median distance between A's points and their nearest neighbours].
    #[arg(long, value_name = "DISTANCE")]
    tolerance: Option<f64>,
}

/// Runs `porepatch diff`.
pub fn run(args: &DiffArgs) -> Result<()> {
    if let Some(t) = args.tolerance {
        if !(t.is_finite() && t >= 0.0) {
            return Err(Error::input(
                "--tolerance",
                t,
                "must be a finite distance ≥ 0",
            ));
        }
    }
    let store_a = stores::open(&args.store)?;
    let store_b = match &args.store_b {
        Some(s) => stores::open(s)?,
        None => store_a.clone(),
    };
    let a = Dataset::open(&store_a, &args.a)?;
    let b = Dataset::open(&store_b, &args.b)?;
    let options = DiffOptions::default()
        .tolerance(args.tolerance)
        .pixels(args.pixels);
    let report = diff(&a, &b, &options, &Bar::new())?;
    if args.json {
        // Invariant: the report is numbers, strings, bools and nulls (NaN summarised away).
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("a diff serializes")
        );
    } else if args.md {
        print!("{}", report.to_markdown());
    } else if args.stat {
        print!("{}", report.to_stat());
    } else {
        print!("{}", report.to_text());
    }
    Ok(())
}
