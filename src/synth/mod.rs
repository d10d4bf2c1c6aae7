//! Synthetic multi-view face captures as COLMAP workspaces, with exact ground truth.
//!
//! Every subject is a face-like height field (head shape, nose, brows, eye sockets, cheeks,
//! lips, chin; all varying per subject) covered with a procedural skin albedo at pore scale
//! (pores of 1–4 px at capture resolution with varying density and depth, furrows, expression
//! lines, freckles, eyebrow hair, low-frequency tone, per-subject skin tone). A rig of
//! PINHOLE cameras on an arc (yaw −40°…+40°, a little pitch) renders it with soft shading, a
//! per-camera gain and mild sensor noise. Because the albedo is a function of *surface*
//! coordinates, every camera sees exactly the same skin, so tests can demand that two views
//! of a 3D point look alike.
//!
//! [`generate_workspace`] writes, per subject `sNNN`:
//!
//! ```text
//! out/sNNN/images/cam_01.png … cam_16.png   8-bit greyscale
//! out/sNNN/sparse/0/{cameras,images,points3D}.{bin,txt}   the exact sparse model, both forms
//! out/sNNN/dense/fused.ply, fused.ply.vis   samples of the true surface with visibility
//! out/subjects.toml                          the subject list the builder reads
//! ```
//!
//! Details a consumer may rely on:
//!
//! - World frame in metres, head centre at the origin, x image-right, y down, z away from the
//!   rig; the face is about 0.16 m wide and the cameras 0.73–0.77 m from the arc centre.
//! - Cameras: PINHOLE, one camera per image, `image_id` = `camera_id` = 1…n in arc order
//!   (`cam_01` at yaw ≈ −40°), record order = id order, so a `.vis` index is `image_id − 1`.
//!   The frontal camera is the middle one (`cam_08` of 16).
//! - Sparse model: `dense_points / 10` points (200–4000), each observed exactly (its
//!   projection through the written pose) in every image that sees it; error 0. Each image
//!   also holds extra keypoints without a 3D point (one in nine), shuffled in as real
//!   features are.
//! - Dense cloud: `dense_points` area-uniform samples of the true surface with exact normals;
//!   a point lists a camera in `.vis` when it projects inside the image, faces it at a cosine
//!   above 0.1, nothing in the 3×3 pixels around its projection lies in front of its tangent
//!   plane, and the exact ray through it meets the surface first at the point. Only points
//!   seen by at least two cameras are kept.
//! - Failed subjects (see [`SynthFailure`]) still have their images and are listed in
//!   `subjects.toml`.
//!
//! Output is a pure function of [`SynthOptions`]: the same options give byte-identical files
//! whatever the number of threads.

mod grid;
mod noise;
mod render;
mod rig;
mod skin;
mod spots;
mod surface;
mod workspace;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::format::Split;
use crate::progress::Progress;
use crate::rng::SplitMix64;

pub use render::RenderedView;
pub use rig::SynthCamera;
pub use surface::SurfacePoint;

use noise::hash;
use render::{Lighting, Mesh};
use skin::{Skin, SkinParams};
use surface::FaceShape;

/// What to generate.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SynthOptions {
    /// Number of subjects (`s000`, `s001`, …), 1 to 10 000.
    pub subjects: usize,
    /// Seed: everything (shapes, skin, rig jitter, lights, noise) derives from it.
    pub seed: u64,
    /// Image width, pixels (32 to 4096).
    pub width: u32,
    /// Image height, pixels (32 to 4096).
    pub height: u32,
    /// Cameras on the arc (2 to 64; the rig has 16).
    pub cameras: usize,
    /// Target number of dense points per subject (1 to 2 000 000); fewer are written only if
    /// the surface seen by two cameras runs out of samples.
    pub dense_points: usize,
    /// Every `test_every`-th subject goes to the test split (0 = none).
    pub test_every: usize,
    /// Every `fail_every`-th subject gets a broken or missing reconstruction (0 = none), so
    /// builders have failed subjects to record.
    pub fail_every: usize,
}

impl Default for SynthOptions {
    /// 4 subjects of 16 views at 480×640 with 20 000 dense points each (a few seconds in a
    /// release build), the fourth in the test split, none failing.
    fn default() -> Self {
        SynthOptions {
            subjects: 4,
            seed: 1,
            width: 480,
            height: 640,
            cameras: 16,
            dense_points: 20_000,
            test_every: 4,
            fail_every: 0,
        }
    }
}

impl SynthOptions {
    /// Checks every field against its documented range.
    pub fn validate(&self) -> Result<()> {
        let range = |what: &str, v: usize, lo: usize, hi: usize| {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(Error::input(
                    format!("synth {what}"),
                    v,
                    format!("must be in {lo}..={hi}"),
                ))
            }
        };
        range("subjects", self.subjects, 1, 10_000)?;
        range("width", self.width as usize, 32, 4096)?;
        range("height", self.height as usize, 32, 4096)?;
        range("cameras", self.cameras, 2, 64)?;
        range("dense_points", self.dense_points, 1, 2_000_000)
    }

    /// The split of subject `index`.
    pub(crate) fn split_of(&self, index: usize) -> Split {
        if self.test_every > 0 && index % self.test_every == self.test_every - 1 {
            Split::Test
        } else {
            Split::Train
        }
    }

    /// How subject `index` is broken on purpose, if it is (the failing subjects cycle through
    /// the [`SynthFailure`] kinds).
    pub(crate) fn failure_of(&self, index: usize) -> Option<SynthFailure> {
        if self.fail_every == 0 || index % self.fail_every != self.fail_every - 1 {
            return None;
        }
        Some(match (index / self.fail_every) % 3 {
            0 => SynthFailure::MissingSparse,
            1 => SynthFailure::TruncatedSparse,
            _ => SynthFailure::MissingDense,
        })
    }
}

/// How a deliberately failed subject is broken.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SynthFailure {
    /// No `sparse/` directory at all.
    MissingSparse,
    /// `sparse/0` holds only the binary model, with `images.bin` cut in half.
    TruncatedSparse,
    /// No `dense/` directory (no `fused.ply`).
    MissingDense,
}

/// One generated subject.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSubject {
    /// Subject id (`s000` …).
    pub id: String,
    /// Its workspace directory (`out/<id>`).
    pub workspace: PathBuf,
    /// The frontal image's name (`cam_08.png` for 16 cameras).
    pub frontal: String,
    /// Split.
    pub split: Split,
    /// Whether its reconstruction is broken on purpose.
    pub failed: bool,
    /// How, if it is.
    pub failure: Option<SynthFailure>,
    /// Points written to `dense/fused.ply` (0 when it is missing).
    pub dense_points: usize,
}

/// What [`generate_workspace`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSummary {
    /// Every subject, in id order (also listed in `out/subjects.toml`).
    pub subjects: Vec<SynthSubject>,
}

/// The subject id of index `i`.
pub(crate) fn subject_id(i: usize) -> String {
    format!("s{i:03}")
}

/// Generates the workspaces of `options.subjects` subjects under `out` (created if needed;
/// an existing `out/<id>/{images,sparse,dense}` is replaced) and `out/subjects.toml`.
pub fn generate_workspace(
    out: &Path,
    options: &SynthOptions,
    progress: &dyn Progress,
) -> Result<SynthSummary> {
    options.validate()?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    progress.stage(
        "synthesize views",
        (options.subjects * options.cameras) as u64,
    );
    let mut subjects = Vec::with_capacity(options.subjects);
    for index in 0..options.subjects {
        let scene = SynthScene::new(options, index)?;
        let id = subject_id(index);
        let failure = options.failure_of(index);
        let dir = out.join(&id);
        let written =
            workspace::write_subject(&scene, &dir, options.dense_points, failure, progress)?;
        subjects.push(SynthSubject {
            id,
            workspace: dir,
            frontal: scene.cameras[rig::frontal_index(options.cameras)]
                .name
                .clone(),
            split: options.split_of(index),
            failed: failure.is_some(),
            failure,
            dense_points: written.dense_points,
        });
    }
    let mut list = String::from("# Synthetic subjects written by porepatch::synth\n");
    for s in &subjects {
        let _ = write!(
            list,
            "\n[[subject]]\nid = \"{}\"\nworkspace = \"{}\"\nfrontal = \"{}\"\nsplit = \"{}\"\n",
            s.id,
            s.id,
            s.frontal,
            s.split.as_str()
        );
    }
    let path = out.join("subjects.toml");
    let tmp = out.join(".subjects.toml.tmp");
    std::fs::write(&tmp, list).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
    Ok(SynthSummary { subjects })
}

/// The ground truth of one subject: its surface, skin, rig and lights. Building one bakes the
/// skin atlas (a fraction of a second at the default resolution).
#[derive(Clone, Debug)]
pub struct SynthScene {
    index: usize,
    seed: u64,
    shape: FaceShape,
    skin: Skin,
    cameras: Vec<SynthCamera>,
    lighting: Lighting,
    mesh: Mesh,
}

impl SynthScene {
    /// The scene of subject `index` under `options` (independent of the other subjects).
    pub fn new(options: &SynthOptions, index: usize) -> Result<SynthScene> {
        options.validate()?;
        let seed = options.seed;
        let mut rng = SplitMix64::new(hash(&[seed, index as u64, 0x0005_CE4E]));
        let shape = FaceShape::random(&mut rng);
        let skin_params = SkinParams::random(&mut rng);
        let cameras = rig::build_rig(options.cameras, options.width, options.height, &mut rng);
        let lighting = Lighting::random(&mut rng, options.cameras);
        let p = rig::footprint(options.width, options.height);
        let skin = Skin::bake(&shape, skin_params, p, &lighting);
        // The mesh only picks the layer each pixel sees; exact hits come from Newton's method.
        let mesh = Mesh::new(&shape, (3.0 * p).clamp(5e-4, 1.2e-3));
        Ok(SynthScene {
            index,
            seed,
            shape,
            skin,
            cameras,
            lighting,
            mesh,
        })
    }

    /// The cameras, in image-id order (= record order of `images.bin`).
    pub fn cameras(&self) -> &[SynthCamera] {
        &self.cameras
    }

    /// The true surface point above face-plane coordinates `(x, y)` (metres), if there is skin.
    pub fn surface_point(&self, x: f64, y: f64) -> Option<SurfacePoint> {
        self.shape.point(x, y)
    }

    /// The grey albedo (0–1) of the skin at the surface point `xyz` (looked up by its surface
    /// coordinates `x, y`).
    pub fn albedo(&self, xyz: [f64; 3]) -> f64 {
        self.skin.albedo(xyz[0], xyz[1])
    }

    /// Where camera `camera` (0-based) images the world point `xyz`, COLMAP convention.
    pub fn surface_point_to_pixel(&self, camera: usize, xyz: [f64; 3]) -> Option<[f64; 2]> {
        self.cameras.get(camera)?.project(xyz)
    }

    /// Renders camera `camera` (0-based): exactly the pixels written to its PNG.
    pub fn render(&self, camera: usize) -> Result<RenderedView> {
        let cam = self.camera(camera)?;
        let noise_seed = hash(&[self.seed, self.index as u64, camera as u64, 0x0009_015E]);
        Ok(render::render(
            &self.shape,
            &self.skin,
            &self.lighting,
            &self.mesh,
            cam,
            camera,
            noise_seed,
        ))
    }

    /// Whether camera `camera` sees surface point `xyz` with normal `normal` in its rendered
    /// `view` — the test behind `fused.ply.vis`: inside the image, facing the camera at more
    /// than a grazing angle, and not occluded (checked against the view's depth).
    pub fn visible(
        &self,
        camera: usize,
        view: &RenderedView,
        xyz: [f64; 3],
        normal: [f64; 3],
    ) -> bool {
        match self.cameras.get(camera) {
            Some(cam) if view.width == cam.width && view.height == cam.height => {
                render::visible(&self.shape, cam, view, xyz, normal)
            }
            _ => false,
        }
    }

    fn camera(&self, camera: usize) -> Result<&SynthCamera> {
        self.cameras.get(camera).ok_or_else(|| {
            Error::input(
                "synth camera",
                camera,
                format!("the rig has {} cameras", self.cameras.len()),
            )
        })
    }
}
