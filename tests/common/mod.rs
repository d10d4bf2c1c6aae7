//! Shared helpers for the integration tests: fixed provenance and commit options, hand-made
//! subjects with known content, and an independent model of the documented canonical ordering
//! (subjects by id, points by point_id -> labels, patches by (label, image_id) stable).

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use porepatch::format::manifest::{Builder, Generator, Provenance, Source};
use porepatch::format::{
    CameraRow, PatchMeta, PointRow, Split, SubjectRow, SubjectStatus, PATCH_BYTES,
};
use porepatch::rng::SplitMix64;
use porepatch::writer::{PatchInput, PointInput};
use porepatch::{
    CommitOptions, Encoding, NoProgress, PairSource, RefExpect, Store, SubjectInput, VersionId,
    VersionWriter,
};

/// The creation time every test commit records (so ids never depend on the clock).
pub const CREATED: &str = "2024-05-06T07:08:09Z";

/// A small, fixed provenance.
pub fn provenance() -> Provenance {
    let mut options = BTreeMap::new();
    options.insert("test".to_string(), serde_json::Value::from(true));
    Provenance {
        generator: Generator {
            name: "test-descriptor".into(),
            architecture: "handcrafted".into(),
            weights_blake3: None,
            trained_on: None,
        },
        keypoint_detector: "test-detector".into(),
        anchor_threshold_px: 5.0,
        patch_size: 64,
        source: Source {
            dataset: "test-source".into(),
            subjects: Vec::new(),
        },
        builder: Builder {
            name: "porepatch-tests".into(),
            version: "0".into(),
            options,
        },
    }
}

/// Commit options with a fixed `created`.
pub fn options(label: &str, pairs: PairSource) -> CommitOptions {
    CommitOptions {
        dataset: "PorePatch-test".into(),
        label: label.into(),
        parents: Vec::new(),
        provenance: provenance(),
        pairs,
        created: Some(CREATED.into()),
    }
}

/// A fresh store in a fresh temp dir.
pub fn temp_store(encoding: Encoding) -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().expect("temp dir");
    let store = Store::create(dir.path().join("store"), encoding).expect("create store");
    (dir, store)
}

/// A deterministic pseudo-random pixel stream.
pub fn pixels(seed: u64, n_patches: usize) -> Vec<u8> {
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::with_capacity(n_patches * PATCH_BYTES);
    while out.len() < n_patches * PATCH_BYTES {
        out.extend_from_slice(&rng.next_u64().to_le_bytes());
    }
    out.truncate(n_patches * PATCH_BYTES);
    out
}

/// A subject to write: an ok subject or a failed one.
#[derive(Clone, Debug)]
pub enum Input {
    /// Added with `add_subject`.
    Ok(SubjectInput),
    /// Added with `add_failed`.
    Failed {
        /// Subject id.
        id: String,
        /// Split.
        split: Split,
        /// Failure reason.
        reason: String,
    },
}

impl Input {
    pub fn id(&self) -> &str {
        match self {
            Input::Ok(s) => &s.id,
            Input::Failed { id, .. } => id,
        }
    }
}

/// Adds every input to a writer in the given order.
pub fn add_all(writer: &mut VersionWriter<'_>, inputs: &[Input]) {
    for input in inputs {
        match input {
            Input::Ok(s) => writer.add_subject(s.clone()).expect("add_subject"),
            Input::Failed { id, split, reason } => {
                writer.add_failed(id, *split, reason).expect("add_failed")
            }
        }
    }
}

/// Writes `inputs` as one version (optionally with a shard cap) and returns its id.
pub fn write_version(
    store: &Store,
    inputs: &[Input],
    options: CommitOptions,
    shard_bytes: Option<u64>,
) -> VersionId {
    let mut writer = VersionWriter::new(store).expect("writer");
    if let Some(b) = shard_bytes {
        writer = writer.with_shard_bytes(b);
    }
    add_all(&mut writer, inputs);
    writer.commit(options, &NoProgress).expect("commit")
}

/// Writes `inputs` and points `ref_name` at the version.
pub fn write_ref(store: &Store, ref_name: &str, inputs: &[Input], pairs: PairSource) -> VersionId {
    let id = write_version(store, inputs, options("v1", pairs), None);
    store
        .set_ref(ref_name, &id, RefExpect::Any)
        .expect("set_ref");
    id
}

/// What a version written from some inputs must contain, computed independently of the writer.
#[derive(Clone, Debug)]
pub struct Expected {
    pub subjects: Vec<SubjectRow>,
    pub cameras: Vec<CameraRow>,
    pub points: Vec<PointRow>,
    /// Patch metadata in dataset order.
    pub metas: Vec<PatchMeta>,
    /// All pixels in dataset order.
    pub pixels: Vec<u8>,
    /// Dataset patch range of each subject (failed: empty).
    pub ranges: BTreeMap<String, Range<usize>>,
    /// Split of each subject.
    pub splits: BTreeMap<String, Split>,
}

impl Expected {
    pub fn len(&self) -> usize {
        self.metas.len()
    }

    pub fn patch(&self, i: usize) -> &[u8] {
        &self.pixels[i * PATCH_BYTES..(i + 1) * PATCH_BYTES]
    }

    /// Dataset indices of the patches of subjects in `split`, in order.
    pub fn split_indices(&self, split: Split) -> Vec<u32> {
        self.ranges
            .iter()
            .filter(|(id, _)| self.splits[*id] == split)
            .flat_map(|(_, r)| r.clone().map(|i| i as u32))
            .collect()
    }

    /// Patches of each label, in order.
    pub fn label_patches(&self) -> Vec<Vec<u32>> {
        let mut out = vec![Vec::new(); self.points.len()];
        for (i, m) in self.metas.iter().enumerate() {
            out[m.label as usize].push(i as u32);
        }
        out
    }
}

/// The canonical layout of `inputs` (SPEC: subjects by id; points by point_id give labels;
/// patches by (label, image_id), input order breaking ties).
pub fn expected(inputs: &[Input]) -> Expected {
    let mut sorted: Vec<&Input> = inputs.iter().collect();
    sorted.sort_by(|a, b| a.id().cmp(b.id()));
    let mut e = Expected {
        subjects: Vec::new(),
        cameras: Vec::new(),
        points: Vec::new(),
        metas: Vec::new(),
        pixels: Vec::new(),
        ranges: BTreeMap::new(),
        splits: BTreeMap::new(),
    };
    for input in sorted {
        match input {
            Input::Failed { id, split, reason } => {
                e.subjects.push(SubjectRow {
                    id: id.clone(),
                    status: SubjectStatus::Failed,
                    reason: Some(reason.clone()),
                    split: *split,
                    n_images: 0,
                    n_points: 0,
                    n_patches: 0,
                });
                let at = e.metas.len();
                e.ranges.insert(id.clone(), at..at);
                e.splits.insert(id.clone(), *split);
            }
            Input::Ok(s) => {
                let split = s.split.unwrap_or(Split::Train);
                let mut cameras = s.cameras.clone();
                cameras.sort_by_key(|c| c.image_id);
                for c in &mut cameras {
                    c.subject = s.id.clone();
                }
                let mut points: Vec<&PointInput> = s.points.iter().collect();
                points.sort_by_key(|p| p.point_id);
                let base = e.points.len() as u32;
                let label_of = |pid: u64| {
                    base + points
                        .iter()
                        .position(|p| p.point_id == pid)
                        .expect("point") as u32
                };
                let mut order: Vec<usize> = (0..s.patches.len()).collect();
                // Stable: ties keep input order.
                order.sort_by_key(|&i| (label_of(s.patches[i].point_id), s.patches[i].image_id));
                let start = e.metas.len();
                let mut views = vec![0u32; points.len()];
                for &i in &order {
                    let p: &PatchInput = &s.patches[i];
                    let label = label_of(p.point_id);
                    views[(label - base) as usize] += 1;
                    e.metas.push(PatchMeta {
                        label,
                        point_id: p.point_id,
                        image_id: p.image_id,
                        x: p.x,
                        y: p.y,
                    });
                    e.pixels
                        .extend_from_slice(&s.pixels[i * PATCH_BYTES..(i + 1) * PATCH_BYTES]);
                }
                for (k, p) in points.iter().enumerate() {
                    e.points.push(PointRow {
                        subject: s.id.clone(),
                        point_id: p.point_id,
                        label: base + k as u32,
                        xyz: p.xyz,
                        normal: p.normal,
                        rgb: p.rgb,
                        n_views: views[k],
                        anchor_dist_px: p.anchor_dist_px,
                    });
                }
                e.subjects.push(SubjectRow {
                    id: s.id.clone(),
                    status: SubjectStatus::Ok,
                    reason: None,
                    split,
                    n_images: cameras.len() as u32,
                    n_points: points.len() as u32,
                    n_patches: s.patches.len() as u64,
                });
                e.cameras.extend(cameras);
                e.ranges.insert(s.id.clone(), start..e.metas.len());
                e.splits.insert(s.id.clone(), split);
            }
        }
    }
    e
}

/// A COLMAP camera row (the `subject` field is left for the writer to fill in).
pub fn camera(image_id: u32, model_id: i32, model_name: &str, params: &[f64]) -> CameraRow {
    let f = f64::from(image_id);
    CameraRow {
        subject: "to-be-overwritten".into(),
        image_id,
        name: format!("img_{image_id:03}.png"),
        model_id,
        model_name: model_name.into(),
        width: 2000 + u64::from(image_id),
        height: 3000 + 2 * u64::from(image_id),
        params: params.to_vec(),
        // A unit quaternion (SPEC.md §4.2), distinct per image.
        qvec: {
            let q = [0.5 + f * 1e-3, -0.25, 0.125 + f * 1e-4, 0.0625];
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            q.map(|v| v / n)
        },
        tvec: [f * 0.1, -1.5, 2.75 + f],
    }
}

/// A point with distinctive values.
pub fn point(point_id: u64) -> PointInput {
    let f = point_id as f64;
    PointInput {
        point_id,
        xyz: [f * 0.001, -f * 0.002, 0.9 + f * 1e-6],
        normal: [0.0, 0.6, -0.8],
        rgb: [(point_id % 251) as u8, (point_id * 7 % 253) as u8, 42],
        anchor_dist_px: 0.25 + (point_id % 17) as f32 * 0.25,
    }
}

/// Builds a subject from `(point_id, image_id)` patches, with pixels from `seed`.
pub fn subject(
    id: &str,
    split: Option<Split>,
    cameras: Vec<CameraRow>,
    point_ids: &[u64],
    patches: &[(u64, u32)],
    seed: u64,
) -> SubjectInput {
    SubjectInput {
        id: id.into(),
        split,
        cameras,
        points: point_ids.iter().map(|&p| point(p)).collect(),
        patches: patches
            .iter()
            .enumerate()
            .map(|(i, &(point_id, image_id))| PatchInput {
                point_id,
                image_id,
                x: 100.25 + i as f32 * 1.5,
                y: 200.75 + (seed % 97) as f32 + i as f32 * 0.5,
            })
            .collect(),
        pixels: pixels(seed, patches.len()),
    }
}

/// The hand-made test set: five subjects added in non-sorted order, one failed, all three
/// splits, cameras of several models, points and patches shuffled, ties in (point, image),
/// one constant patch.
pub fn hand_made() -> Vec<Input> {
    let gamma = subject(
        "gamma",
        Some(Split::Holdout),
        vec![
            camera(3, 0, "SIMPLE_PINHOLE", &[6000.0, 1000.0, 1500.0]),
            camera(
                1,
                4,
                "OPENCV",
                &[7000.0, 7001.0, 1100.0, 1604.0, 0.01, -0.02, 0.001, 0.002],
            ),
        ],
        &[50, 7],
        &[(7, 3), (50, 1), (7, 1), (50, 1), (7, 3), (50, 3)],
        11,
    );
    let mut alpha = subject(
        "alpha",
        None, // default split: train
        vec![
            camera(10, 1, "PINHOLE", &[7000.0, 7000.0, 1100.0, 1604.0]),
            camera(2, 2, "SIMPLE_RADIAL", &[6500.0, 1000.0, 1500.0, -0.05]),
            camera(5, 3, "RADIAL", &[6400.0, 1000.0, 1500.0, -0.05, 0.01]),
        ],
        &[900, 3, 42, 17],
        &[
            (42, 10),
            (3, 5),
            (900, 2),
            (17, 10),
            (3, 2),
            (42, 2),
            (42, 5),
            (3, 10),
            (17, 2),
            (3, 5),
        ],
        22,
    );
    // Patch 2 (the only patch of point 900) is constant: per-patch normalization gives zeros.
    alpha.pixels[2 * PATCH_BYTES..3 * PATCH_BYTES].fill(128);
    let beta = subject(
        "beta",
        Some(Split::Test),
        (1..=4)
            .map(|i| camera(i, 1, "PINHOLE", &[7000.0, 7000.0, 1100.0, 1604.0]))
            .collect(),
        &[5, 1, 4, 2, 3],
        &[
            (1, 1),
            (2, 2),
            (3, 3),
            (4, 4),
            (5, 1),
            (1, 2),
            (2, 3),
            (3, 4),
            (4, 1),
            (5, 2),
            (1, 3),
            (3, 1),
            (5, 4),
        ],
        33,
    );
    let zeta = subject(
        "zeta",
        Some(Split::Train),
        Vec::new(), // no cameras: any image id is accepted
        &[2, 1],
        &[(2, 9), (1, 8), (2, 7), (1, 8)],
        44,
    );
    vec![
        Input::Ok(gamma),
        Input::Ok(alpha),
        Input::Failed {
            id: "delta".into(),
            split: Split::Test,
            reason: "no dense reconstruction".into(),
        },
        Input::Ok(beta),
        Input::Ok(zeta),
    ]
}

/// Flips all bits of the byte at `offset` of a file.
pub fn flip_byte(path: &Path, offset: usize) {
    let mut bytes = std::fs::read(path).expect("read object");
    bytes[offset] ^= 0xFF;
    std::fs::write(path, bytes).expect("write object");
}

/// Every file under `dir`, by relative path, with its bytes.
pub fn tree(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries {
            let path = entry.expect("dir entry").path();
            if path.is_dir() {
                walk(root, &path, out);
            } else {
                let rel = path.strip_prefix(root).expect("prefix").to_path_buf();
                out.insert(rel, std::fs::read(&path).expect("read file"));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// Reference f32 conversion of one patch, written independently of the library.
pub fn reference_f32(patch: &[u8], size: usize, normalize: porepatch::Normalize) -> Vec<f32> {
    let mut v: Vec<f32> = if size == 64 {
        patch.iter().map(|&p| p as f32).collect()
    } else {
        assert_eq!(size, 32);
        let mut out = Vec::with_capacity(32 * 32);
        for r in 0..32 {
            for c in 0..32 {
                let at = |rr: usize, cc: usize| patch[rr * 64 + cc] as u32;
                let s = at(2 * r, 2 * c)
                    + at(2 * r, 2 * c + 1)
                    + at(2 * r + 1, 2 * c)
                    + at(2 * r + 1, 2 * c + 1);
                out.push(s as f32 / 4.0);
            }
        }
        out
    };
    match normalize {
        porepatch::Normalize::None => {}
        porepatch::Normalize::Unit => v.iter_mut().for_each(|x| *x /= 255.0),
        porepatch::Normalize::PerPatch => {
            let n = v.len() as f64;
            let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
            let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
            let std = var.sqrt();
            for x in v.iter_mut() {
                *x = if std > 0.0 {
                    ((*x as f64 - mean) / std) as f32
                } else {
                    0.0
                };
            }
        }
    }
    v
}

/// Asserts two f32 slices agree: exactly, or within `tol` (absolute) when `tol > 0`.
pub fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        if tol == 0.0 {
            assert_eq!(g.to_bits(), w.to_bits(), "{what}: element {k}: {g} vs {w}");
        } else {
            assert!((g - w).abs() <= tol, "{what}: element {k}: {g} vs {w}");
        }
    }
}

/// A `.npy` file of `rows` × `cols` values in `descr` (`<f4`/`<f8`/`>f4`), C or Fortran order.
pub fn npy(descr: &str, fortran: bool, shape: &str, values: &[f64]) -> Vec<u8> {
    let mut header = format!(
        "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
        if fortran { "True" } else { "False" }
    );
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &v in values {
        match descr {
            "<f4" => out.extend_from_slice(&(v as f32).to_le_bytes()),
            ">f4" => out.extend_from_slice(&(v as f32).to_be_bytes()),
            _ => out.extend_from_slice(&v.to_le_bytes()),
        }
    }
    out
}
