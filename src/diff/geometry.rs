//! Geometry of the point diff: camera centres from the cameras table, the similarity transform
//! between two reconstructions (Umeyama 1991), and nearest neighbours (a k-d tree).

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::format::CameraRow;

/// The world-to-camera rotation of a cameras-table row (its quaternion normalized).
pub fn rotation(camera: &CameraRow) -> Matrix3<f64> {
    let [w, x, y, z] = camera.qvec;
    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
        .to_rotation_matrix()
        .into_inner()
}

/// The camera centre in world coordinates: −Rᵀ·t.
pub fn centre(camera: &CameraRow) -> Vector3<f64> {
    -(rotation(camera).transpose() * Vector3::from(camera.tvec))
}

/// `x ↦ scale · R · x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    /// Scale s > 0.
    pub scale: f64,
    /// Rotation R.
    pub rotation: Matrix3<f64>,
    /// Translation t.
    pub translation: Vector3<f64>,
}

/// A similarity as the diff's JSON states it: scale, rotation as a unit quaternion (w, x, y, z)
/// and translation, with the RMS residual of the camera centres it was fitted to.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimilarityReport {
    /// Scale.
    pub scale: f64,
    /// Rotation quaternion (w, x, y, z).
    pub rotation: [f64; 4],
    /// Translation.
    pub translation: [f64; 3],
    /// Camera centres (images of the same name) it was fitted to.
    pub cameras: u64,
    /// RMS distance between the transformed and the target centres (target's units).
    pub rms_residual: f64,
}

impl Similarity {
    /// Applies the transform.
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * x) + self.translation
    }

    /// The report of this transform fitted to `cameras` pairs with `rms_residual`.
    pub fn report(&self, cameras: usize, rms_residual: f64) -> SimilarityReport {
        let q = UnitQuaternion::from_matrix(&self.rotation);
        SimilarityReport {
            scale: self.scale,
            rotation: [q.w, q.i, q.j, q.k],
            translation: [self.translation.x, self.translation.y, self.translation.z],
            cameras: cameras as u64,
            rms_residual,
        }
    }
}

/// The least-squares similarity taking `from[i]` to `to[i]` (Umeyama 1991), or `None` when the
/// points cannot fix one: fewer than 3, all in one place, or on one line.
pub fn umeyama(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Option<Similarity> {
    let n = from.len();
    if n < 3 || to.len() != n {
        return None;
    }
    let mean = |v: &[Vector3<f64>]| v.iter().sum::<Vector3<f64>>() / n as f64;
    let (mf, mt) = (mean(from), mean(to));
    let mut cov = Matrix3::zeros();
    let mut var = 0.0;
    for (f, t) in from.iter().zip(to) {
        let (df, dt) = (f - mf, t - mt);
        cov += dt * df.transpose();
        var += df.norm_squared();
    }
    cov /= n as f64;
    var /= n as f64;
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let d = svd.singular_values;
    // The singular values, largest first (whatever order the SVD returns them in).
    let mut sv = [d[0], d[1], d[2]];
    sv.sort_by(|a, b| b.total_cmp(a));
    // One point, or one line: no rotation about that line is determined.
    let positive = |v: f64| v > 0.0; // false for NaN too
    if !positive(var) || !positive(sv[0]) || sv[1] <= sv[0] * 1e-9 {
        return None;
    }
    let mut s = Matrix3::identity();
    if u.determinant() * v_t.determinant() < 0.0 {
        // A reflection fits better: flip the axis of the smallest singular value instead.
        let smallest = (0..3).min_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap_or(2);
        s[(smallest, smallest)] = -1.0;
    }
    let rotation = u * s * v_t;
    let scale = (Matrix3::from_diagonal(&d) * s).trace() / var;
    if !positive(scale) || !scale.is_finite() {
        return None;
    }
    Some(Similarity {
        scale,
        rotation,
        translation: mt - scale * (rotation * mf),
    })
}

/// A static k-d tree over 3D points: nearest neighbour in O(log n) expected.
pub struct KdTree<'a> {
    points: &'a [Vector3<f64>],
    /// Point indices, arranged so that each slice's middle element splits it on axis depth % 3.
    order: Vec<u32>,
}

impl<'a> KdTree<'a> {
    /// Builds the tree (at most u32::MAX points: the diff's points are one subject's labels).
    pub fn new(points: &'a [Vector3<f64>]) -> Self {
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        build(points, &mut order, 0);
        KdTree { points, order }
    }

    /// The nearest point to `q` other than `skip`: `(index, distance)`; ties go to the lower
    /// index. `None` when there is no other point.
    pub fn nearest(&self, q: &Vector3<f64>, skip: Option<u32>) -> Option<(u32, f64)> {
        let mut best = (f64::INFINITY, u32::MAX);
        search(self.points, &self.order, 0, q, skip, &mut best);
        (best.1 != u32::MAX).then(|| (best.1, best.0.sqrt()))
    }
}

fn build(points: &[Vector3<f64>], order: &mut [u32], depth: usize) {
    if order.len() <= 1 {
        return;
    }
    let axis = depth % 3;
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        points[a as usize][axis]
            .total_cmp(&points[b as usize][axis])
            .then(a.cmp(&b))
    });
    let (left, right) = order.split_at_mut(mid);
    build(points, left, depth + 1);
    build(points, &mut right[1..], depth + 1);
}

fn search(
    points: &[Vector3<f64>],
    order: &[u32],
    depth: usize,
    q: &Vector3<f64>,
    skip: Option<u32>,
    best: &mut (f64, u32),
) {
    if order.is_empty() {
        return;
    }
    let mid = order.len() / 2;
    let i = order[mid];
    let p = &points[i as usize];
    if Some(i) != skip {
        let d2 = (p - q).norm_squared();
        if d2 < best.0 || (d2 == best.0 && i < best.1) {
            *best = (d2, i);
        }
    }
    let axis = depth % 3;
    let diff = q[axis] - p[axis];
    let (near, far) = if diff < 0.0 {
        (&order[..mid], &order[mid + 1..])
    } else {
        (&order[mid + 1..], &order[..mid])
    };
    search(points, near, depth + 1, q, skip, best);
    if diff * diff <= best.0 {
        search(points, far, depth + 1, q, skip, best);
    }
}

/// The median distance from each point to its nearest other point (0 with fewer than 2).
pub fn median_spacing(points: &[Vector3<f64>]) -> f64 {
    let tree = KdTree::new(points);
    let gaps: Vec<f64> = (0..points.len() as u32)
        .filter_map(|i| tree.nearest(&points[i as usize], Some(i)).map(|(_, d)| d))
        .collect();
    super::summary::Summary::of(gaps).median
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn cloud(n: usize, seed: u64) -> Vec<Vector3<f64>> {
        let mut rng = SplitMix64::new(seed);
        let mut u = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        (0..n).map(|_| Vector3::new(u(), u(), u() * 0.3)).collect()
    }

    #[test]
    fn nearest_equals_brute_force() {
        let pts = cloud(500, 1);
        let tree = KdTree::new(&pts);
        for q in cloud(200, 2) {
            let brute = (0..pts.len())
                .map(|i| ((pts[i] - q).norm(), i as u32))
                .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
                .unwrap();
            let (i, d) = tree.nearest(&q, None).unwrap();
            assert_eq!((i, d), (brute.1, brute.0));
        }
        assert_eq!(
            tree.nearest(&pts[7], Some(7)).map(|(i, _)| i == 7),
            Some(false)
        );
        assert!(KdTree::new(&pts[..1]).nearest(&pts[0], Some(0)).is_none());
    }

    #[test]
    fn umeyama_recovers_a_similarity_and_refuses_a_line() {
        let from = cloud(16, 3);
        let truth = Similarity {
            scale: 2.5,
            rotation: UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0)
                .to_rotation_matrix()
                .into_inner(),
            translation: Vector3::new(4.0, -2.0, 0.5),
        };
        let to: Vec<_> = from.iter().map(|p| truth.apply(p)).collect();
        let got = umeyama(&from, &to).unwrap();
        assert!((got.scale - 2.5).abs() < 1e-9);
        assert!((got.rotation - truth.rotation).norm() < 1e-9);
        assert!((got.translation - truth.translation).norm() < 1e-9);
        let line: Vec<_> = (0..5)
            .map(|i| Vector3::new(f64::from(i), 0.0, 0.0))
            .collect();
        assert!(umeyama(&line, &line).is_none());
        assert!(umeyama(&from[..2], &to[..2]).is_none());
    }
}
