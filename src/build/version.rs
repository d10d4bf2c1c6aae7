//! `porepatch build`: run the pipeline over a subject list and commit one version.
//!
//! A build is its units ([`super::units`]) followed by the commit: [`build_version`] runs every
//! subject in this process, [`commit_version`] is the reducer of a build whose units ran
//! elsewhere. Both assemble the version from the same per-subject parts, so they give the same
//! version id. Results are kept as records in the store (`build-cache/<key>.result`, keyed by
//! the BLAKE3 of the builder version, the options, the subject's list entry and the hashes of
//! every input file), so an interrupted or repeated build does not recompute; a damaged record
//! is a miss, never an error.

use std::collections::BTreeMap;

use rayon::prelude::*;
use serde::Serialize;

use super::pipeline::PipelineOptions;
use super::subjects::SubjectSpec;
use super::timing::Timings;
use super::units::{result_key, run_unit, stored_result, Unit, Unusable};
use crate::error::{Error, Result};
use crate::format::manifest::{Builder, Generator, LabelLayout, Provenance, Source};
use crate::format::{VersionId, PATCH_SIZE};
use crate::progress::Progress;
use crate::store::{RefExpect, Store};
use crate::writer::{assemble_version, CommitOptions, PairSource, SubjectPart};

/// Everything a build records besides the per-subject pipeline options.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// Per-subject pipeline.
    pub pipeline: PipelineOptions,
    /// Dataset name (`PorePatch`).
    pub dataset: String,
    /// Version label (`v1`).
    pub label: String,
    /// The generating descriptor.
    pub generator: Generator,
    /// Source data set name.
    pub source_dataset: String,
    /// Parent versions.
    pub parents: Vec<VersionId>,
    /// Verification pairs over the test split (100,000).
    pub pairs: usize,
    /// Pair seed.
    pub pair_seed: u64,
    /// Shard size cap in bytes.
    pub shard_bytes: u64,
    /// Use and fill the subject result records (the build cache).
    pub use_cache: bool,
    /// Creation time (RFC 3339); `None` = `SOURCE_DATE_EPOCH` or now.
    pub created: Option<String>,
    /// Further entries of `provenance.builder.options` (e.g. `dmce`: how the point clouds of a
    /// DMCE round were made); must not reuse the builder's own option names.
    pub recorded: BTreeMap<String, serde_json::Value>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            pipeline: PipelineOptions::default(),
            dataset: "PorePatch".into(),
            label: "v1".into(),
            generator: Generator {
                name: "PSIFT".into(),
                architecture: "handcrafted".into(),
                weights_blake3: None,
                trained_on: None,
            },
            source_dataset: "NeRSemble".into(),
            parents: Vec::new(),
            pairs: 100_000,
            pair_seed: 0,
            shard_bytes: crate::writer::DEFAULT_SHARD_BYTES,
            use_cache: true,
            created: None,
            recorded: BTreeMap::new(),
        }
    }
}

/// What a build did.
#[derive(Debug)]
pub struct BuildReport {
    /// The committed version.
    pub version: VersionId,
    /// Subjects computed in this run.
    pub computed: usize,
    /// Subjects taken from stored results.
    pub cached: usize,
    /// Subjects recorded as failed, with reasons.
    pub failed: Vec<(String, String)>,
    /// Patches in the version.
    pub patches: u64,
    /// Per-stage times (summed over threads).
    pub timings: Timings,
}

fn check_options(options: &BuildOptions) -> Result<()> {
    let t = options.pipeline.anchor_threshold_px;
    if t.is_nan() || t <= 0.0 {
        return Err(Error::input("anchor threshold", t, "must be > 0 pixels"));
    }
    Ok(())
}

/// Builds every subject of `specs` in this process and commits the version to ref `ref_name`
/// (compare-and-swap with `expect`): unit 0 of 1, then the commit.
pub fn build_version(
    store: &Store,
    specs: &[SubjectSpec],
    options: &BuildOptions,
    ref_name: &str,
    expect: RefExpect,
    progress: &dyn Progress,
) -> Result<BuildReport> {
    check_options(options)?;
    crate::store::check_ref_name(ref_name)?;
    // Held from the first shard to the ref, so a local `gc` cannot remove shards in between.
    let _lock = store.lock_shared()?;
    let unit = run_unit(
        store,
        specs,
        &options.pipeline,
        options.shard_bytes,
        Unit::ALL,
        options.use_cache,
        progress,
    )?;
    let version = commit_parts(store, specs, unit.parts, options, ref_name, expect)?;
    Ok(BuildReport {
        version,
        computed: unit.computed,
        cached: unit.reused,
        failed: unit.failed,
        patches: unit.patches,
        timings: unit.timings,
    })
}

/// Runs unit `unit` of a build (see [`super::units`]); commits nothing.
pub fn build_unit(
    store: &Store,
    specs: &[SubjectSpec],
    options: &BuildOptions,
    unit: Unit,
    progress: &dyn Progress,
) -> Result<super::units::UnitReport> {
    check_options(options)?;
    let _lock = store.lock_shared()?;
    run_unit(
        store,
        specs,
        &options.pipeline,
        options.shard_bytes,
        unit,
        true,
        progress,
    )
}

/// What the reducer did.
#[derive(Debug, Serialize)]
pub struct CommitReport {
    /// The committed version.
    pub version: VersionId,
    /// Subjects assembled.
    pub subjects: usize,
    /// Failed subjects among them.
    pub failed: usize,
    /// Record bytes read (the reducer reads no shard).
    pub record_bytes: u64,
    /// The sum of the units' recorded build times, seconds.
    pub unit_seconds: f64,
}

/// The reducer: checks that every subject of `specs` has a valid result for the current inputs
/// and options, then assembles and commits the version exactly as [`build_version`] would and
/// moves `ref_name` (compare-and-swap with `expect`). Subjects without one make it fail with
/// [`Error::Incomplete`], naming them. Waits for nothing and reads no pixel.
pub fn commit_version(
    store: &Store,
    specs: &[SubjectSpec],
    options: &BuildOptions,
    ref_name: &str,
    expect: RefExpect,
    progress: &dyn Progress,
) -> Result<CommitReport> {
    check_options(options)?;
    crate::store::check_ref_name(ref_name)?;
    let _lock = store.lock_shared()?;
    progress.stage("read results", specs.len() as u64);
    // Keys hash every input file and records may be remote: subjects in parallel, in order.
    let results: Vec<_> = specs
        .par_iter()
        .map(|spec| {
            let key = result_key(spec, &options.pipeline, options.shard_bytes)?;
            let result = stored_result(store, spec, &key)?;
            progress.advance(1);
            Ok((spec, result))
        })
        .collect::<Result<_>>()?;
    let mut parts = Vec::with_capacity(specs.len());
    let mut missing = Vec::new();
    let (mut record_bytes, mut unit_seconds) = (0u64, 0.0);
    for (spec, result) in results {
        match result {
            Ok((decoded, bytes)) => {
                record_bytes += bytes;
                unit_seconds += decoded.seconds;
                parts.push(decoded.part);
            }
            Err(why) => missing.push((spec.id.clone(), describe(&why))),
        }
    }
    if !missing.is_empty() {
        missing.sort();
        return Err(Error::Incomplete {
            store: store.origin(),
            missing,
        });
    }
    let failed = parts.iter().filter(|p| p.failure.is_some()).count();
    let subjects = parts.len();
    let version = commit_parts(store, specs, parts, options, ref_name, expect)?;
    Ok(CommitReport {
        version,
        subjects,
        failed,
        record_bytes,
        unit_seconds,
    })
}

fn describe(why: &Unusable) -> String {
    match why {
        Unusable::Missing => "no result for the current inputs and options".into(),
        Unusable::Damaged(reason) => format!("damaged result record: {reason}"),
        Unusable::ShardAbsent(id) => format!("its shard {id} is not in the store"),
    }
}

/// Assembles the parts into a version and moves the ref.
fn commit_parts(
    store: &Store,
    specs: &[SubjectSpec],
    parts: Vec<SubjectPart>,
    options: &BuildOptions,
    ref_name: &str,
    expect: RefExpect,
) -> Result<VersionId> {
    let commit = CommitOptions {
        dataset: options.dataset.clone(),
        label: options.label.clone(),
        parents: options.parents.clone(),
        provenance: provenance(
            options,
            specs.iter().filter(|s| s.keypoints.is_some()).count(),
        ),
        pairs: PairSource::Random {
            count: options.pairs,
            seed: options.pair_seed,
        },
        created: options.created.clone(),
    };
    let version = assemble_version(store, parts, LabelLayout::Local, commit)?;
    store.set_ref(ref_name, &version, expect)?;
    Ok(version)
}

/// An option as JSON, through serde's text form: an `f32` is recorded as the number its
/// shortest decimal names (`0.01`), not as the `f64` widening of its bits (`0.00999999977…`).
pub(crate) fn json_value(value: &impl Serialize) -> serde_json::Value {
    serde_json::to_string(value)
        .ok()
        .and_then(|text| serde_json::from_str(&text).ok())
        // Invariant: the option types here are plain structs of numbers, which serialize.
        .expect("build options serialize to JSON")
}

fn provenance(options: &BuildOptions, subjects_with_keypoint_files: usize) -> Provenance {
    let p = &options.pipeline;
    let d = &p.dog;
    let mut opts = BTreeMap::new();
    opts.insert("anchor_threshold_px".into(), p.anchor_threshold_px.into());
    opts.insert("min_views".into(), p.min_views.into());
    opts.insert("min_dense_points".into(), p.min_dense_points.into());
    opts.insert("depth_tolerance".into(), json_value(&p.depth_tolerance));
    opts.insert("dog".into(), json_value(d));
    if let Some(psift) = &p.psift {
        opts.insert("psift".into(), json_value(psift));
    }
    opts.insert("pairs".into(), options.pairs.into());
    // A u64 may exceed 2^53 - 1, the largest integer a canonical manifest holds (SPEC.md §5.1).
    opts.insert("pair_seed".into(), options.pair_seed.to_string().into());
    opts.insert("shard_bytes".into(), options.shard_bytes.into());
    for (k, v) in &options.recorded {
        opts.entry(k.clone()).or_insert_with(|| v.clone());
    }
    Provenance {
        generator: options.generator.clone(),
        // Names only: the detector's parameters are recorded as numbers in `builder.options.dog`
        // (formatting floats into a string would tie the version id to one language's printer).
        keypoint_detector: if subjects_with_keypoint_files > 0 {
            format!("keypoints files ({subjects_with_keypoint_files} subjects), else porepatch DoG (builder.options.dog)")
        } else if p.psift.is_some() {
            "porepatch PSIFT detector, adaptive pore ratio (builder.options.psift)".to_string()
        } else {
            "porepatch DoG, PSIFT-style fine scales (builder.options.dog)".to_string()
        },
        anchor_threshold_px: p.anchor_threshold_px,
        patch_size: PATCH_SIZE as u32,
        source: Source {
            dataset: options.source_dataset.clone(),
            subjects: Vec::new(),
        },
        builder: Builder {
            name: "porepatch build".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            options: opts,
        },
    }
}
