//! Round spots on the skin (pores, freckles, moles) as explicit lists, bucketed for lookup.
//!
//! Distances are measured with the surface's first fundamental form
//! (`dx² + dy² + (∇h·d)²`), so spots are round *on the skin* even where the height field is
//! steep; a spot's reach in `(x, y)` is never more than its radius on the skin.

use rayon::prelude::*;

use super::noise::{floor_i, hash, mix, unit};

/// A round spot on the skin: darkens the albedo and dents (or raises) the micro-relief.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Spot {
    pub x: f64,
    pub y: f64,
    pub inv_r2: f64,
    /// Log-darkening at the centre.
    pub depth: f64,
    /// Relief at the centre, metres (negative: a pit).
    pub pit: f64,
}

/// Spots bucketed in square cells no smaller than their largest radius, so a 3×3 block of
/// cells holds every spot that can reach a point.
#[derive(Clone, Debug)]
pub(crate) struct Spots {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    start: Vec<u32>,
    spots: Vec<Spot>,
}

impl Spots {
    /// Generates spots cell by cell (in parallel; each cell's spots depend only on its hash).
    /// `make(h, x, y)` draws at most one spot at `(x, y)` from hash `h`; `per_cell` candidates
    /// are tried in every cell.
    pub(crate) fn generate<F>(
        bounds: [f64; 4],
        cell: f64,
        per_cell: u64,
        salt: u64,
        make: F,
    ) -> Spots
    where
        F: Fn(u64, f64, f64) -> Option<Spot> + Sync,
    {
        let (x0, y0) = (bounds[0] - cell, bounds[2] - cell);
        let nx = ((bounds[1] - x0) / cell).ceil() as usize + 2;
        let ny = ((bounds[3] - y0) / cell).ceil() as usize + 2;
        let cells: Vec<Vec<Spot>> = (0..nx * ny)
            .into_par_iter()
            .map(|c| {
                let (ix, iy) = (c % nx, c / nx);
                (0..per_cell)
                    .filter_map(|k| {
                        let h = hash(&[salt, ix as u64, iy as u64, k]);
                        let x = x0 + (ix as f64 + unit(h)) * cell;
                        let y = y0 + (iy as f64 + unit(mix(h))) * cell;
                        make(mix(h ^ 0x5EED), x, y)
                    })
                    .collect()
            })
            .collect();
        let (start, spots) = super::grid::flatten(cells);
        Spots {
            x0,
            y0,
            cell,
            nx,
            ny,
            start,
            spots,
        }
    }

    /// Total log-darkening and relief at `(x, y)` where the height gradient is `(hx, hy)`.
    #[inline]
    pub(crate) fn darkening(&self, x: f64, y: f64, hx: f64, hy: f64) -> (f64, f64) {
        let ix = floor_i((x - self.x0) / self.cell);
        let iy = floor_i((y - self.y0) / self.cell);
        let (mut acc, mut relief) = (0.0, 0.0);
        for cy in (iy - 1).max(0)..=(iy + 1).min(self.ny as i64 - 1) {
            for cx in (ix - 1).max(0)..=(ix + 1).min(self.nx as i64 - 1) {
                let c = cy as usize * self.nx + cx as usize;
                for s in &self.spots[self.start[c] as usize..self.start[c + 1] as usize] {
                    let (dx, dy) = (x - s.x, y - s.y);
                    let g = hx * dx + hy * dy;
                    let q = (dx * dx + dy * dy + g * g) * s.inv_r2;
                    if q < 1.0 {
                        let t = 1.0 - q;
                        acc += s.depth * t * t;
                        relief += s.pit * t * t;
                    }
                }
            }
        }
        (acc, relief)
    }
}
