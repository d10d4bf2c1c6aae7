//! A build as independent per-subject units that any engine (a Slurm array, a Kubernetes
//! Indexed Job, Ray tasks, or one loop in one process) can run, and a reducer that commits.
//!
//! - **Assignment.** Subjects are sorted by id (byte-wise); the subject of rank `r` belongs to
//!   unit `r mod N`. It depends on the set of ids only, never on the order of `subjects.toml`.
//! - **Unit.** For each of its subjects a unit computes the result key (builder version,
//!   options, the list entry, the hash of every input file, the shard size), and unless a valid
//!   record with all its shards is already in the store, runs the pipeline, writes the shards
//!   (create-if-absent; their bytes depend on the subject alone, SPEC.md §3.1 `local-labels`)
//!   and then the record `<key>.result`. A record is written last and whole, so a unit killed at
//!   any point leaves shards nothing refers to, or a complete record: never a record of a
//!   subject whose shards are not all in the store.
//! - **Reducer** ([`super::version::commit_version`]): reads the records of the current keys
//!   (metadata only: no pixel is read), checks their shards are present, and assembles the
//!   version exactly as a one-process build does — the same bytes, the same id.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use super::pipeline::{build_subject, is_input_defect, locate, PipelineOptions, SubjectOutcome};
use super::record;
use super::subjects::SubjectSpec;
use super::timing::{Stage, Timings};
use crate::error::{Error, Result};
use crate::progress::Progress;
use crate::store::Store;
use crate::writer::{write_subject, SubjectPart};

/// Unit `index` of `count`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Unit {
    /// 0-based index.
    pub index: usize,
    /// Number of units.
    pub count: usize,
}

impl Unit {
    /// The whole build as one unit.
    pub const ALL: Unit = Unit { index: 0, count: 1 };

    /// Unit `index` of `count`, checked (`count ≥ 1`, `index < count`).
    pub fn new(index: usize, count: usize) -> Result<Unit> {
        if count == 0 || index >= count {
            return Err(Error::input(
                "unit",
                format!("{index} of {count}"),
                "the unit count is at least 1 and the index below it (0-based)",
            ));
        }
        Ok(Unit { index, count })
    }
}

/// Every subject with its unit, in id order: the one assignment rule (rank `r` in byte-wise id
/// order goes to unit `r mod count`).
fn by_rank(specs: &[SubjectSpec], count: usize) -> Vec<(usize, &SubjectSpec)> {
    let mut sorted: Vec<&SubjectSpec> = specs.iter().collect();
    sorted.sort_by(|a, b| a.id.cmp(&b.id));
    sorted
        .into_iter()
        .enumerate()
        .map(|(rank, s)| (rank % count.max(1), s))
        .collect()
}

/// The subjects of `specs` that fall to `unit`, in id order.
pub fn assigned(specs: &[SubjectSpec], unit: Unit) -> Vec<&SubjectSpec> {
    by_rank(specs, unit.count)
        .into_iter()
        .filter(|(u, _)| *u == unit.index)
        .map(|(_, s)| s)
        .collect()
}

/// The unit of each subject, in id order: `(id, unit index)`.
pub fn assignment(specs: &[SubjectSpec], count: usize) -> Vec<(String, usize)> {
    by_rank(specs, count)
        .into_iter()
        .map(|(u, s)| (s.id.clone(), u))
        .collect()
}

/// The name of a subject's result record.
pub fn record_name(key: &str) -> String {
    format!("{key}.result")
}

/// The result key of a subject: the builder version, the pipeline options, the shard size, the
/// list entry and the hash of every input file (by path, so units must see the workspace at
/// the same path). A missing or malformed input is part of the key (the subject fails the same
/// way until the file is fixed); a read that fails otherwise is an error.
pub fn result_key(
    spec: &SubjectSpec,
    options: &PipelineOptions,
    shard_bytes: u64,
) -> Result<String> {
    let mut h = blake3::Hasher::new();
    h.update(concat!("porepatch-build-result/1 ", env!("CARGO_PKG_VERSION"), "\n").as_bytes());
    let entry = serde_json::json!({
        "options": super::version::json_value(options),
        "shard_bytes": shard_bytes,
        "id": spec.id,
        "frontal": spec.frontal,
        "split": spec.split,
    });
    h.update(entry.to_string().as_bytes());
    for f in input_files(spec) {
        h.update(f.to_string_lossy().as_bytes());
        match hash_input_file(&f) {
            Ok(hash) => h.update(&hash),
            Err(e) if is_input_defect(&e) => h.update(b"<missing>"),
            Err(e) => return Err(Error::io(&f, e)),
        };
    }
    Ok(h.finalize().to_hex().to_string())
}

fn input_files(spec: &SubjectSpec) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = spec.keypoints.iter().cloned().collect();
    if let Ok(layout) = locate(&spec.workspace) {
        files.extend(list_files(&layout.model));
        files.push(layout.ply.clone());
        files.extend(layout.vis.clone());
        if let Some(d) = &layout.depth_maps {
            files.extend(list_files(d));
        }
        files.extend(list_files(&layout.images));
    }
    files
}

/// BLAKE3 of a workspace file by plain reads: the user's files may still be changing, and a
/// memory map of a file that shrinks under it would be a SIGBUS, not an error.
fn hash_input_file(path: &Path) -> std::io::Result<[u8; 32]> {
    let mut hasher = blake3::Hasher::new();
    hasher.update_reader(std::fs::File::open(path)?)?;
    Ok(*hasher.finalize().as_bytes())
}

fn list_files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// Why a stored result cannot be used.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Unusable {
    /// No record for the current key.
    Missing,
    /// A record that failed its checks (the reason).
    Damaged(String),
    /// A record whose shard is not in the store (e.g. removed by `gc` before the commit).
    ShardAbsent(String),
}

/// Reads and checks the stored result of `spec` under `key`: its record decodes, and every
/// shard it names is in the store. `Err` only for an environment failure.
pub fn stored_result(
    store: &Store,
    spec: &SubjectSpec,
    key: &str,
) -> Result<std::result::Result<(record::Decoded, u64), Unusable>> {
    let name = record_name(key);
    let bytes = match store.get_record(&name, record::MAX_RECORD_BYTES) {
        Ok(Some(bytes)) => bytes,
        Ok(None) => return Ok(Err(Unusable::Missing)),
        Err(Error::LimitExceeded { value, limit, .. }) => {
            let why = format!("{value} bytes, more than the {limit} a record may have");
            return Ok(Err(Unusable::Damaged(why)));
        }
        Err(e) => return Err(e),
    };
    let decoded = match record::decode(&name, &bytes, key, &spec.id) {
        Ok(d) if d.part.split == spec.split => d,
        Ok(_) => return Ok(Err(Unusable::Damaged("split differs from the list".into()))),
        Err(e) => return Ok(Err(Unusable::Damaged(e.to_string()))),
    };
    for s in &decoded.part.shards {
        if !store.has(&s.id)? {
            return Ok(Err(Unusable::ShardAbsent(s.id.to_hex())));
        }
    }
    Ok(Ok((decoded, bytes.len() as u64)))
}

/// What a unit did.
#[derive(Debug, Default)]
pub struct UnitReport {
    /// The subjects of the unit, with their parts, in id order.
    pub parts: Vec<SubjectPart>,
    /// Subjects computed in this run.
    pub computed: usize,
    /// Subjects whose stored result was valid and reused.
    pub reused: usize,
    /// Failed subjects with reasons.
    pub failed: Vec<(String, String)>,
    /// Patches of the unit's subjects.
    pub patches: u64,
    /// Per-stage times (summed over threads).
    pub timings: Timings,
}

/// Runs unit `unit` of a build: every assigned subject without a valid stored result is built,
/// its shards written and (with `records`) its result record stored. With `records = false`
/// nothing is read or written besides the shards (a build that ignores the cache).
pub fn run_unit(
    store: &Store,
    specs: &[SubjectSpec],
    pipeline: &PipelineOptions,
    shard_bytes: u64,
    unit: Unit,
    records: bool,
    progress: &dyn Progress,
) -> Result<UnitReport> {
    let mine = assigned(specs, unit);
    let mut report = UnitReport::default();
    progress.stage("build subjects", mine.len() as u64);
    for spec in mine {
        let timings = &report.timings;
        let key = if records {
            Some(timings.time(Stage::Cache, || result_key(spec, pipeline, shard_bytes))?)
        } else {
            None
        };
        let stored = match &key {
            Some(k) => Some(timings.time(Stage::Cache, || stored_result(store, spec, k))?),
            None => None,
        };
        let part = match stored {
            Some(Ok((decoded, _))) => {
                report.reused += 1;
                decoded.part
            }
            unusable => {
                let start = std::time::Instant::now();
                let part = build_part(store, spec, pipeline, shard_bytes, timings)?;
                if let Some(k) = &key {
                    let bytes = record::encode(k, &part, start.elapsed().as_secs_f64())?;
                    let name = record_name(k);
                    timings.time(Stage::Cache, || match unusable {
                        // A damaged record, or one whose shards are gone, is replaced.
                        Some(Err(Unusable::Damaged(_) | Unusable::ShardAbsent(_))) => {
                            store.replace_record(&name, &bytes)
                        }
                        _ => store.put_record(&name, &bytes),
                    })?;
                }
                report.computed += 1;
                part
            }
        };
        if let Some(reason) = &part.failure {
            report.failed.push((part.id.clone(), reason.clone()));
        }
        report.patches += part.n_patches();
        report.parts.push(part);
        progress.advance(1);
    }
    Ok(report)
}

/// Runs the pipeline on one subject and writes its shards.
fn build_part(
    store: &Store,
    spec: &SubjectSpec,
    pipeline: &PipelineOptions,
    shard_bytes: u64,
    timings: &Timings,
) -> Result<SubjectPart> {
    match build_subject(spec, pipeline, timings)? {
        SubjectOutcome::Ok(subject) => {
            timings.time(Stage::Write, || write_subject(store, *subject, shard_bytes))
        }
        SubjectOutcome::Failed(reason) => Ok(SubjectPart::failed(&spec.id, spec.split, &reason)),
    }
}

/// One subject in a [`Plan`].
#[derive(Clone, Debug, Serialize)]
pub struct PlannedSubject {
    /// Subject id.
    pub id: String,
    /// Its unit.
    pub unit: usize,
    /// Its result key.
    pub key: String,
    /// True when a record for the key is in the store (the reducer still checks it).
    pub done: bool,
}

/// The assignment of a build to `units` units and what is already done.
#[derive(Clone, Debug, Serialize)]
pub struct Plan {
    /// Number of units.
    pub units: usize,
    /// Every subject, in id order.
    pub subjects: Vec<PlannedSubject>,
    /// Units with at least one subject not done: the ones to (re-)submit.
    pub units_to_run: Vec<usize>,
    /// Subjects done.
    pub done: usize,
}

/// Plans a build over `units` units: one listing of the store's records, no record read.
pub fn plan(
    store: &Store,
    specs: &[SubjectSpec],
    pipeline: &PipelineOptions,
    shard_bytes: u64,
    units: usize,
) -> Result<Plan> {
    Unit::new(0, units)?;
    let have: std::collections::BTreeSet<String> = store.list_records()?.into_iter().collect();
    // Keys hash every input file: subjects in parallel, in order.
    let subjects: Vec<PlannedSubject> = by_rank(specs, units)
        .into_par_iter()
        .map(|(unit, spec)| {
            let key = result_key(spec, pipeline, shard_bytes)?;
            let done = have.contains(&record_name(&key));
            Ok(PlannedSubject {
                id: spec.id.clone(),
                unit,
                key,
                done,
            })
        })
        .collect::<Result<_>>()?;
    let mut units_to_run: Vec<usize> = subjects
        .iter()
        .filter(|s| !s.done)
        .map(|s| s.unit)
        .collect();
    units_to_run.sort_unstable();
    units_to_run.dedup();
    Ok(Plan {
        units,
        done: subjects.iter().filter(|s| s.done).count(),
        subjects,
        units_to_run,
    })
}
