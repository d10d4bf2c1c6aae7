//! Procedurally generated skin-like patches for the demo, tests and benchmarks, until the
//! builder's synthetic faces (a later issue) replace them in `demo`.
//!
//! Each label gets a base texture (low-frequency tone plus dark pore blobs); each view of it is
//! that texture shifted by a few pixels with its own gain and sensor noise, so views of one label
//! correlate strongly and different labels do not.

use std::collections::BTreeMap;

use rayon::prelude::*;

use crate::error::Result;
use crate::format::manifest::{Builder, Generator, Provenance, Source};
use crate::format::{CameraRow, Split, VersionId, PATCH_BYTES, PATCH_SIZE};
use crate::progress::Progress;
use crate::rng::SplitMix64;
use crate::store::{RefExpect, Store};
use crate::writer::{
    CommitOptions, PairSource, PatchInput, PointInput, SubjectInput, VersionWriter,
};

/// The shape of a procedural version.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ProceduralSpec {
    /// Number of subjects.
    pub subjects: usize,
    /// Labels (3D points) per subject.
    pub labels_per_subject: usize,
    /// Views per label (≥ 2), at most 16 (the rig's cameras).
    pub views: usize,
    /// Every `test_every`-th subject goes to the test split (0 = none).
    pub test_every: usize,
    /// Seed.
    pub seed: u64,
}

impl Default for ProceduralSpec {
    fn default() -> Self {
        ProceduralSpec {
            subjects: 4,
            labels_per_subject: 500,
            views: 6,
            test_every: 4,
            seed: 1,
        }
    }
}

const CAMERAS: u32 = 16;

/// Fills `out` (64×64) with one view of a label's skin texture.
fn render_view(base: &[f32], rng: &mut SplitMix64, out: &mut [u8]) {
    let n = PATCH_SIZE as i64;
    let margin = 4i64;
    let big = (PATCH_SIZE as i64) + 2 * margin;
    let dx = (rng.below(5) as i64) - 2;
    let dy = (rng.below(5) as i64) - 2;
    let gain = 0.85 + 0.3 * (rng.below(1000) as f32 / 1000.0);
    let bias = (rng.below(21) as f32) - 10.0;
    for r in 0..n {
        for c in 0..n {
            let v = base[((r + margin + dy) * big + (c + margin + dx)) as usize];
            let noise = (rng.next_u64() >> 61) as f32 - 3.5; // ±3.5 grey levels
            out[(r * n + c) as usize] = (v * gain + bias + noise).clamp(0.0, 255.0) as u8;
        }
    }
}

/// A (64+8)² base texture: smooth tone plus 6-14 dark pores of radius 1-3 px.
fn base_texture(rng: &mut SplitMix64, tone: f32) -> Vec<f32> {
    let big = PATCH_SIZE + 8;
    let grid = 5usize;
    let knots: Vec<f32> = (0..grid * grid)
        .map(|_| (rng.below(41) as f32) - 20.0)
        .collect();
    let mut img = vec![0f32; big * big];
    for r in 0..big {
        for c in 0..big {
            let (gy, gx) = (
                r as f32 / big as f32 * (grid - 1) as f32,
                c as f32 / big as f32 * (grid - 1) as f32,
            );
            let (y0, x0) = (gy as usize, gx as usize);
            let (fy, fx) = (gy - y0 as f32, gx - x0 as f32);
            let k = |y: usize, x: usize| knots[y.min(grid - 1) * grid + x.min(grid - 1)];
            let top = k(y0, x0) * (1.0 - fx) + k(y0, x0 + 1) * fx;
            let bot = k(y0 + 1, x0) * (1.0 - fx) + k(y0 + 1, x0 + 1) * fx;
            img[r * big + c] = tone + top * (1.0 - fy) + bot * fy;
        }
    }
    let pores = 6 + rng.below(9) as usize;
    for _ in 0..pores {
        let (py, px) = (rng.below(big as u64) as f32, rng.below(big as u64) as f32);
        let radius = 1.0 + rng.below(3) as f32;
        let depth = 30.0 + rng.below(50) as f32;
        let reach = (radius * 3.0) as i64;
        for r in (py as i64 - reach).max(0)..(py as i64 + reach).min(big as i64) {
            for c in (px as i64 - reach).max(0)..(px as i64 + reach).min(big as i64) {
                let d2 = (r as f32 - py).powi(2) + (c as f32 - px).powi(2);
                img[r as usize * big + c as usize] -= depth * (-d2 / (2.0 * radius * radius)).exp();
            }
        }
    }
    img
}

fn subject_id(i: usize) -> String {
    format!("s{i:03}")
}

/// Generates subject `index` of `spec` (deterministic, independent of other subjects).
pub fn procedural_subject(spec: &ProceduralSpec, index: usize) -> SubjectInput {
    let views = spec.views.clamp(2, CAMERAS as usize);
    let mut rng = SplitMix64::new(spec.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let tone = 110.0 + rng.below(90) as f32;
    let cameras = (1..=CAMERAS)
        .map(|image_id| {
            let angle = (f64::from(image_id) - 8.5) * 0.08;
            let (s, c) = ((angle / 2.0).sin(), (angle / 2.0).cos());
            CameraRow {
                subject: subject_id(index),
                image_id,
                name: format!("cam_{image_id:02}.png"),
                model_id: 1,
                model_name: "PINHOLE".into(),
                width: 2200,
                height: 3208,
                params: vec![7000.0, 7000.0, 1100.0, 1604.0],
                qvec: [c, 0.0, s, 0.0],
                tvec: [0.0, 0.0, 1.0],
            }
        })
        .collect();
    let labels = spec.labels_per_subject;
    let seeds: Vec<u64> = (0..labels).map(|_| rng.next_u64()).collect();
    let per_label: Vec<(PointInput, Vec<PatchInput>, Vec<u8>)> = seeds
        .par_iter()
        .enumerate()
        .map(|(l, &seed)| {
            let mut r = SplitMix64::new(seed);
            let base = base_texture(&mut r, tone);
            let point_id = 1000 + 7 * l as u64;
            let point = PointInput {
                point_id,
                xyz: [(l % 97) as f64 * 1e-3, (l / 97) as f64 * 1e-3, 0.9],
                normal: [0.0, 0.0, -1.0],
                rgb: [tone as u8, (tone * 0.8) as u8, (tone * 0.7) as u8],
                anchor_dist_px: (r.below(500) as f32) / 100.0,
            };
            // Views on distinct cameras: a random start on the arc, consecutive cameras.
            let first = r.below(u64::from(CAMERAS) - views as u64 + 1) as u32;
            let mut pixels = vec![0u8; views * PATCH_BYTES];
            let mut patches = Vec::with_capacity(views);
            for v in 0..views {
                render_view(
                    &base,
                    &mut r,
                    &mut pixels[v * PATCH_BYTES..(v + 1) * PATCH_BYTES],
                );
                patches.push(PatchInput {
                    point_id,
                    image_id: first + v as u32 + 1,
                    x: 200.0 + (r.below(180_000) as f32) / 100.0,
                    y: 300.0 + (r.below(260_000) as f32) / 100.0,
                });
            }
            (point, patches, pixels)
        })
        .collect();
    let mut subject = SubjectInput {
        id: subject_id(index),
        split: Some(
            if spec.test_every > 0 && index % spec.test_every == spec.test_every - 1 {
                Split::Test
            } else {
                Split::Train
            },
        ),
        cameras,
        ..Default::default()
    };
    for (point, patches, pixels) in per_label {
        subject.points.push(point);
        subject.patches.extend(patches);
        subject.pixels.extend_from_slice(&pixels);
    }
    subject
}

/// Provenance recorded for procedural versions.
pub fn procedural_provenance(spec: &ProceduralSpec) -> Provenance {
    let mut options = BTreeMap::new();
    options.insert("subjects".into(), spec.subjects.into());
    options.insert("labels_per_subject".into(), spec.labels_per_subject.into());
    options.insert("views".into(), spec.views.into());
    options.insert("test_every".into(), spec.test_every.into());
    // A u64 may exceed 2^53 - 1, the largest integer a canonical manifest holds (SPEC.md §5.1).
    options.insert("seed".into(), spec.seed.to_string().into());
    Provenance {
        generator: Generator {
            name: "procedural".into(),
            architecture: "none".into(),
            weights_blake3: None,
            trained_on: None,
        },
        keypoint_detector: "none (procedural patches)".into(),
        anchor_threshold_px: 5.0,
        patch_size: PATCH_SIZE as u32,
        source: Source {
            dataset: "porepatch-procedural".into(),
            subjects: Vec::new(),
        },
        builder: Builder {
            name: "porepatch procedural".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            options,
        },
    }
}

/// Writes a procedural version and points `ref_name` at it. Pairs: 100,000 by default scaled
/// down to at most 10 per test patch, seed = `spec.seed`.
pub fn write_procedural_version(
    store: &Store,
    spec: &ProceduralSpec,
    ref_name: &str,
    progress: &dyn Progress,
) -> Result<VersionId> {
    let mut writer = VersionWriter::new(store)?;
    progress.stage("generate subjects", spec.subjects as u64);
    let mut test_patches = 0usize;
    for i in 0..spec.subjects {
        let subject = procedural_subject(spec, i);
        if subject.split == Some(Split::Test) {
            test_patches += subject.patches.len();
        }
        writer.add_subject(subject)?;
        progress.advance(1);
    }
    let options = CommitOptions {
        dataset: "PorePatch-procedural".into(),
        label: "v1".into(),
        parents: Vec::new(),
        provenance: procedural_provenance(spec),
        pairs: PairSource::Random {
            count: (test_patches * 10).min(100_000),
            seed: spec.seed,
        },
        created: None,
    };
    writer.commit_to_ref(options, ref_name, RefExpect::Any, progress)
}
