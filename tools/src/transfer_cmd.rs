//! `porepatch push`, `pull` and `clone`: copy versions between stores, then move refs.

use std::path::PathBuf;

use clap::Args;
use porepatch::store::transfer::{clone_store, transfer, TransferOptions, TransferReport};
use porepatch::Result;
use serde_json::json;

use crate::{progress, stores};

/// Arguments of `push` and `pull` (the same copy; the names say which side is remote).
#[derive(Args)]
pub struct TransferArgs {
    /// Source store (path or URL).
    pub src: PathBuf,
    /// Destination store (path or URL); created when absent (zstd for a remote store).
    pub dst: PathBuf,
    /// Refs to send (default: every ref of the source).
    pub refs: Vec<String>,
    /// Print what would be sent and its size; send nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Move a destination ref even if its version is not an ancestor of the one sent.
    #[arg(long)]
    pub force: bool,
    /// Objects transferred in parallel (default: the store option `concurrency`, else 8).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `clone`.
#[derive(Args)]
pub struct CloneArgs {
    /// Source store (usually a URL).
    pub url: PathBuf,
    /// New local store directory.
    pub dir: PathBuf,
    /// Refs to copy (default: all).
    pub refs: Vec<String>,
    /// Objects transferred in parallel.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

fn options(dry_run: bool, force: bool, jobs: Option<usize>) -> TransferOptions {
    let options = TransferOptions::default().dry_run(dry_run).force(force);
    match jobs {
        Some(j) => options.jobs(j),
        None => options,
    }
}

/// Runs `push` or `pull`.
pub fn run_transfer(a: &TransferArgs) -> Result<()> {
    let src = stores::open(&a.src)?;
    let dst = match stores::open_if_exists(&a.dst)? {
        Some(store) => store,
        // A dry run creates nothing: an absent destination is an empty one.
        None if a.dry_run => {
            let empty = format!("memory://porepatch-dry-run-{}", std::process::id());
            porepatch::Store::create(empty, porepatch::Encoding::Zstd)?
        }
        None => stores::open_or_create(&a.dst)?,
    };
    let bar = progress::Bar::bytes();
    let report = transfer(
        &src,
        &dst,
        &a.refs,
        &options(a.dry_run, a.force, a.jobs),
        &bar,
    )?;
    drop(bar);
    print_report(
        &report,
        &src.location(),
        &a.dst.display().to_string(),
        a.json,
    );
    Ok(())
}

/// Runs `clone`.
pub fn run_clone(a: &CloneArgs) -> Result<()> {
    let src = stores::open(&a.url)?;
    if a.dir.join("porepatch-store.json").exists() {
        check_interrupted_clone(&src, a)?;
    }
    let bar = progress::Bar::bytes();
    let (dst, report) = clone_store(&src, &a.dir, &a.refs, &options(false, false, a.jobs), &bar)?;
    drop(bar);
    print_report(&report, &src.location(), &dst.location(), a.json);
    Ok(())
}

/// A store already at the destination is taken up again only when it is an interrupted clone of
/// the same source: every ref it holds is one this clone sets, at the source's value (refs move
/// last, so a clone cut short holds none or some of them). Anything else is refused.
fn check_interrupted_clone(src: &porepatch::Store, a: &CloneArgs) -> Result<()> {
    let refused = |why: String| porepatch::Error::input("clone destination", a.dir.display(), why);
    let dst = porepatch::Store::open(&a.dir)?;
    for (name, id) in dst.refs()? {
        let wanted = a.refs.is_empty() || a.refs.contains(&name);
        if !wanted || src.read_ref(&name)? != Some(id) {
            return Err(refused(format!(
                "already holds a store whose ref {name} is not the source's (use pull to update it)"
            )));
        }
    }
    Ok(())
}

fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}

/// Prints a transfer report: one line per ref, per kind, and a summary.
pub fn print_report(r: &TransferReport, src: &str, dst: &str, as_json: bool) {
    if as_json {
        let refs: Vec<_> = r
            .refs
            .iter()
            .map(|u| json!({"name": u.name, "from": u.from.map(|v| v.to_hex()), "to": u.to.to_hex(), "moved": u.moved}))
            .collect();
        let kinds: serde_json::Map<String, serde_json::Value> = r
            .by_kind
            .iter()
            .map(|(k, c)| (k.clone(), json!({"sent": c.sent, "sent_bytes": c.sent_bytes, "present": c.present, "present_bytes": c.present_bytes})))
            .collect();
        crate::print_json(&json!({
            "source": src, "destination": dst, "dry_run": r.dry_run, "refs": refs,
            "objects_needed": r.objects_needed, "objects_sent": r.objects_sent,
            "objects_present": r.objects_present, "bytes_sent": r.bytes_sent,
            "bytes_present": r.bytes_present, "by_kind": kinds,
        }));
        return;
    }
    let verb = if r.dry_run { "to send" } else { "sent" };
    for (kind, c) in &r.by_kind {
        println!(
            "{kind:14} {verb} {:>6} ({:>10}), already there {:>6} ({:>10})",
            c.sent,
            mib(c.sent_bytes),
            c.present,
            mib(c.present_bytes)
        );
    }
    for u in &r.refs {
        let from = u.from.map_or("<absent>".to_string(), |v| v.short());
        let arrow = match (u.moved, r.dry_run) {
            (false, _) => "already at".to_string(),
            (true, true) => format!("would move {from} ->"),
            (true, false) => format!("moved {from} ->"),
        };
        println!("ref {:14} {arrow} {}", u.name, u.to.short());
    }
    println!(
        "{src} -> {dst}: {} of {} objects {verb} ({}), {} already there ({})",
        r.objects_sent,
        r.objects_needed,
        mib(r.bytes_sent),
        r.objects_present,
        mib(r.bytes_present)
    );
}
