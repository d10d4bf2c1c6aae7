//! Copying versions between stores (`push`, `pull`, `clone`; SPEC.md §2.8.4): what a ref needs
//! is sent if the destination lacks it, verified there, and only then is the ref moved.
//!
//! ```no_run
//! use porepatch::store::transfer::{transfer, TransferOptions};
//! use porepatch::{NoProgress, Store};
//! let src = Store::open("demo-store")?;
//! let dst = Store::create("memory://published", porepatch::Encoding::Zstd)?;
//! let report = transfer(&src, &dst, &["demo".to_string()], &TransferOptions::default(), &NoProgress)?;
//! assert_eq!(report.objects_present + report.objects_sent, report.objects_needed);
//! # Ok::<(), porepatch::Error>(())
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;

use rayon::prelude::*;

use super::reach::{mark_version, Marks};
use super::{RefExpect, Store, MAX_MANIFEST_BYTES};
use crate::error::{Error, Result};
use crate::format::{ObjectId, ObjectKind, VersionId};
use crate::progress::Progress;

/// Attempts per object copy: a transient failure (a body cut mid-stream after the backend's own
/// request retries) is retried from the start.
const COPY_ATTEMPTS: usize = 3;

/// How to transfer.
#[derive(Clone, Debug, Default)]
#[non_exhaustive]
pub struct TransferOptions {
    /// Report what would be sent; send nothing and move no ref.
    pub dry_run: bool,
    /// Move a destination ref even when its current version is not an ancestor of the new one.
    pub force: bool,
    /// Objects copied in parallel (default: the remote side's `concurrency` setting, else 8).
    pub jobs: Option<usize>,
}

impl TransferOptions {
    /// Sets `dry_run`.
    pub fn dry_run(mut self, yes: bool) -> Self {
        self.dry_run = yes;
        self
    }

    /// Sets `force`.
    pub fn force(mut self, yes: bool) -> Self {
        self.force = yes;
        self
    }

    /// Sets the parallelism.
    pub fn jobs(mut self, jobs: usize) -> Self {
        self.jobs = Some(jobs.max(1));
        self
    }
}

/// What happened to one ref.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RefUpdate {
    /// Ref name.
    pub name: String,
    /// The destination's value before (`None`: absent).
    pub from: Option<VersionId>,
    /// The value sent.
    pub to: VersionId,
    /// True when the ref was (or, in a dry run, would be) moved.
    pub moved: bool,
}

/// Counts for one object kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct KindCount {
    /// Objects sent (or to send, in a dry run).
    pub sent: u64,
    /// Raw bytes of those.
    pub sent_bytes: u64,
    /// Objects the destination already held.
    pub present: u64,
    /// Raw bytes of those.
    pub present_bytes: u64,
}

/// The result of [`transfer`].
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TransferReport {
    /// Refs, in the order asked.
    pub refs: Vec<RefUpdate>,
    /// Objects the refs need (manifests and what they list, through parents present at the
    /// source).
    pub objects_needed: u64,
    /// Objects sent.
    pub objects_sent: u64,
    /// Objects the destination already held (the dedup content addressing buys).
    pub objects_present: u64,
    /// Raw bytes sent (objects' raw sizes; a zstd destination stores fewer).
    pub bytes_sent: u64,
    /// Raw bytes not sent because the destination held them.
    pub bytes_present: u64,
    /// The same counts by kind (`manifest`, `shard`, `table:points`, …).
    pub by_kind: BTreeMap<String, KindCount>,
    /// True for a dry run.
    pub dry_run: bool,
}

/// One object to consider.
struct Wanted {
    id: ObjectId,
    kind: ObjectKind,
    raw_size: u64,
}

/// Copies what `refs` (all of the source's refs when empty) need from `src` to `dst`, then moves
/// each ref at `dst` by compare-and-swap against the value it had when the transfer began.
/// Objects the destination holds are not sent; each object sent is hash-checked on the way and
/// checked at the destination (size for a remote store, hash for a local one) before any ref
/// moves. Interrupted and re-run, it sends only what is still missing.
pub fn transfer(
    src: &Store,
    dst: &Store,
    refs: &[String],
    options: &TransferOptions,
    progress: &dyn Progress,
) -> Result<TransferReport> {
    let plan = plan_refs(src, dst, refs, options.force)?;
    let wanted = wanted_objects(src, &plan)?;
    let jobs = options.jobs.unwrap_or_else(|| remote_concurrency(src, dst));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs)
        .thread_name(|i| format!("porepatch-transfer-{i}"))
        .build()
        .map_err(|e| Error::input("transfer jobs", jobs, e.to_string()))?;
    let present: Vec<bool> = pool.install(|| {
        wanted
            .par_iter()
            .map(|w| dst.has(&w.id))
            .collect::<Result<_>>()
    })?;
    let mut report = TransferReport {
        dry_run: options.dry_run,
        objects_needed: wanted.len() as u64,
        ..TransferReport::default()
    };
    let mut missing = Vec::new();
    // Sizes come from manifests another party wrote: sums saturate rather than wrap.
    for (w, here) in wanted.iter().zip(present) {
        let count = report.by_kind.entry(w.kind.to_string()).or_default();
        if here {
            count.present += 1;
            count.present_bytes = count.present_bytes.saturating_add(w.raw_size);
            report.objects_present += 1;
            report.bytes_present = report.bytes_present.saturating_add(w.raw_size);
        } else {
            count.sent += 1;
            count.sent_bytes = count.sent_bytes.saturating_add(w.raw_size);
            report.objects_sent += 1;
            report.bytes_sent = report.bytes_sent.saturating_add(w.raw_size);
            missing.push(w);
        }
    }
    report.refs = plan
        .iter()
        .map(|p| RefUpdate {
            name: p.name.clone(),
            from: p.current,
            to: p.target,
            moved: p.current != Some(p.target),
        })
        .collect();
    if options.dry_run {
        return Ok(report);
    }
    progress.stage(
        &format!("send {} objects", missing.len()),
        report.bytes_sent,
    );
    // Manifests last: a version's objects are in place before its manifest is.
    let (manifests, data): (Vec<&Wanted>, Vec<&Wanted>) = missing
        .into_iter()
        .partition(|w| w.kind == ObjectKind::Manifest);
    for batch in [data, manifests] {
        pool.install(|| {
            batch
                .par_iter()
                .map(|w| {
                    copy_object(src, dst, w)?;
                    progress.advance(w.raw_size);
                    Ok(())
                })
                .collect::<Result<Vec<()>>>()
        })?;
    }
    for p in plan.iter().filter(|p| p.current != Some(p.target)) {
        let expect = p.current.map_or(RefExpect::Absent, RefExpect::Is);
        dst.set_ref(&p.name, &p.target, expect)?;
    }
    Ok(report)
}

/// Makes a local store at `dir` holding everything `src`'s refs need (all refs when `refs` is
/// empty), with the same refs.
pub fn clone_store(
    src: &Store,
    dir: &std::path::Path,
    refs: &[String],
    options: &TransferOptions,
    progress: &dyn Progress,
) -> Result<(Store, TransferReport)> {
    let dst = Store::create(dir, super::Encoding::Raw)?;
    let report = transfer(src, &dst, refs, options, progress)?;
    Ok((dst, report))
}

fn remote_concurrency(src: &Store, dst: &Store) -> usize {
    [dst, src]
        .iter()
        .find_map(|s| s.remote_parts().map(|r| r.remote.concurrency))
        .unwrap_or(8)
}

/// A ref to send: its value at the source and at the destination when the transfer began.
struct RefPlan {
    name: String,
    target: VersionId,
    current: Option<VersionId>,
}

fn plan_refs(src: &Store, dst: &Store, refs: &[String], force: bool) -> Result<Vec<RefPlan>> {
    let names: Vec<String> = if refs.is_empty() {
        src.refs()?.into_iter().map(|(n, _)| n).collect()
    } else {
        refs.to_vec()
    };
    let mut plan = Vec::new();
    for name in names {
        let target = src.read_ref(&name)?.ok_or_else(|| Error::RefNotFound {
            name: name.clone(),
            store: src.origin(),
        })?;
        let current = dst.read_ref(&name)?;
        if let Some(cur) = current.filter(|&c| c != target && !force) {
            if !ancestors(src, target)?.contains(&cur) {
                return Err(Error::RefConflict {
                    name,
                    expected: format!("a descendant of the destination's {cur}"),
                    found: format!(
                        "{target}, which does not descend from it (not a fast-forward; use --force to replace it)"
                    ),
                });
            }
        }
        plan.push(RefPlan {
            name,
            target,
            current,
        });
    }
    Ok(plan)
}

/// `version` and every version reachable through parents present at `store`.
fn ancestors(store: &Store, version: VersionId) -> Result<BTreeSet<VersionId>> {
    let mut seen = BTreeSet::new();
    store.walk_versions([version], &mut |id, _| {
        seen.insert(id);
        Ok(())
    })?;
    Ok(seen)
}

/// Every object the planned refs need, data objects sorted by id, then manifests.
fn wanted_objects(src: &Store, plan: &[RefPlan]) -> Result<Vec<Wanted>> {
    Ok(needed(src, plan.iter().map(|p| p.target))?
        .into_iter()
        .map(|(id, kind, raw_size)| Wanted { id, kind, raw_size })
        .collect())
}

/// What a transfer of `roots` needs: their manifests and every object they list, through the
/// parents present in `src`, with raw sizes, in id order.
fn needed(
    src: &Store,
    roots: impl IntoIterator<Item = VersionId>,
) -> Result<Vec<(ObjectId, ObjectKind, u64)>> {
    let mut marks = Marks::new();
    src.walk_versions(roots, &mut |id, manifest| {
        mark_version(&mut marks, id, &manifest?);
        Ok(())
    })?;
    let mut out = Vec::with_capacity(marks.len());
    for (id, (kind, size)) in marks {
        let raw_size = match size {
            Some(s) => s,
            // Manifests are small and already cached by the walk.
            None => src.get(&id, kind, None, MAX_MANIFEST_BYTES)?.len() as u64,
        };
        out.push((id, kind, raw_size));
    }
    Ok(out)
}

/// The objects a push of version `id` from `store` needs at a destination that holds none of
/// them: its manifest and everything it lists, through its parents present in `store`, with
/// raw sizes (what [`transfer`] would send to an empty store). The diff's publishing cost is
/// this for B less this for A.
pub fn version_objects(store: &Store, id: VersionId) -> Result<Vec<(ObjectId, ObjectKind, u64)>> {
    needed(store, [id])
}

/// Copies one object, retrying transient failures; the destination publishes it only if its
/// bytes hash to its id, then checks what it holds.
fn copy_object(src: &Store, dst: &Store, w: &Wanted) -> Result<()> {
    let mut attempt = 0;
    loop {
        attempt += 1;
        let result = dst
            .put_expecting(w.kind, &w.id, &mut |out: &mut dyn Write| {
                src.copy_raw(&w.id, w.kind, w.raw_size, out)
            })
            .and_then(|obj| {
                if obj.raw_size != w.raw_size {
                    return Err(Error::SizeMismatch {
                        id: w.id.to_hex(),
                        kind: w.kind.to_string(),
                        expected: w.raw_size,
                        actual: obj.raw_size,
                    });
                }
                dst.check_stored(&w.id, w.kind, w.raw_size)
            });
        match result {
            Err(Error::Remote { .. }) if attempt < COPY_ATTEMPTS => continue,
            other => return other,
        }
    }
}
