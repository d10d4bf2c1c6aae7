//! `porepatch export ubc` and `porepatch import ubc`: the UBC PhotoTour (Brown) layout that
//! torchvision's `PhotoTour`, HardNet, HyNet and SOSNet read.

use crate::stores;
use std::path::PathBuf;

use clap::{Args, Subcommand};
use porepatch::convert::ubc::{export_ubc, import_ubc, ExportOptions, ImportOptions, PairOrigin};
use porepatch::format::Split;
use porepatch::{Dataset, Error, Result};

use crate::progress::Bar;

/// Options of `porepatch export`.
#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Output layout.
    #[command(subcommand)]
    pub format: ExportFormat,
}

/// Layouts `porepatch export` writes.
#[derive(Subcommand, Debug)]
pub enum ExportFormat {
    /// UBC PhotoTour: patchesNNNN.bmp sheets, info.txt, interest.txt, m50_<n>_<n>_0.txt.
    #[command(
        after_help = "Examples:\n  porepatch export ubc demo-store demo --out ubc/liberty\n  python -c 'import torchvision; torchvision.datasets.PhotoTour(\"ubc\", name=\"liberty\", download=False)'\n  porepatch export ubc store v4 --out ubc/notredame --split test --pairs 1000,100000\n\nThe directory is written next to DIR under a hidden temp name and renamed into place, so a\nfailed export leaves nothing behind. torchvision caches a loaded directory in <parent>/<name>.pt\nand reuses it even when the directory changed: the export refuses to run while that file\nexists unless --remove-stale-cache deletes it."
    )]
    Ubc(UbcExportArgs),
}

/// Options of `porepatch export ubc`.
#[derive(Args, Debug)]
pub struct UbcExportArgs {
    /// Store directory.
    pub store: PathBuf,
    /// Ref name or full version id.
    pub reference: String,
    /// Output directory (its name is torchvision's `name`, e.g. `liberty`).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Patches to export: train, test, holdout or all.
    #[arg(long, default_value = "all")]
    pub split: String,
    /// m50 pair-file sizes, comma separated (default: the sizes an imported version recorded,
    /// else 100000).
    #[arg(long, value_delimiter = ',')]
    pub pairs: Option<Vec<usize>>,
    /// Replace DIR if it exists and is not empty.
    #[arg(long)]
    pub force: bool,
    /// Delete torchvision's stale cache <parent of DIR>/<name of DIR>.pt instead of refusing.
    #[arg(long)]
    pub remove_stale_cache: bool,
}

/// Options of `porepatch import`.
#[derive(Args, Debug)]
pub struct ImportArgs {
    /// Input layout.
    #[command(subcommand)]
    pub format: ImportFormat,
}

/// Layouts `porepatch import` reads.
#[derive(Subcommand, Debug)]
pub enum ImportFormat {
    /// UBC PhotoTour (Liberty, Notre Dame, Yosemite or an `export ubc` directory).
    #[command(
        after_help = "Examples:\n  porepatch import ubc data/liberty --store ubc-store --ref liberty\n  porepatch import ubc data/notredame --store ubc-store --ref notredame --name notredame --split train\n\nLabels come from info.txt, image ids and centres from interest.txt, pairs from every\nm50_*.txt; the version has one subject named --name and no cameras."
    )]
    Ubc(UbcImportArgs),
}

/// Options of `porepatch import ubc`.
#[derive(Args, Debug)]
pub struct UbcImportArgs {
    /// The UBC directory (holding patchesNNNN.bmp, info.txt, interest.txt, m50_*.txt).
    pub dir: PathBuf,
    /// Store to write (created if missing).
    #[arg(long)]
    pub store: PathBuf,
    /// Ref to point at the new version.
    #[arg(long = "ref")]
    pub reference: String,
    /// Subject id, recorded as source `UBC PhotoTour/<name>`.
    #[arg(long, default_value = "liberty")]
    pub name: String,
    /// Split of the subject: train, test or holdout.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Dataset name recorded in the manifest.
    #[arg(long, default_value = "UBC PhotoTour")]
    pub dataset: String,
    /// Version label recorded in the manifest.
    #[arg(long, default_value = "ubc")]
    pub label: String,
}

fn parse_split(text: &str, allow_all: bool) -> Result<Option<Split>> {
    if allow_all && text == "all" {
        return Ok(None);
    }
    Split::parse(text)
        .map(Some)
        .ok_or_else(|| Error::InvalidInput {
            what: "--split".into(),
            value: text.into(),
            rule: if allow_all {
                "must be train, test, holdout or all".into()
            } else {
                "must be train, test or holdout".into()
            },
        })
}

/// Runs `porepatch export <format>`.
pub fn run_export(args: &ExportArgs) -> Result<()> {
    let ExportFormat::Ubc(a) = &args.format;
    let options = ExportOptions {
        split: parse_split(&a.split, true)?,
        pair_sizes: a.pairs.clone(),
        force: a.force,
        remove_stale_cache: a.remove_stale_cache,
    };
    let store = stores::open(&a.store)?;
    let ds = Dataset::open(&store, &a.reference)?;
    let bar = Bar::new();
    let report = export_ubc(&ds, &a.out, &options, &bar)?;
    drop(bar);
    if let Some(cache) = &report.removed_cache {
        println!("removed stale torchvision cache {}", cache.display());
    }
    println!(
        "exported {} patches of {} points ({}) into {} sheets in {}",
        report.patches,
        report.points,
        a.split,
        report.sheets,
        report.dir.display()
    );
    for f in &report.m50 {
        let origin = match f.origin {
            PairOrigin::Table => "from the pairs table",
            PairOrigin::Sampled => "sampled, seed 50",
            PairOrigin::Recorded => "as imported",
        };
        println!("  {}: {} pairs ({origin})", f.file, f.pairs);
    }
    Ok(())
}

/// Runs `porepatch import <format>`.
pub fn run_import(args: &ImportArgs) -> Result<()> {
    let ImportFormat::Ubc(a) = &args.format;
    let options = ImportOptions {
        name: a.name.clone(),
        // Invariant: allow_all = false never yields None.
        split: parse_split(&a.split, false)?.unwrap_or(Split::Test),
        dataset: a.dataset.clone(),
        label: a.label.clone(),
        created: None,
    };
    let store = stores::open_or_create(&a.store)?;
    let bar = Bar::new();
    let report = import_ubc(&a.dir, &store, &a.reference, &options, &bar)?;
    drop(bar);
    println!(
        "imported {} patches of {} points and {} pairs from {} as subject {} ({}); version {} (ref {})",
        report.patches,
        report.points,
        report.pairs,
        a.dir.display(),
        a.name,
        a.split,
        report.version,
        a.reference
    );
    for (file, pairs) in &report.m50 {
        println!("  {file}: {pairs} pairs");
    }
    Ok(())
}
