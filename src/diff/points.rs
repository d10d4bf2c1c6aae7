//! Which 3D points persisted between two versions of a subject. Within one reconstruction
//! (the subject's cameras rows equal) points are matched by `point_id`. Otherwise B's
//! reconstruction is brought into A's frame by the similarity between the centres of the
//! cameras of images with the same name (Umeyama), and a B point persists when it and an A point
//! are each other's nearest neighbours within the tolerance.

use std::collections::BTreeMap;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::geometry::{centre, median_spacing, rotation, umeyama, KdTree, SimilarityReport};
use super::subjects::{Detail, Tables};
use super::summary::Summary;
use crate::format::{CameraRow, PointRow};

/// A subject's point persistence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointMatch {
    /// `point_id` (one reconstruction), `geometric` (aligned), or `none` (could not align).
    pub method: String,
    /// Why `none`.
    pub note: Option<String>,
    /// B's frame → A's (geometric).
    pub transform: Option<SimilarityReport>,
    /// The mutual-nearest-neighbour tolerance used, in A's world units (geometric).
    pub tolerance: Option<f64>,
    /// Points of A matched in B.
    pub persisted: u64,
    /// Points of B with no match in A.
    pub new: u64,
    /// Points of A with no match in B.
    pub lost: u64,
    /// How far persisted points moved, in A's world units (B's after alignment).
    pub displacement: Summary,
    /// The same in pixels of A's frontal view (pinhole projection; no lens distortion).
    pub displacement_px: Summary,
    /// Views per point, B − A, over persisted points.
    pub views_change: Summary,
}

/// Points over all subjects compared.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PointsDiff {
    /// Subjects compared (changed, ok in both).
    pub subjects: u64,
    /// Of those, how many were matched by each method.
    pub methods: BTreeMap<String, u64>,
    /// Points of A matched in B.
    pub persisted: u64,
    /// Points of B with no match in A.
    pub new: u64,
    /// Points of A with no match in B.
    pub lost: u64,
    /// Pooled over subjects (see [`PointMatch`]).
    pub displacement: Summary,
    /// Pooled.
    pub displacement_px: Summary,
    /// Pooled.
    pub views_change: Summary,
}

/// A subject's matching with the raw values pooled into [`PointsDiff`].
pub(super) struct Matched {
    method: &'static str,
    note: Option<String>,
    transform: Option<SimilarityReport>,
    tolerance: Option<f64>,
    /// `(i, j)`: the subject's A point i is B point j (indices into its points rows).
    pub pairs: Vec<(usize, usize)>,
    a_len: usize,
    b_len: usize,
    displacement: Vec<f64>,
    displacement_px: Vec<f64>,
    views_change: Vec<f64>,
}

impl Matched {
    pub fn report(&self) -> PointMatch {
        let persisted = self.pairs.len() as u64;
        PointMatch {
            method: self.method.into(),
            note: self.note.clone(),
            transform: self.transform.clone(),
            tolerance: self.tolerance,
            persisted,
            // Saturating: a hostile table may repeat a point id, matching one B point twice.
            new: (self.b_len as u64).saturating_sub(persisted),
            lost: (self.a_len as u64).saturating_sub(persisted),
            displacement: Summary::of(self.displacement.clone()),
            displacement_px: Summary::of(self.displacement_px.clone()),
            views_change: Summary::of(self.views_change.clone()),
        }
    }
}

impl PointsDiff {
    pub(super) fn pool(details: &[Detail]) -> Self {
        let mut out = PointsDiff::default();
        let (mut d, mut px, mut v) = (Vec::new(), Vec::new(), Vec::new());
        for m in details.iter().filter_map(|d| d.matched.as_ref()) {
            let r = m.report();
            out.subjects += 1;
            *out.methods.entry(r.method).or_default() += 1;
            out.persisted += r.persisted;
            out.new += r.new;
            out.lost += r.lost;
            d.extend_from_slice(&m.displacement);
            px.extend_from_slice(&m.displacement_px);
            v.extend_from_slice(&m.views_change);
        }
        out.displacement = Summary::of(d);
        out.displacement_px = Summary::of(px);
        out.views_change = Summary::of(v);
        out
    }
}

fn xyz(p: &PointRow) -> Vector3<f64> {
    Vector3::from(p.xyz)
}

/// Matches subject `id`'s points of A and B.
pub(super) fn match_subject(t: &Tables<'_>, id: &str, tolerance: Option<f64>) -> Matched {
    let (pa, pb) = (t.a.points_of(id), t.b.points_of(id));
    let (ca, cb) = (t.a.cameras_of(id), t.b.cameras_of(id));
    let mut m = Matched {
        method: "point_id",
        note: None,
        transform: None,
        tolerance: None,
        pairs: Vec::new(),
        a_len: pa.len(),
        b_len: pb.len(),
        displacement: Vec::new(),
        displacement_px: Vec::new(),
        views_change: Vec::new(),
    };
    let moved: Vec<Vector3<f64>> = if ca == cb {
        let by_id: BTreeMap<u64, usize> = pb
            .iter()
            .enumerate()
            .map(|(j, p)| (p.point_id, j))
            .collect();
        m.pairs = pa
            .iter()
            .enumerate()
            .filter_map(|(i, p)| by_id.get(&p.point_id).map(|&j| (i, j)))
            .collect();
        pb.iter().map(xyz).collect()
    } else {
        match align(ca, cb) {
            Ok((sim, report)) => {
                let moved: Vec<_> = pb.iter().map(|p| sim.apply(&xyz(p))).collect();
                let a: Vec<_> = pa.iter().map(xyz).collect();
                let tol = tolerance.unwrap_or_else(|| 0.5 * median_spacing(&a));
                m.method = "geometric";
                m.transform = Some(report);
                m.tolerance = Some(tol);
                m.pairs = mutual_nearest(&a, &moved, tol);
                moved
            }
            Err(note) => {
                m.method = "none";
                m.note = Some(note);
                return m;
            }
        }
    };
    let frontal = frontal(ca, pa);
    for &(i, j) in &m.pairs {
        let (x, y) = (xyz(&pa[i]), moved[j]);
        m.displacement.push((y - x).norm());
        if let Some(cam) = frontal {
            m.displacement_px.push(pixel_distance(cam, &x, &y));
        }
        m.views_change
            .push(f64::from(pb[j].n_views) - f64::from(pa[i].n_views));
    }
    m
}

/// The similarity taking B's camera centres to A's (images paired by name), with its report.
fn align(
    ca: &[CameraRow],
    cb: &[CameraRow],
) -> Result<(super::geometry::Similarity, SimilarityReport), String> {
    let by_name: BTreeMap<&str, &CameraRow> = ca.iter().map(|c| (c.name.as_str(), c)).collect();
    let (mut from, mut to) = (Vec::new(), Vec::new());
    for c in cb {
        if let Some(a) = by_name.get(c.name.as_str()) {
            from.push(centre(c));
            to.push(centre(a));
        }
    }
    let sim = umeyama(&from, &to).ok_or_else(|| {
        format!(
            "{} images of the same name in both reconstructions: need 3 or more, not all on one line",
            from.len()
        )
    })?;
    let rms = (from
        .iter()
        .zip(&to)
        .map(|(f, t)| (sim.apply(f) - t).norm_squared())
        .sum::<f64>()
        / from.len() as f64)
        .sqrt();
    Ok((sim, sim.report(from.len(), rms)))
}

/// Pairs `(i, j)` where `a[i]` and `b[j]` are each other's nearest neighbours within `tol`.
fn mutual_nearest(a: &[Vector3<f64>], b: &[Vector3<f64>], tol: f64) -> Vec<(usize, usize)> {
    let (ta, tb) = (KdTree::new(a), KdTree::new(b));
    let mut pairs = Vec::new();
    for (i, p) in a.iter().enumerate() {
        let Some((j, d)) = tb.nearest(p, None) else {
            continue;
        };
        if d <= tol && ta.nearest(&b[j as usize], None).map(|(k, _)| k as usize) == Some(i) {
            pairs.push((i, j as usize));
        }
    }
    pairs
}

/// A's frontal camera: the one looking straight at the subject's surface (its viewing direction
/// closest to the opposite of the points' mean normal; ties to the first row), `None` without
/// cameras or normals.
fn frontal<'c>(cameras: &'c [CameraRow], points: &[PointRow]) -> Option<&'c CameraRow> {
    let mean: Vector3<f64> = points
        .iter()
        .map(|p| Vector3::new(p.normal[0].into(), p.normal[1].into(), p.normal[2].into()))
        .sum();
    // A NaN norm (hostile normals) chooses no camera either.
    if mean.norm().partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let mut best: Option<(f64, &CameraRow)> = None;
    for c in cameras {
        // The camera's viewing direction in world coordinates: the third row of R.
        let view = rotation(c).row(2).transpose();
        let score = -view.dot(&mean);
        if best.is_none_or(|(s, _)| score > s) {
            best = Some((score, c));
        }
    }
    best.map(|(_, c)| c)
}

/// Focal length in pixels of a COLMAP camera model (the mean of fx and fy where there are two).
fn focal(c: &CameraRow) -> Option<f64> {
    let p = &c.params;
    let f = match c.model_name.as_str() {
        "SIMPLE_PINHOLE"
        | "SIMPLE_RADIAL"
        | "RADIAL"
        | "SIMPLE_RADIAL_FISHEYE"
        | "RADIAL_FISHEYE" => *p.first()?,
        "PINHOLE"
        | "OPENCV"
        | "OPENCV_FISHEYE"
        | "FULL_OPENCV"
        | "FOV"
        | "THIN_PRISM_FISHEYE"
        | "RAD_TAN_THIN_PRISM_FISHEYE" => (p.first()? + p.get(1)?) / 2.0,
        _ => return None,
    };
    (f.is_finite() && f > 0.0).then_some(f)
}

/// The distance in pixels between the pinhole projections of `x` and `y` (NaN when either is
/// behind the camera or the model is unknown: left out of the summary).
fn pixel_distance(c: &CameraRow, x: &Vector3<f64>, y: &Vector3<f64>) -> f64 {
    let Some(f) = focal(c) else {
        return f64::NAN;
    };
    let (r, t) = (rotation(c), Vector3::from(c.tvec));
    let project = |p: &Vector3<f64>| {
        let q = r * p + t;
        (q.z > 0.0).then(|| Vector3::new(f * q.x / q.z, f * q.y / q.z, 0.0))
    };
    match (project(x), project(y)) {
        (Some(u), Some(v)) => (u - v).norm(),
        _ => f64::NAN,
    }
}
