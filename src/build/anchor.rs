//! Keypoint anchoring: which dense 3D points project near a detected keypoint.
//!
//! The builder keeps a dense point only if its projection into the frontal image lies within a
//! small radius (5 px) of a keypoint. With millions of points and tens of thousands of
//! keypoints a quadratic scan is out of the question, so keypoints are bucketed in a uniform
//! grid whose cell size is the search radius: a query then inspects a 3×3 block of cells.

use super::detect::Keypoint;

/// Upper bound on grid cells per keypoint; beyond it the cell size is enlarged (see
/// [`KeypointGrid::new`]). Keeps memory linear in the number of keypoints.
const MAX_CELLS_PER_KEYPOINT: u64 = 4;
/// Grids this small are always allowed, however few keypoints there are.
const MIN_CELL_BUDGET: u64 = 4096;

/// A uniform-grid spatial index over keypoint positions, for exact radius-limited
/// nearest-neighbour queries.
///
/// Keypoints with a non-finite `x` or `y` are not indexed and are never returned.
/// Indices returned by queries are positions in the slice given to [`KeypointGrid::new`].
#[derive(Debug, Clone)]
pub struct KeypointGrid {
    /// Cell side length actually used.
    cell: f64,
    /// World position of the grid's (0, 0) cell corner.
    origin: (f64, f64),
    /// Number of cells along x and y.
    nx: usize,
    ny: usize,
    /// CSR layout: the keypoints of cell `i` are `items[starts[i]..starts[i + 1]]`, each in
    /// ascending keypoint index order.
    starts: Vec<u32>,
    items: Vec<(u32, f32, f32)>,
}

impl KeypointGrid {
    /// Indexes `keypoints` by `(x, y)` with cells of side `cell_size` (use the anchoring
    /// threshold, e.g. 5 px).
    ///
    /// The cell size affects only speed, never results: queries are exact for any radius.
    /// A non-finite or non-positive `cell_size`, or one so small that the grid would exceed
    /// `max(4096, 4 × keypoints)` cells, is replaced by the smallest size that respects that
    /// budget. Keypoints beyond `u32::MAX` are ignored (far beyond any real image).
    pub fn new(keypoints: &[Keypoint], cell_size: f32) -> KeypointGrid {
        let pts: Vec<(u32, f32, f32)> = keypoints
            .iter()
            .take(u32::MAX as usize)
            .enumerate()
            .filter(|(_, k)| k.x.is_finite() && k.y.is_finite())
            .map(|(i, k)| (i as u32, k.x, k.y))
            .collect();
        if pts.is_empty() {
            return KeypointGrid {
                cell: 1.0,
                origin: (0.0, 0.0),
                nx: 0,
                ny: 0,
                starts: vec![0],
                items: Vec::new(),
            };
        }
        let (mut min_x, mut min_y) = (f64::INFINITY, f64::INFINITY);
        let (mut max_x, mut max_y) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        for &(_, x, y) in &pts {
            min_x = min_x.min(x as f64);
            min_y = min_y.min(y as f64);
            max_x = max_x.max(x as f64);
            max_y = max_y.max(y as f64);
        }
        let (ext_x, ext_y) = (max_x - min_x, max_y - min_y);
        let budget = MIN_CELL_BUDGET.max(MAX_CELLS_PER_KEYPOINT * pts.len() as u64) as f64;
        let cells_for = |cell: f64| ((ext_x / cell).floor() + 1.0) * ((ext_y / cell).floor() + 1.0);
        let mut cell = cell_size as f64;
        if !(cell.is_finite() && cell > 0.0) || cells_for(cell) > budget {
            // Smallest square cell whose grid fits the budget; grow until the floor()s agree.
            let ext = ext_x.max(ext_y).max(f64::MIN_POSITIVE);
            cell = (ext_x * ext_y / budget).sqrt().max(ext / budget).max(1e-30);
            while cells_for(cell) > budget {
                cell *= 1.25;
            }
        }
        let nx = (ext_x / cell).floor() as usize + 1;
        let ny = (ext_y / cell).floor() as usize + 1;
        let cell_of = |x: f32, y: f32| -> usize {
            let cx = (((x as f64 - min_x) / cell).floor() as usize).min(nx - 1);
            let cy = (((y as f64 - min_y) / cell).floor() as usize).min(ny - 1);
            cy * nx + cx
        };

        // Counting sort into CSR; iterating `pts` in index order keeps each cell's list sorted
        // by keypoint index, which the tie-break relies on.
        let mut starts = vec![0u32; nx * ny + 1];
        for &(_, x, y) in &pts {
            starts[cell_of(x, y) + 1] += 1;
        }
        for i in 1..starts.len() {
            starts[i] += starts[i - 1];
        }
        let mut fill = starts.clone();
        let mut items = vec![(0u32, 0f32, 0f32); pts.len()];
        for &p in &pts {
            let c = cell_of(p.1, p.2);
            items[fill[c] as usize] = p;
            fill[c] += 1;
        }
        KeypointGrid {
            cell,
            origin: (min_x, min_y),
            nx,
            ny,
            starts,
            items,
        }
    }

    /// Number of indexed keypoints (those with finite coordinates).
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether no keypoint is indexed.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// The keypoint nearest to `(x, y)` with Euclidean distance `<= max_dist`, as
    /// `(keypoint index, distance)`.
    ///
    /// Exact: equal to a brute-force scan over all indexed keypoints. Distances are computed
    /// in `f64` as `sqrt(dx² + dy²)` from the `f32` coordinates (the returned value is that,
    /// rounded to `f32`); among keypoints at the same distance the lowest index wins. Returns
    /// `None` when no keypoint is close enough, when any argument is NaN, or when `max_dist` is
    /// negative. An infinite `max_dist` searches everything.
    pub fn nearest_within(&self, x: f32, y: f32, max_dist: f32) -> Option<(usize, f32)> {
        if self.items.is_empty()
            || !x.is_finite()
            || !y.is_finite()
            || max_dist.is_nan()
            || max_dist < 0.0
        {
            return None;
        }
        let (qx, qy, r) = (x as f64, y as f64, max_dist as f64);
        let r2 = r * r;
        // Cell ranges covering [q - r, q + r], clamped to the grid before any integer cast.
        let span = |q: f64, origin: f64, n: usize| -> Option<(usize, usize)> {
            let lo = ((q - r - origin) / self.cell).floor();
            let hi = ((q + r - origin) / self.cell).floor();
            let last = (n - 1) as f64;
            if hi < 0.0 || lo > last {
                return None;
            }
            Some((lo.max(0.0) as usize, hi.min(last) as usize))
        };
        let (cx0, cx1) = span(qx, self.origin.0, self.nx)?;
        let (cy0, cy1) = span(qy, self.origin.1, self.ny)?;

        let mut best: Option<(u32, f64)> = None;
        for cy in cy0..=cy1 {
            let row = cy * self.nx;
            let (a, b) = (
                self.starts[row + cx0] as usize,
                self.starts[row + cx1 + 1] as usize,
            );
            // Cells cx0..=cx1 of one grid row are contiguous in CSR order.
            for &(i, px, py) in &self.items[a..b] {
                let dx = px as f64 - qx;
                let dy = py as f64 - qy;
                let d2 = dx * dx + dy * dy;
                if d2 > r2 {
                    continue;
                }
                let better = match best {
                    None => true,
                    Some((bi, bd2)) => d2 < bd2 || (d2 == bd2 && i < bi),
                };
                if better {
                    best = Some((i, d2));
                }
            }
        }
        best.map(|(i, d2)| (i as usize, d2.sqrt() as f32))
    }
}
