//! PSIFT's detector exactly as the PorePatch paper's code runs it
//! (`func_detect_pore_no_looser_boundaries.m` → `func_dog.m`, `gaussianss_lee.m`, `diffss.m`,
//! `func_detect_dogss_pr.m`, and the mex files `imsmooth.c`, `siftlocalmax.c`,
//! `siftrefinemx_lee.c` of its `get_sift/`), in double precision, on the image as given (the
//! paper's data maker upsamples ×2 and masks the face before it). Equal to that code's output
//! under Octave on `tests/fixtures/psift-detector` (same keypoints, same order, to 1e-15).
//!
//! The steps: the image / 255; the scale space of [`crate::describe::PsiftDescriptor`] (3
//! octaves of levels −1..9, each octave after the first started from every other pixel of
//! level 7 of the one before) and its differences; strict maxima over the 26 neighbours with
//! value ≥ 0.8 · pr · t, t = (2^(1/8) − 1)/(2^(1/8) + 1); those whose 12σ support (σ of the
//! integer level) leaves the octave dropped; up to 5 Newton steps of the quadratic fit (a pixel
//! moved when the offset exceeds 0.6); kept when |D| > pr · t, the edge score
//! tr²/det ∈ [0, 16/3), every offset under 1.5 and the point inside the octave. The pore ratio
//! pr starts at 0.02 and is searched as the code does (at most 60 iterations; done within
//! ±10 % of the target, ±15 % from the 20th iteration, ±20 % from the 40th): it can only fall
//! below 0.02, so an image with more keypoints than the target at 0.02 keeps it.
//!
//! The builder's `--target-keypoints` detector is still [`super::psift`] (its own search,
//! single precision); bringing the builder onto this one is the next step of issue 29.

use super::image::GrayImage;
use crate::describe::psift::{imsmooth_kernel, level_sigmas, sigma0, Smoothing, LEVELS as S};

/// Octaves, first and last Gaussian level (`func_dog`).
const OCTAVES: usize = 3;
const SMIN: i32 = -1;
const SMAX: i32 = S + 1;
/// `func_detect_dogss_pr`: edge threshold, and the boundary radius `magnif · σ · NBP / 2`.
const EDGE_R: f64 = 3.0;
const BOUNDARY_MAGNIF: f64 = 3.0;
const BOUNDARY_NBP: f64 = 8.0;
/// `siftrefinemx_lee`'s iterations.
const MAX_REFINE: usize = 5;
/// `func_detect_pore_no_looser_boundaries`'s search: iterations and first pore ratio.
const MAX_ITERATIONS: u32 = 60;
const FIRST_PORE_RATIO: f64 = 0.02;

/// A keypoint as the code's `frames` holds it: 0-based pixel coordinates of the input image and
/// the scale σ in its pixels (orientation 0).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CodeKeypoint {
    /// Column.
    pub x: f64,
    /// Row.
    pub y: f64,
    /// Scale.
    pub sigma: f64,
}

/// What the detector found: the keypoints of the last pore ratio tried, that ratio, and the
/// iterations the search took.
#[derive(Clone, Debug)]
pub struct CodeDetection {
    /// The keypoints, octave by octave, each octave's in the code's scan order.
    pub keypoints: Vec<CodeKeypoint>,
    /// The pore ratio of the last iteration.
    pub pore_ratio: f64,
    /// Iterations of the search (1..=60).
    pub iterations: u32,
}

/// One octave of the DoG scale space, column-major as MATLAB holds it: `at(x, y, s)` at
/// `x·M + y + s·M·N` for DoG level `s + smin`.
struct DogOctave {
    m: usize,
    n: usize,
    levels: usize,
    data: Vec<f64>,
}

impl DogOctave {
    fn at(&self, x: usize, y: usize, s: usize) -> f64 {
        self.data[x * self.m + y + s * self.m * self.n]
    }
}

/// A local maximum refined: everything that does not depend on the pore ratio.
struct Candidate {
    octave: usize,
    /// The DoG value at the integer maximum (`siftlocalmax`'s test).
    peak: f64,
    /// The integer level (`s − 1 + smin`), for the boundary test.
    level: i32,
    x0: f64,
    y0: f64,
    /// The refined point and its interpolated DoG value, when the pr-independent tests pass.
    refined: Option<(f64, f64, f64, f64)>,
}

/// Runs the paper's detector on `img` (intensities 0..=255) for `target` keypoints.
pub fn detect_psift_as_the_code(img: &GrayImage, target: usize) -> CodeDetection {
    let octaves = dog_space(img);
    let threshold = (2f64.powf(1.0 / f64::from(S)) - 1.0) / (2f64.powf(1.0 / f64::from(S)) + 1.0);
    let candidates: Vec<Candidate> = octaves
        .iter()
        .enumerate()
        .flat_map(|(o, dog)| candidates(o, dog))
        .collect();
    let detect = |pr: f64| -> Vec<CodeKeypoint> {
        candidates
            .iter()
            .filter_map(|c| keypoint(c, &octaves, pr, threshold))
            .collect()
    };
    search(target, detect)
}

/// The pore-ratio search of `func_detect_pore_no_looser_boundaries`, as written there.
fn search(target: usize, detect: impl Fn(f64) -> Vec<CodeKeypoint>) -> CodeDetection {
    // [largest pr, its count, smallest pr, its count]
    let mut list = [FIRST_PORE_RATIO, -1.0, 0.00001, 100000.0];
    let target_f = target as f64;
    let mut band = 0.1;
    let mut pr = FIRST_PORE_RATIO;
    let mut pr_old = pr;
    let mut iterations = 0;
    loop {
        iterations += 1;
        let found = detect(pr);
        let count = found.len() as f64;
        let error = (count - target_f) / target_f;
        if iterations >= 20 && band < 0.15 {
            band = 0.15;
        } else if iterations >= 40 && band < 0.2 {
            band = 0.2;
        }
        if error.abs() <= band || iterations >= MAX_ITERATIONS {
            return CodeDetection {
                keypoints: found,
                pore_ratio: pr,
                iterations,
            };
        }
        if count > list[1] && count < list[3] {
            pr_old = pr;
            if count < target_f {
                list[0] = pr;
                list[1] = count;
            } else {
                list[2] = pr;
                list[3] = count;
            }
        }
        pr = if error.abs() < 0.3 {
            (pr_old + 0.005 * error).max(list[2])
        } else {
            (list[0] + list[2]) / 2.0
        };
    }
}

/// `siftlocalmax` over one DoG octave (strict maxima over the 26 neighbours, at any value:
/// the threshold is applied per pore ratio), then `siftrefinemx_lee`'s refinement.
fn candidates(octave: usize, dog: &DogOctave) -> Vec<Candidate> {
    let mut out = Vec::new();
    for s in 1..dog.levels - 1 {
        for x in 1..dog.n - 1 {
            for y in 1..dog.m - 1 {
                let v = dog.at(x, y, s);
                if is_strict_maximum(dog, x, y, s, v) {
                    out.push(Candidate {
                        octave,
                        peak: v,
                        level: s as i32 + SMIN,
                        x0: x as f64,
                        y0: y as f64,
                        refined: refine(dog, x, y, s),
                    });
                }
            }
        }
    }
    out
}

fn is_strict_maximum(dog: &DogOctave, x: usize, y: usize, s: usize, v: f64) -> bool {
    for ds in 0..3 {
        for dx in 0..3 {
            for dy in 0..3 {
                if (dx, dy, ds) != (1, 1, 1) && v <= dog.at(x + dx - 1, y + dy - 1, s + ds - 1) {
                    return false;
                }
            }
        }
    }
    true
}

/// The candidate at pore ratio `pr`: `siftlocalmax`'s `v ≥ 0.8·pr·thresh`, the boundary test of
/// `func_detect_dogss_pr` (on the integer level), `|val| > pr·thresh`; in image coordinates.
fn keypoint(c: &Candidate, octaves: &[DogOctave], pr: f64, thresh: f64) -> Option<CodeKeypoint> {
    if c.peak < 0.8 * pr * thresh {
        return None;
    }
    let dog = &octaves[c.octave];
    let rad =
        BOUNDARY_MAGNIF * sigma0() * 2f64.powf(f64::from(c.level) / f64::from(S)) * BOUNDARY_NBP
            / 2.0;
    let inside = c.x0 - rad >= 1.0
        && c.x0 + rad <= dog.n as f64
        && c.y0 - rad >= 1.0
        && c.y0 + rad <= dog.m as f64;
    let (xn, yn, sn, val) = c.refined?;
    if !inside || val.abs() <= pr * thresh {
        return None;
    }
    let scale = 2f64.powi(c.octave as i32);
    Some(CodeKeypoint {
        x: scale * xn,
        y: scale * yn,
        sigma: scale * sigma0() * 2f64.powf((sn + f64::from(SMIN)) / f64::from(S)),
    })
}

/// `siftrefinemx_lee` for the maximum at (x, y, s) (s counted from the first DoG level): up to
/// 5 Newton steps on the quadratic fit, moving a pixel when the offset exceeds 0.6; then the
/// pr-independent tests (edge score, offsets under 1.5, inside the octave). Returns the refined
/// (x, y, s) and the interpolated DoG value.
fn refine(dog: &DogOctave, x: usize, y: usize, s: usize) -> Option<(f64, f64, f64, f64)> {
    let (m, n, levels) = (dog.m, dog.n, dog.levels);
    if s < 1 || s > levels - 2 {
        return None;
    }
    let (mut x, mut y) = (x, y);
    let (mut dx, mut dy) = (0i32, 0i32);
    let mut b = [0f64; 3];
    let mut d = Derivatives::default();
    for _ in 0..MAX_REFINE {
        // The move decided by the previous step happens here, as in the code: a move decided
        // in the last step is not made.
        x = (x as i32 + dx) as usize;
        y = (y as i32 + dy) as usize;
        d = Derivatives::at(dog, x, y, s);
        b = d.solve();
        dx = i32::from(b[0] > 0.6 && x < n - 2) - i32::from(b[0] < -0.6 && x > 1);
        dy = i32::from(b[1] > 0.6 && y < m - 2) - i32::from(b[1] < -0.6 && y > 1);
        if dx == 0 && dy == 0 {
            break;
        }
    }
    let val = dog.at(x, y, s) + 0.5 * (d.dx * b[0] + d.dy * b[1] + d.ds * b[2]);
    let trace = d.dxx + d.dyy;
    let score = trace * trace / (d.dxx * d.dyy - d.dxy * d.dxy);
    let (xn, yn, sn) = (x as f64 + b[0], y as f64 + b[1], s as f64 + b[2]);
    let ok = (0.0..(EDGE_R + 1.0) * (EDGE_R + 1.0) / EDGE_R).contains(&score)
        && b.iter().all(|v| v.abs() < 1.5)
        && (0.0..=(n - 1) as f64).contains(&xn)
        && (0.0..=(m - 1) as f64).contains(&yn)
        && (0.0..=(levels - 1) as f64).contains(&sn);
    ok.then_some((xn, yn, sn, val))
}

/// Gradient and Hessian of the DoG by central differences (`siftrefinemx_lee`).
#[derive(Default)]
struct Derivatives {
    dx: f64,
    dy: f64,
    ds: f64,
    dxx: f64,
    dyy: f64,
    dss: f64,
    dxy: f64,
    dxs: f64,
    dys: f64,
}

impl Derivatives {
    fn at(dog: &DogOctave, x: usize, y: usize, s: usize) -> Self {
        let at = |dx: isize, dy: isize, ds: isize| {
            dog.at(
                (x as isize + dx) as usize,
                (y as isize + dy) as usize,
                (s as isize + ds) as usize,
            )
        };
        Derivatives {
            dx: 0.5 * (at(1, 0, 0) - at(-1, 0, 0)),
            dy: 0.5 * (at(0, 1, 0) - at(0, -1, 0)),
            ds: 0.5 * (at(0, 0, 1) - at(0, 0, -1)),
            dxx: at(1, 0, 0) + at(-1, 0, 0) - 2.0 * at(0, 0, 0),
            dyy: at(0, 1, 0) + at(0, -1, 0) - 2.0 * at(0, 0, 0),
            dss: at(0, 0, 1) + at(0, 0, -1) - 2.0 * at(0, 0, 0),
            dxy: 0.25 * (at(1, 1, 0) + at(-1, -1, 0) - at(-1, 1, 0) - at(1, -1, 0)),
            dxs: 0.25 * (at(1, 0, 1) + at(-1, 0, -1) - at(-1, 0, 1) - at(1, 0, -1)),
            dys: 0.25 * (at(0, 1, 1) + at(0, -1, -1) - at(0, -1, 1) - at(0, 1, -1)),
        }
    }

    /// The offset `b` solving `H b = −∇` by the code's Gauss elimination with partial pivoting
    /// (zero when a pivot is below 1e-10).
    fn solve(&self) -> [f64; 3] {
        let mut a = [
            [self.dxx, self.dxy, self.dxs],
            [self.dxy, self.dyy, self.dys],
            [self.dxs, self.dys, self.dss],
        ];
        let mut b = [-self.dx, -self.dy, -self.ds];
        for j in 0..3 {
            let (mut maxa, mut maxabsa, mut maxi) = (0.0, 0.0, j);
            for (i, row) in a.iter().enumerate().skip(j) {
                if row[j].abs() > maxabsa {
                    maxa = row[j];
                    maxabsa = row[j].abs();
                    maxi = i;
                }
            }
            if maxabsa < f64::from(1e-10f32) {
                return [0.0; 3];
            }
            a.swap(maxi, j);
            for v in &mut a[j][j..] {
                *v /= maxa;
            }
            b.swap(maxi, j);
            b[j] /= maxa;
            let pivot = a[j];
            for ii in j + 1..3 {
                let f = a[ii][j];
                for (v, p) in a[ii][j..].iter_mut().zip(&pivot[j..]) {
                    *v -= f * p;
                }
                b[ii] -= f * b[j];
            }
        }
        for i in (1..3).rev() {
            let x = b[i];
            for ii in (0..i).rev() {
                b[ii] -= x * a[ii][i];
            }
        }
        b
    }
}

/// `func_dog`'s scale space (`gaussianss_lee`, then `diffss`): the image / 255 in double, level
/// −1 smoothed from the nominal blur 0.5, each level from the previous, each octave after the
/// first started from level 7 of the one before, every other pixel. Only the differences are
/// kept (and level 7, to start the next octave).
fn dog_space(img: &GrayImage) -> Vec<DogOctave> {
    let (mut m, mut n) = (img.height as usize, img.width as usize);
    if m * n == 0 || img.data.len() != m * n {
        // Nothing to smooth (and no maximum: `siftlocalmax` needs 3 × 3 × 3).
        return Vec::new();
    }
    let kernels: Vec<Vec<f64>> = level_sigmas(SMAX).map(imsmooth_kernel).collect();
    let mut s = Smoothing::default();
    // Column-major: index x·M + y.
    s.level = (0..m * n)
        .map(|i| f64::from(img.data[(i % m) * n + i / m]) / 255.0)
        .collect();
    let mut out = Vec::with_capacity(OCTAVES);
    for o in 0..OCTAVES {
        if o == 0 {
            s.imsmooth(m, n, &kernels[0]);
        }
        let levels = (SMAX - SMIN) as usize;
        let mut data = Vec::with_capacity(m * n * levels);
        let mut seed = Vec::new();
        for (level, kernel) in (SMIN + 1..=SMAX).zip(&kernels[1..]) {
            let previous = s.level.clone();
            s.imsmooth(m, n, kernel);
            data.extend(s.level.iter().zip(&previous).map(|(a, b)| a - b));
            if level == 7 {
                seed = s.level.clone();
            }
        }
        out.push(DogOctave { m, n, levels, data });
        // halveSize of level 7: every other row and column from the first.
        let (hm, hn) = (m.div_ceil(2), n.div_ceil(2));
        s.level = (0..hm * hn)
            .map(|i| seed[(i / hm) * 2 * m + (i % hm) * 2])
            .collect();
        (m, n) = (hm, hn);
    }
    out
}
