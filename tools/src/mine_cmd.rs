//! `porepatch mine`: offline hard pair mining into a derived version with `table:pairs_hard`.

use crate::stores;
use std::path::PathBuf;

use clap::Args;
use porepatch::describe::{self, ModelOptions};
use porepatch::eval::mine::{mine_hard_pairs, MineOptions};
use porepatch::eval::{derive_with_hard_pairs, DeriveOptions};
use porepatch::format::Split;
use porepatch::{Dataset, Error, ObjectId, Progress, RefExpect, Result};

use crate::progress::Bar;

/// Arguments of `porepatch mine`.
#[derive(Args)]
pub struct MineArgs {
    /// Store directory.
    pub store: PathBuf,
    /// Ref name or version id to mine.
    pub reference: String,
    /// Descriptor that ranks candidates: raw, sift, rootsift, psift, psift-m3, or a TorchScript FILE.pt.
    #[arg(long, default_value = "sift")]
    pub descriptor: String,
    /// With a .pt model: input side, 32 or 64.
    #[arg(long, default_value_t = 32)]
    pub input_size: usize,
    /// With a .pt model: device (cpu, cuda, cuda:N).
    #[arg(long)]
    pub device: Option<String>,
    /// Hard negatives per patch.
    #[arg(long, default_value_t = 4)]
    pub k: usize,
    /// Split to mine (train, test, holdout).
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Ref to point at the derived version (default: <REFERENCE>-hard).
    #[arg(long = "ref")]
    pub out_ref: Option<String>,
    /// Only update the ref if it currently holds this version id (compare-and-swap).
    #[arg(long)]
    pub expect: Option<String>,
}

/// Runs `porepatch mine`; prints the new version id and the number of pairs.
pub fn run(args: &MineArgs) -> Result<()> {
    let store = stores::open(&args.store)?;
    let ds = Dataset::open(&store, &args.reference)?;
    let split = Split::parse(&args.split)
        .ok_or_else(|| Error::input("--split", &args.split, "must be train, test or holdout"))?;
    if args.k == 0 {
        return Err(Error::input("--k", args.k, "must be at least 1"));
    }
    let model = ModelOptions {
        input_size: args.input_size,
        device: args.device.clone(),
    };
    let descriptor = describe::open(&args.descriptor, &model)?;
    let options = MineOptions { k: args.k, split };
    let bar = Bar::new();
    let mined = mine_hard_pairs(&ds, descriptor.as_ref(), &options, &bar as &dyn Progress)?;
    drop(bar);
    let derive = DeriveOptions {
        label: None,
        record: mined.record(),
    };
    let id = derive_with_hard_pairs(&store, &ds, &mined.pairs, &derive)?;
    let name = args
        .out_ref
        .clone()
        .unwrap_or_else(|| format!("{}-hard", args.reference));
    let expect = match &args.expect {
        Some(id) => RefExpect::Is(ObjectId::parse(id)?),
        None => RefExpect::Any,
    };
    store.set_ref(&name, &id, expect)?;
    let positives = mined.pairs.iter().filter(|p| p.is_match).count();
    println!(
        "mined {} hard pairs ({} matching, {} non-matching) over {} {} patches with {}",
        mined.pairs.len(),
        positives,
        mined.pairs.len() - positives,
        mined.anchors,
        split.as_str(),
        mined.descriptor
    );
    println!(
        "version {} (ref {name}, parent {})",
        id.to_hex(),
        ds.id().to_hex()
    );
    Ok(())
}
