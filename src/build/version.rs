//! `porepatch build`: run the pipeline over a subject list and commit one version, reusing
//! cached subject results so an interrupted or repeated build does not recompute.
//!
//! The cache lives in `<store>/build-cache/<key>.subject`, keyed by the BLAKE3 of the builder
//! version, the pipeline options, the subject's list entry and the hashes of every input file
//! (model, dense cloud, visibility, depth maps, images, keypoints). Entries are written atomically
//! (temp + rename) and a damaged entry is a cache miss, never an error.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::pipeline::{build_subject, is_input_defect, locate, PipelineOptions, SubjectOutcome};
use super::subjects::SubjectSpec;
use super::timing::{Stage, Timings};
use crate::error::{Error, Result};
use crate::format::manifest::{Builder, Generator, Provenance, Source};
use crate::format::{CameraRow, Split, VersionId, PATCH_BYTES, PATCH_SIZE};
use crate::progress::Progress;
use crate::store::{RefExpect, Store};
use crate::writer::{
    CommitOptions, PairSource, PatchInput, PointInput, SubjectInput, VersionWriter,
};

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
    /// Use and fill the subject cache.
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
    /// Subjects taken from the cache.
    pub cached: usize,
    /// Subjects recorded as failed, with reasons.
    pub failed: Vec<(String, String)>,
    /// Patches in the version.
    pub patches: u64,
    /// Per-stage times (summed over threads).
    pub timings: Timings,
}

/// Builds every subject of `specs` and commits the version to ref `ref_name` (compare-and-swap
/// with `expect`).
pub fn build_version(
    store: &Store,
    specs: &[SubjectSpec],
    options: &BuildOptions,
    ref_name: &str,
    expect: RefExpect,
    progress: &dyn Progress,
) -> Result<BuildReport> {
    if options.pipeline.anchor_threshold_px.is_nan() || options.pipeline.anchor_threshold_px <= 0.0
    {
        return Err(Error::input(
            "anchor threshold",
            options.pipeline.anchor_threshold_px,
            "must be > 0 pixels",
        ));
    }
    let timings = Timings::default();
    let cache_dir = store.root().join("build-cache");
    let mut writer = VersionWriter::new(store)?.with_shard_bytes(options.shard_bytes);
    let mut report = BuildReport {
        version: VersionId::of(b""),
        computed: 0,
        cached: 0,
        failed: Vec::new(),
        patches: 0,
        timings: Timings::default(),
    };
    progress.stage("build subjects", specs.len() as u64);
    for spec in specs {
        // Hashing the inputs is only worth it when the cache is used.
        let key = if options.use_cache {
            Some(timings.time(Stage::Cache, || cache_key(spec, &options.pipeline))?)
        } else {
            None
        };
        let cached = key
            .as_ref()
            .and_then(|k| timings.time(Stage::Cache, || read_cache(&cache_dir, k)));
        let outcome = match cached {
            Some(outcome) => {
                report.cached += 1;
                outcome
            }
            None => {
                let outcome = build_subject(spec, &options.pipeline, &timings)?;
                if let Some(k) = &key {
                    timings.time(Stage::Cache, || write_cache(&cache_dir, k, &outcome))?;
                }
                report.computed += 1;
                outcome
            }
        };
        match outcome {
            SubjectOutcome::Ok(subject) => {
                report.patches += subject.patches.len() as u64;
                timings.time(Stage::Write, || writer.add_subject(*subject))?;
            }
            SubjectOutcome::Failed(reason) => {
                writer.add_failed(&spec.id, spec.split, &reason)?;
                report.failed.push((spec.id.clone(), reason));
            }
        }
        progress.advance(1);
    }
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
    let version = timings.time(Stage::Write, || {
        writer.commit_to_ref(commit, ref_name, expect, progress)
    })?;
    report.version = version;
    report.timings = timings;
    Ok(report)
}

/// An option as JSON, through serde's text form: an `f32` is recorded as the number its
/// shortest decimal names (`0.01`), not as the `f64` widening of its bits (`0.00999999977…`).
fn json_value(value: &impl Serialize) -> serde_json::Value {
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

/// The cache key of a subject: builder version, options, list entry and input file hashes.
fn cache_key(spec: &SubjectSpec, options: &PipelineOptions) -> Result<String> {
    let mut h = blake3::Hasher::new();
    h.update(concat!("porepatch-build-cache/2 ", env!("CARGO_PKG_VERSION"), "\n").as_bytes());
    let entry = serde_json::json!({
        "options": json_value(options),
        "id": spec.id,
        "frontal": spec.frontal,
        "split": spec.split,
    });
    h.update(entry.to_string().as_bytes());
    let mut files: Vec<PathBuf> = Vec::new();
    if let Some(k) = &spec.keypoints {
        files.push(k.clone());
    }
    if let Ok(layout) = locate(&spec.workspace) {
        files.extend(list_files(&layout.model));
        files.push(layout.ply.clone());
        files.extend(layout.vis.clone());
        if let Some(d) = &layout.depth_maps {
            files.extend(list_files(d));
        }
        files.extend(list_files(&layout.images));
    }
    for f in files {
        h.update(f.to_string_lossy().as_bytes());
        match hash_input_file(&f) {
            Ok(hash) => h.update(&hash),
            // A missing or malformed input is part of the key too: the subject fails the same
            // way again until the file is fixed, and a fixed file gives a new key.
            Err(e) if is_input_defect(&e) => h.update(b"<missing>"),
            // A read that failed for another reason must not produce a key at all.
            Err(e) => return Err(Error::io(&f, e)),
        };
    }
    Ok(h.finalize().to_hex().to_string())
}

/// BLAKE3 of a workspace file by plain reads: the user's files may still be changing, and a
/// memory map of a file that shrinks under it would be a SIGBUS, not an error.
fn hash_input_file(path: &Path) -> std::io::Result<[u8; 32]> {
    let mut hasher = blake3::Hasher::new();
    hasher.update_reader(fs::File::open(path)?)?;
    Ok(*hasher.finalize().as_bytes())
}

fn list_files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = fs::read_dir(dir)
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

const CACHE_MAGIC: &[u8; 8] = b"PPSUBJ1\n";

#[derive(Serialize, Deserialize)]
struct CachedSubject {
    failed: Option<String>,
    id: String,
    split: Option<Split>,
    cameras: Vec<CameraRow>,
    points: Vec<PointInput>,
    patches: Vec<PatchInput>,
}

fn write_cache(dir: &Path, key: &str, outcome: &SubjectOutcome) -> Result<()> {
    let (header, pixels): (CachedSubject, &[u8]) = match outcome {
        SubjectOutcome::Ok(s) => (
            CachedSubject {
                failed: None,
                id: s.id.clone(),
                split: s.split,
                cameras: s.cameras.clone(),
                points: s.points.clone(),
                patches: s.patches.clone(),
            },
            &s.pixels,
        ),
        SubjectOutcome::Failed(reason) => (
            CachedSubject {
                failed: Some(reason.clone()),
                id: String::new(),
                split: None,
                cameras: vec![],
                points: vec![],
                patches: vec![],
            },
            &[],
        ),
    };
    let json = serde_json::to_vec(&header)
        .map_err(|e| Error::input("build cache entry", key, e.to_string()))?;
    fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let temp = crate::store::temp_path(dir, "tmp");
    let target = dir.join(format!("{key}.subject"));
    let result = (|| {
        let mut f = crate::store::create_file(&temp)?;
        let io = |e| Error::io(&temp, e);
        f.write_all(CACHE_MAGIC).map_err(io)?;
        f.write_all(&(json.len() as u64).to_le_bytes())
            .map_err(io)?;
        f.write_all(&json).map_err(io)?;
        f.write_all(pixels).map_err(io)?;
        f.sync_all().map_err(io)?;
        fs::rename(&temp, &target).map_err(|e| Error::io(&target, e))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&temp);
    }
    result
}

/// A cached outcome, or `None` on a miss or any damage (then the subject is recomputed).
fn read_cache(dir: &Path, key: &str) -> Option<SubjectOutcome> {
    let bytes = fs::read(dir.join(format!("{key}.subject"))).ok()?;
    let rest = bytes.strip_prefix(CACHE_MAGIC)?;
    let len = u64::from_le_bytes(rest.get(..8)?.try_into().ok()?) as usize;
    let json = rest.get(8..8usize.checked_add(len)?)?;
    let pixels = rest.get(8 + len..)?;
    let header: CachedSubject = serde_json::from_slice(json).ok()?;
    if let Some(reason) = header.failed {
        return Some(SubjectOutcome::Failed(reason));
    }
    if pixels.len() != header.patches.len() * PATCH_BYTES {
        return None;
    }
    Some(SubjectOutcome::Ok(Box::new(SubjectInput {
        id: header.id,
        split: header.split,
        cameras: header.cameras,
        points: header.points,
        patches: header.patches,
        pixels: pixels.to_vec(),
    })))
}
