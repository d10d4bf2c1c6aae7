//! `psift`: PSIFT's 512-d descriptor exactly as the PorePatch paper's own code computes it
//! (github.com/verdureB/PorePatch `get_sift/`: `func_process_multiple_patches.m`, `func_dog.m`,
//! `gaussianss_lee.m`, `func_psift_patch.m` and the mex files `imsmooth.c`, `siftdescriptor.c`
//! of Vedaldi's sift++ toolbox). Every step, with the code's quirks, is in SPEC.md §4.7.

use super::{check_buffers, Descriptor};
use crate::error::Result;
use crate::format::{PATCH_BYTES, PATCH_SIZE};

/// Levels per octave (`func_dog`'s `S`).
pub(crate) const LEVELS: i32 = 8;
/// The scale-space level the keypoint (σ = 2) maps to: octave 0, `s = (log2 2 − 0)·8 − 1 = 7`.
const KEYPOINT_LEVEL: i32 = 7;
/// The keypoint, in the code's coordinates: MATLAB's 1-based (31, 31) handed to the C file,
/// which indexes from 0, so pixel (31, 31) counted from 0.
const KEYPOINT: usize = 31;
/// `func_psift_patch`'s `Magnif` (2 × 3.0), spatial and orientation bins.
const MAGNIF: f32 = 6.0;
const SPATIAL_BINS: i32 = 8;
const ORIENT_BINS: i32 = 8;
const DIM: usize = (SPATIAL_BINS * SPATIAL_BINS * ORIENT_BINS) as usize;
const SIDE: usize = PATCH_SIZE;

/// `psift`, 512-d: PSIFT (pore-scale SIFT; D. Li, H. Zhou, K.-M. Lam, "High-resolution face
/// verification using pore-scale facial features", IEEE TIP 2015) as the PorePatch paper's code
/// computes it for a 64×64 patch: a Gaussian scale space of 8 levels per octave from σ₀ = 2^(1/8)
/// (smoothed in double precision, edges replicated), the keypoint (31, 31) at σ = 2, i.e. level
/// 7 of octave 0; SIFT's descriptor there with magnification 6 (cells of 12 px, so the 8×8 grid
/// reaches beyond the patch and the Gaussian window of σ = 4 cells weights it), 8 orientations,
/// orientation 0, trilinear votes of every interior pixel, L2 normalization, clip at 0.2,
/// renormalization. Checked against the paper's code's own output on 600 patches (cosine ≥
/// 0.999 each; in fact equal, `tests/psift_official.rs`). Layout: index = (y_cell·8 +
/// x_cell)·8 + θ_bin, with θ = −atan2(Dy, Dx) for y pointing down, i.e. counter-clockwise from
/// +x as the image is seen (the code's `LOWE_COMPATIBLE`).
///
/// The computation is deterministic and independent of the thread count; a patch without any
/// gradient gives the zero vector.
#[derive(Clone, Debug)]
pub struct PsiftDescriptor {
    /// The scale space's smoothing kernels, from the input to level 7 (9 of them).
    kernels: Vec<Vec<f64>>,
    /// Per interior pixel, row-major over (y, x) in 1..63: where and how much it votes.
    votes: Vec<SpatialVote>,
}

/// The position-only part of a pixel's vote (everything but the gradient).
#[derive(Clone, Copy, Debug)]
struct SpatialVote {
    /// The Gaussian window's weight.
    win: f32,
    /// The lower spatial bins (−4..4, may be −5 or 4 at the edges: then only one side counts).
    bin_x: i32,
    bin_y: i32,
    /// The fractional offsets from those bins' centres.
    r_x: f32,
    r_y: f32,
}

impl PsiftDescriptor {
    /// The `psift` descriptor.
    pub fn new() -> Self {
        PsiftDescriptor {
            kernels: scale_space_kernels(),
            votes: spatial_votes(),
        }
    }

    /// Describes one patch into `out` (512 values).
    fn describe_one(&self, patch: &[u8], out: &mut [f32], smoothing: &mut Smoothing) {
        smooth_to_keypoint_level(patch, &self.kernels, smoothing);
        let level = &smoothing.level;
        out.fill(0.0);
        let interior = SIDE - 2;
        for x in 1..=interior {
            for y in 1..=interior {
                let (modulus, angle) = gradient(level, x, y);
                let vote = &self.votes[(y - 1) * interior + (x - 1)];
                add_vote(out, vote, modulus, angle);
            }
        }
        normalize(out);
        for v in out.iter_mut() {
            if *v > 0.2 {
                *v = 0.2;
            }
        }
        normalize(out);
    }
}

impl Default for PsiftDescriptor {
    fn default() -> Self {
        Self::new()
    }
}

impl Descriptor for PsiftDescriptor {
    fn name(&self) -> &str {
        "psift"
    }

    fn dim(&self) -> usize {
        DIM
    }

    fn describe(&self, patches: &[u8], out: &mut [f32]) -> Result<()> {
        check_buffers("psift", DIM, patches, out)?;
        let mut smoothing = Smoothing::default();
        for (patch, o) in patches
            .chunks_exact(PATCH_BYTES)
            .zip(out.chunks_exact_mut(DIM))
        {
            self.describe_one(patch, o, &mut smoothing);
        }
        Ok(())
    }
}

/// `imsmooth`'s kernel for σ: taps exp(−½ j²/σ²) for |j| ≤ ⌈4σ⌉, divided by their sum; none
/// (a copy) when σ ≤ 0.01.
pub(crate) fn imsmooth_kernel(sigma: f64) -> Vec<f64> {
    if sigma <= 0.01 {
        return Vec::new();
    }
    let w = (4.0 * sigma).ceil() as i64;
    let mut taps: Vec<f64> = (0..=2 * w)
        .map(|j| (-0.5 * ((j - w) * (j - w)) as f64 / (sigma * sigma)).exp())
        .collect();
    let sum: f64 = taps.iter().sum();
    for t in &mut taps {
        *t /= sum;
    }
    taps
}

/// The kernels from the input (nominal blur 0.5) to level −1, then from each level to the next
/// up to level 7.
fn scale_space_kernels() -> Vec<Vec<f64>> {
    level_sigmas(KEYPOINT_LEVEL).map(imsmooth_kernel).collect()
}

/// `gaussianss_lee`'s smoothing σ with `func_dog`'s parameters (S = 8, smin = −1, omin = 0,
/// σ₀ = 1/1.6·1.6·2^(1/8), k = 2^(1/8)): first from the input (nominal blur 0.5) to level −1,
/// then from level s − 1 to level s for s = 0 ..= `last`.
pub(crate) fn level_sigmas(last: i32) -> impl Iterator<Item = f64> {
    let k = 2f64.powf(1.0 / f64::from(LEVELS));
    let sigma0 = sigma0();
    // MATLAB's `^` is `pow`, also for integer exponents.
    let dsigma0 = sigma0 * (1.0 - 1.0 / k.powf(2.0)).sqrt();
    let first = ((sigma0 * k.powf(-1.0)).powf(2.0) - 0.5f64.powf(2.0)).sqrt();
    std::iter::once(first).chain((0..=last).map(move |level| k.powf(f64::from(level)) * dsigma0))
}

/// `func_dog`'s σ₀, written as it is there (`1/1.6*1.6*2^(1/S)`: the level −1 at 1.6 of
/// Lowe's convention, scaled back to 1).
pub(crate) fn sigma0() -> f64 {
    1.0 / 1.6 * 1.6 * 2f64.powf(1.0 / f64::from(LEVELS))
}

/// The patch as the code sees it (u8 / 255 rounded to single precision by `im2single`, then
/// divided by 255 again in `func_dog`), smoothed by each kernel in turn into `s.level`, which
/// is stored column-major (`level[x·64 + y]`) as MATLAB holds it.
fn smooth_to_keypoint_level(patch: &[u8], kernels: &[Vec<f64>], s: &mut Smoothing) {
    s.level.clear();
    s.level.extend((0..SIDE * SIDE).map(|i| {
        let (x, y) = (i / SIDE, i % SIDE);
        f64::from((f64::from(patch[y * SIDE + x]) / 255.0) as f32) / 255.0
    }));
    for kernel in kernels {
        s.imsmooth(SIDE, SIDE, kernel);
    }
}

/// Buffers of [`Smoothing::imsmooth`], kept between calls so that smoothing allocates nothing
/// once they have grown.
#[derive(Default)]
pub(crate) struct Smoothing {
    /// The image, column-major (M rows: `level[x·M + y]`); smoothed in place.
    pub(crate) level: Vec<f64>,
    tmp: Vec<f64>,
    padded: Vec<f64>,
    acc: Vec<f64>,
}

impl Smoothing {
    /// `imsmooth` of the M × N column-major image in `level` by `kernel` (none: unchanged):
    /// along the columns, then the rows.
    pub(crate) fn imsmooth(&mut self, m: usize, n: usize, kernel: &[f64]) {
        if kernel.is_empty() {
            return;
        }
        self.tmp.resize(m * n, 0.0);
        self.pass(m, kernel, true);
        self.pass(n, kernel, false);
    }

    /// One pass of `imsmooth`'s `econvolve`: each line of `len` contiguous values filtered,
    /// `Σ_j kernel[j] · line[clamp(i + j − W)]` with edges replicated and taps summed from the
    /// lowest offset up, written transposed (`level` → `tmp` when `forward`, else back). The
    /// sums of a line are accumulated side by side, tap after tap: each in the code's order,
    /// and vectorizable.
    fn pass(&mut self, len: usize, kernel: &[f64], forward: bool) {
        let (src, dst) = if forward {
            (&self.level, &mut self.tmp)
        } else {
            (&self.tmp, &mut self.level)
        };
        let w = kernel.len() / 2;
        self.padded.resize(len + 2 * w, 0.0);
        self.acc.resize(len, 0.0);
        econvolve(src, dst, len, kernel, &mut self.padded, &mut self.acc);
    }
}

/// The lines of `src` (each `len` values) filtered into the columns of `dst`; `padded` and
/// `acc` are `len + 2W` and `len` long. (A free function: the slices do not alias, so the tap
/// loop vectorizes.)
fn econvolve(
    src: &[f64],
    dst: &mut [f64],
    len: usize,
    kernel: &[f64],
    padded: &mut [f64],
    acc: &mut [f64],
) {
    let w = kernel.len() / 2;
    let lines = src.len() / len;
    for (l, line) in src.chunks_exact(len).enumerate() {
        for (k, p) in padded.iter_mut().enumerate() {
            *p = line[k.saturating_sub(w).min(len - 1)];
        }
        acc.fill(0.0);
        for (j, g) in kernel.iter().enumerate() {
            for (a, v) in acc.iter_mut().zip(&padded[j..j + len]) {
                *a += g * v;
            }
        }
        for (i, a) in acc.iter().enumerate() {
            dst[i * lines + l] = *a;
        }
    }
}

/// Gradient modulus and angle at (x, y) as `siftdescriptor` takes them: central differences in
/// double, rounded to single; `atan2(Dy, Dx)`, 0 where the modulus is 0.
fn gradient(level: &[f64], x: usize, y: usize) -> (f32, f32) {
    let at = |x: usize, y: usize| level[x * SIDE + y];
    let dx = (0.5 * (at(x + 1, y) - at(x - 1, y))) as f32;
    let dy = (0.5 * (at(x, y + 1) - at(x, y - 1))) as f32;
    let modulus = (dx * dx + dy * dy).sqrt();
    let angle = if modulus > 0.0 { dy.atan2(dx) } else { 0.0 };
    (modulus, angle)
}

/// `siftdescriptor`'s `fast_floor`: `(int)(x − (x ≥ 0 ? 0 : 1))`, one below `floor` at negative
/// integers (the votes come out the same: the other bin then gets the whole weight).
fn fast_floor(x: f32) -> i32 {
    (x - if x >= 0.0 { 0.0 } else { 1.0 }) as i32
}

/// Each interior pixel's window weight and spatial bins, as `siftdescriptor` computes them for
/// the keypoint (31, 31) at σ = σ₀·2^(7/8) (single precision), cell width 6σ.
fn spatial_votes() -> Vec<SpatialVote> {
    let sigma0 = sigma0() as f32;
    let sigma = sigma0 * 2f32.powf(KEYPOINT_LEVEL as f32 / LEVELS as f32);
    let cell = MAGNIF * sigma;
    let wsigma = (SPATIAL_BINS / 2) as f32;
    let centre = KEYPOINT as f32;
    let mut votes = Vec::with_capacity((SIDE - 2) * (SIDE - 2));
    for y in 1..SIDE - 1 {
        for x in 1..SIDE - 1 {
            // Orientation 0: the rotation is the identity.
            let nx = (x as f32 - centre) / cell;
            let ny = (y as f32 - centre) / cell;
            let win = (f64::from(-(nx * nx + ny * ny))
                / (2.0 * f64::from(wsigma) * f64::from(wsigma))) as f32;
            let bin_x = fast_floor((f64::from(nx) - 0.5) as f32);
            let bin_y = fast_floor((f64::from(ny) - 0.5) as f32);
            votes.push(SpatialVote {
                win: win.exp(),
                bin_x,
                bin_y,
                r_x: (f64::from(nx) - (f64::from(bin_x) + 0.5)) as f32,
                r_y: (f64::from(ny) - (f64::from(bin_y) + 0.5)) as f32,
            });
        }
    }
    votes
}

/// Adds one pixel's trilinear vote: 2 × 2 spatial bins (those inside the 8 × 8 grid) × 2
/// orientation bins, weight `win · modulus · (1 − |offsets|)`, in the code's order.
fn add_vote(hist: &mut [f32], v: &SpatialVote, modulus: f32, angle: f32) {
    let two_pi = 2.0 * std::f64::consts::PI;
    // `fast_mod(-angle)`: brought into [0, 2π] by adding 2π in double precision.
    let mut theta = -angle;
    while theta < 0.0 {
        theta = (f64::from(theta) + two_pi) as f32;
    }
    while f64::from(theta) > two_pi {
        theta = (f64::from(theta) - two_pi) as f32;
    }
    let nt = (f64::from(ORIENT_BINS as f32 * theta) / two_pi) as f32;
    let bin_t = fast_floor(nt);
    let r_t = nt - bin_t as f32;
    let half = SPATIAL_BINS / 2;
    for dbx in 0..2 {
        for dby in 0..2 {
            let (bx, by) = (v.bin_x + dbx, v.bin_y + dby);
            if !(-half..half).contains(&bx) || !(-half..half).contains(&by) {
                continue;
            }
            for dbt in 0..2 {
                let weight = v.win
                    * modulus
                    * (1.0 - dbx as f32 - v.r_x).abs()
                    * (1.0 - dby as f32 - v.r_y).abs()
                    * (1.0 - dbt as f32 - r_t).abs();
                let t = (bin_t + dbt) % ORIENT_BINS;
                // bx, by ∈ −4..4 and t ∈ 0..8 (checked above; bin_t ≥ 0 as nt ≥ 0), so the
                // index is in 0..512.
                let index = ((by + half) * SPATIAL_BINS + (bx + half)) * ORIENT_BINS + t;
                hist[index as usize] += weight;
            }
        }
    }
}

/// `normalize_histogram`: divides by the L2 norm plus `FLT_EPSILON` (single precision).
fn normalize(hist: &mut [f32]) {
    let norm = hist.iter().fold(0f32, |acc, v| acc + v * v).sqrt();
    for v in hist {
        *v /= norm + f32::EPSILON;
    }
}
