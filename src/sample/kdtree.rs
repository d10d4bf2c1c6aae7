//! A static 3D k-d tree with exact radius and k-nearest queries.
//!
//! The tree is implicit: `build` permutes the points so that every node's median sits in the
//! middle of its range (split on the axis of widest spread, recorded per node), smaller
//! coordinates to the left. Ranges of at most [`LEAF`] points are scanned linearly.
//!
//! Distances are `dist2` (x, y, z order, f64). Pruning compares the squared distance to the
//! splitting plane, which by monotone rounding never exceeds `dist2` of any point beyond the
//! plane, so both queries return exactly what a brute-force scan with `dist2` returns.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Ranges of at most this many points are leaves.
const LEAF: usize = 8;

/// Squared Euclidean distance, summed in x, y, z order.
#[inline]
pub(crate) fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// A hit: squared distance and id, ordered by (distance, id).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Hit {
    pub d2: f64,
    pub id: u32,
}

impl PartialEq for Hit {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}
impl Eq for Hit {}
impl PartialOrd for Hit {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Hit {
    fn cmp(&self, other: &Self) -> Ordering {
        self.d2.total_cmp(&other.d2).then(self.id.cmp(&other.id))
    }
}

/// A k-d tree over (position, id) pairs. Positions must be finite.
#[derive(Clone, Debug)]
pub(crate) struct KdTree {
    pts: Vec<[f64; 3]>,
    ids: Vec<u32>,
    /// Split axis of the node whose median sits at this position (unused for leaf positions).
    axis: Vec<u8>,
}

impl KdTree {
    /// Builds the tree (deterministic: ties in a coordinate are broken by id).
    pub fn build(mut items: Vec<([f64; 3], u32)>) -> Self {
        let mut axis = vec![0u8; items.len()];
        build_range(&mut items, &mut axis);
        let (pts, ids) = items.into_iter().unzip();
        KdTree { pts, ids, axis }
    }

    /// Appends every point with `dist2(q, p) ≤ r2`, except id `skip`, to `out` (unordered).
    pub fn within(&self, q: &[f64; 3], r2: f64, skip: u32, out: &mut Vec<Hit>) {
        self.within_range(0, self.pts.len(), q, r2, skip, out);
    }

    fn within_range(
        &self,
        lo: usize,
        hi: usize,
        q: &[f64; 3],
        r2: f64,
        skip: u32,
        out: &mut Vec<Hit>,
    ) {
        if hi - lo <= LEAF {
            for k in lo..hi {
                let d2 = dist2(q, &self.pts[k]);
                if d2 <= r2 && self.ids[k] != skip {
                    out.push(Hit {
                        d2,
                        id: self.ids[k],
                    });
                }
            }
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let ax = self.axis[mid] as usize;
        let d2 = dist2(q, &self.pts[mid]);
        if d2 <= r2 && self.ids[mid] != skip {
            out.push(Hit {
                d2,
                id: self.ids[mid],
            });
        }
        let diff = q[ax] - self.pts[mid][ax];
        let plane = diff * diff;
        if diff <= 0.0 {
            self.within_range(lo, mid, q, r2, skip, out);
            if plane <= r2 {
                self.within_range(mid + 1, hi, q, r2, skip, out);
            }
        } else {
            self.within_range(mid + 1, hi, q, r2, skip, out);
            if plane <= r2 {
                self.within_range(lo, mid, q, r2, skip, out);
            }
        }
    }

    /// The `k` smallest hits by (dist2, id), except id `skip`, sorted.
    pub fn nearest(&self, q: &[f64; 3], k: usize, skip: u32) -> Vec<Hit> {
        if k == 0 {
            return Vec::new();
        }
        let mut heap = BinaryHeap::with_capacity(k + 1);
        self.nearest_range(0, self.pts.len(), q, k, skip, &mut heap);
        heap.into_sorted_vec()
    }

    fn offer(&self, at: usize, q: &[f64; 3], k: usize, skip: u32, heap: &mut BinaryHeap<Hit>) {
        if self.ids[at] == skip {
            return;
        }
        let hit = Hit {
            d2: dist2(q, &self.pts[at]),
            id: self.ids[at],
        };
        if heap.len() < k {
            heap.push(hit);
        } else if heap.peek().is_some_and(|worst| hit < *worst) {
            heap.pop();
            heap.push(hit);
        }
    }

    fn nearest_range(
        &self,
        lo: usize,
        hi: usize,
        q: &[f64; 3],
        k: usize,
        skip: u32,
        heap: &mut BinaryHeap<Hit>,
    ) {
        if hi - lo <= LEAF {
            for at in lo..hi {
                self.offer(at, q, k, skip, heap);
            }
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let ax = self.axis[mid] as usize;
        self.offer(mid, q, k, skip, heap);
        let diff = q[ax] - self.pts[mid][ax];
        let plane = diff * diff;
        let (near, far) = if diff <= 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.nearest_range(near.0, near.1, q, k, skip, heap);
        // Equal plane distance may still tie with the worst hit and win on id: only prune on >.
        let prune = heap.len() == k && heap.peek().is_some_and(|worst| plane > worst.d2);
        if !prune {
            self.nearest_range(far.0, far.1, q, k, skip, heap);
        }
    }
}

fn build_range(items: &mut [([f64; 3], u32)], axis: &mut [u8]) {
    let n = items.len();
    if n <= LEAF {
        return;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for (p, _) in items.iter() {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let ax = (0..3)
        .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])).then(b.cmp(&a)))
        .unwrap_or(0);
    let mid = n / 2;
    items.select_nth_unstable_by(mid, |x, y| x.0[ax].total_cmp(&y.0[ax]).then(x.1.cmp(&y.1)));
    axis[mid] = ax as u8;
    let (left, rest) = items.split_at_mut(mid);
    let (axis_left, axis_rest) = axis.split_at_mut(mid);
    build_range(left, axis_left);
    build_range(&mut rest[1..], &mut axis_rest[1..]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_tree_matches_scan() {
        let pts: Vec<([f64; 3], u32)> = (0..100u32)
            .map(|i| ([(i % 7) as f64, (i / 7) as f64 * 0.5, (i % 3) as f64], i))
            .collect();
        let tree = KdTree::build(pts.clone());
        let q = [3.0, 2.0, 1.0];
        let mut got = Vec::new();
        tree.within(&q, 2.0, 5, &mut got);
        got.sort();
        let hit = |(p, id): &([f64; 3], u32)| Hit {
            d2: dist2(&q, p),
            id: *id,
        };
        let mut want: Vec<Hit> = pts
            .iter()
            .filter(|(p, id)| *id != 5 && dist2(&q, p) <= 2.0)
            .map(hit)
            .collect();
        want.sort();
        assert_eq!(got, want);
        let mut all: Vec<Hit> = pts.iter().map(hit).collect();
        all.sort();
        assert_eq!(tree.nearest(&q, 10, u32::MAX), all[..10].to_vec());
    }
}
