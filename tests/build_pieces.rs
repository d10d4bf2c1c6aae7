//! Tests of the builder's building blocks: DoG detection, keypoint anchoring grid, patch
//! extraction and PNG loading (`porepatch::build`).

use std::path::Path;

use porepatch::build::anchor::KeypointGrid;
use porepatch::build::detect::{detect_dog, read_keypoints_file, DogOptions, Keypoint};
use porepatch::build::extract::extract_patch;
use porepatch::build::image::GrayImage;
use proptest::prelude::*;

/// SplitMix64: a tiny fixed-seed generator so the tests need no RNG crate.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A blob to render: centre in COLMAP pixel coordinates, Gaussian σ, signed amplitude.
struct Blob {
    x: f64,
    y: f64,
    sigma: f64,
    amp: f64,
}

/// Smooth background (gradient + gentle curvature) plus Gaussian blobs evaluated at pixel
/// centres (COLMAP convention: pixel (col, row) has centre (col + 0.5, row + 0.5)), plus
/// uniform noise of `noise` grey levels peak.
fn render(w: u32, h: u32, blobs: &[Blob], noise: f64, seed: u64) -> GrayImage {
    let mut rng = Rng(seed);
    let mut data = Vec::with_capacity((w * h) as usize);
    for row in 0..h {
        for col in 0..w {
            let (px, py) = (col as f64 + 0.5, row as f64 + 0.5);
            let mut v =
                150.0 + 0.06 * px - 0.04 * py + 10.0 * ((px / 90.0).sin() * (py / 70.0).cos());
            for b in blobs {
                let d2 = (px - b.x).powi(2) + (py - b.y).powi(2);
                if d2 < (8.0 * b.sigma).powi(2) {
                    v += b.amp * (-d2 / (2.0 * b.sigma * b.sigma)).exp();
                }
            }
            v += noise * (2.0 * rng.unit() - 1.0);
            data.push(v.clamp(0.0, 255.0) as f32);
        }
    }
    GrayImage::new(w, h, data).unwrap()
}

/// Blobs on a grid with sub-pixel jitter and σ cycling through 1.0..=2.0.
fn blob_grid(w: u32, h: u32, spacing: f64, amp: f64, seed: u64) -> Vec<Blob> {
    let mut rng = Rng(seed);
    let sigmas = [1.0, 1.25, 1.5, 1.75, 2.0];
    let mut blobs = Vec::new();
    let mut i = 0;
    let mut y = spacing;
    while y < h as f64 - spacing / 2.0 {
        let mut x = spacing;
        while x < w as f64 - spacing / 2.0 {
            blobs.push(Blob {
                x: x + rng.unit() - 0.5,
                y: y + rng.unit() - 0.5,
                sigma: sigmas[i % sigmas.len()],
                amp,
            });
            i += 1;
            x += spacing;
        }
        y += spacing;
    }
    blobs
}

fn dist(k: &Keypoint, b: &Blob) -> f64 {
    ((k.x as f64 - b.x).powi(2) + (k.y as f64 - b.y).powi(2)).sqrt()
}

fn check_blobs_found(blobs: &[Blob], kps: &[Keypoint]) {
    for b in blobs {
        let best = kps
            .iter()
            .min_by(|p, q| dist(p, b).total_cmp(&dist(q, b)))
            .expect("some keypoints");
        let d = dist(best, b);
        assert!(
            d <= 0.5,
            "blob at ({:.2}, {:.2}) σ={} : nearest keypoint ({:.2}, {:.2}) is {d:.3} px away",
            b.x,
            b.y,
            b.sigma,
            best.x,
            best.y
        );
        assert!(
            best.scale > 0.5 * b.sigma as f32 && best.scale < 2.0 * b.sigma as f32,
            "blob σ={} detected at scale {}",
            b.sigma,
            best.scale
        );
    }
    let false_pos = kps
        .iter()
        .filter(|k| blobs.iter().all(|b| dist(k, b) > 3.0 * b.sigma + 1.0))
        .count();
    assert!(
        false_pos * 20 <= blobs.len(),
        "{false_pos} keypoints away from any of {} blobs",
        blobs.len()
    );
}

#[test]
fn detects_dark_blobs_at_subpixel_positions() {
    let (w, h) = (400, 300);
    let blobs = blob_grid(w, h, 25.0, -45.0, 7);
    let img = render(w, h, &blobs, 2.0, 11);
    let kps = detect_dog(&img, &DogOptions::default());
    check_blobs_found(&blobs, &kps);
}

#[test]
fn detects_bright_blobs_too() {
    let (w, h) = (300, 200);
    let blobs = blob_grid(w, h, 25.0, 40.0, 3);
    let img = render(w, h, &blobs, 2.0, 5);
    let kps = detect_dog(&img, &DogOptions::default());
    check_blobs_found(&blobs, &kps);
}

#[test]
fn smooth_gradient_with_mild_noise_gives_few_keypoints() {
    let (w, h) = (400, 300);
    let img = render(w, h, &[], 2.0, 99);
    let kps = detect_dog(&img, &DogOptions::default());
    assert!(kps.len() <= 5, "{} keypoints on a smooth image", kps.len());
}

#[test]
fn detection_is_deterministic_and_sorted() {
    let (w, h) = (257, 193); // odd sizes exercise the decimation edge
    let blobs = blob_grid(w, h, 20.0, -30.0, 21);
    let img = render(w, h, &blobs, 4.0, 22);
    let opts = DogOptions::default();
    let a = detect_dog(&img, &opts);
    let single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| detect_dog(&img, &opts));
    assert_eq!(a, single);
    assert_eq!(a, detect_dog(&img, &opts));
    assert!(!a.is_empty());
    for p in a.windows(2) {
        assert!(p[0].response >= p[1].response);
    }
    for k in &a {
        assert!(k.x >= 4.5 && k.x <= w as f32 - 4.5 && k.y >= 4.5 && k.y <= h as f32 - 4.5);
        assert!(k.response >= opts.contrast_threshold && k.scale > 0.0);
    }
    let top = detect_dog(
        &img,
        &DogOptions {
            max_keypoints: Some(7),
            ..opts.clone()
        },
    );
    assert_eq!(top[..], a[..7]);
}

#[test]
fn detection_never_panics_on_degenerate_input() {
    let opts = DogOptions::default();
    for (w, h) in [(0, 0), (1, 1), (2, 9), (3, 3), (4, 1000), (5, 5), (17, 3)] {
        let img = GrayImage::new(w, h, vec![100.0; (w * h) as usize]).unwrap();
        assert!(detect_dog(&img, &opts).is_empty(), "{w}x{h} constant");
    }
    // Tiny noisy images run through every octave without panicking.
    let mut rng = Rng(1);
    for (w, h) in [(3, 3), (4, 7), (9, 5), (16, 16)] {
        let data = (0..w * h).map(|_| (rng.unit() * 255.0) as f32).collect();
        let _ = detect_dog(&GrayImage::new(w, h, data).unwrap(), &opts);
    }
    let bad = GrayImage {
        width: 50,
        height: 50,
        data: vec![0.0; 10],
    };
    assert!(detect_dog(&bad, &opts).is_empty());
    let mut nan = render(64, 64, &[], 1.0, 3);
    nan.data[64 * 30 + 30] = f32::NAN;
    nan.data[64 * 10 + 12] = f32::INFINITY;
    let _ = detect_dog(&nan, &opts);
    let img = render(64, 64, &blob_grid(64, 64, 20.0, -40.0, 1), 0.0, 1);
    for bad_opts in [
        DogOptions {
            sigma0: f32::NAN,
            ..opts.clone()
        },
        DogOptions {
            sigma0: 0.0,
            ..opts.clone()
        },
        DogOptions {
            scales_per_octave: 0,
            ..opts.clone()
        },
        DogOptions {
            octaves: 0,
            ..opts.clone()
        },
        DogOptions {
            octaves: 1000,
            ..opts.clone()
        },
        DogOptions {
            contrast_threshold: f32::NAN,
            ..opts.clone()
        },
        DogOptions {
            edge_threshold: 0.5,
            ..opts.clone()
        },
        DogOptions {
            max_keypoints: Some(0),
            ..opts.clone()
        },
    ] {
        assert!(detect_dog(&img, &bad_opts).is_empty(), "{bad_opts:?}");
    }
    assert!(DogOptions {
        octaves: 0,
        ..opts.clone()
    }
    .validate()
    .is_err());
    assert!(opts.validate().is_ok());
    // Many octaves on a small image stop when the image runs out.
    let many = DogOptions {
        octaves: 16,
        ..opts
    };
    let _ = detect_dog(&img, &many);
}

/// Not run by default: `cargo test --release --test build_pieces -- --ignored --nocapture`.
#[test]
#[ignore]
fn detection_timing_640x480() {
    let (w, h) = (640, 480);
    let blobs = blob_grid(w, h, 12.0, -35.0, 5);
    let img = render(w, h, &blobs, 2.0, 6);
    let opts = DogOptions::default();
    let _ = detect_dog(&img, &opts); // warm up the thread pool
    let runs = 20;
    let t = std::time::Instant::now();
    let mut n = 0;
    for _ in 0..runs {
        n = detect_dog(&img, &opts).len();
    }
    let per = t.elapsed().as_secs_f64() * 1e3 / runs as f64;
    println!(
        "detect_dog 640x480: {per:.2} ms/run, {n} keypoints, {} blobs",
        blobs.len()
    );
}

#[test]
fn keypoints_file_parses_and_reports_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("kp.txt");
    std::fs::write(
        &path,
        "# x y [scale [response]]\r\n\n10.5 20.25\n  30 40 1.5 # trailing comment\n\t1e2 2e2 2 0.25\r\n",
    )
    .unwrap();
    let kps = read_keypoints_file(&path).unwrap();
    assert_eq!(
        kps,
        vec![
            Keypoint {
                x: 10.5,
                y: 20.25,
                scale: 0.0,
                response: 0.0
            },
            Keypoint {
                x: 30.0,
                y: 40.0,
                scale: 1.5,
                response: 0.0
            },
            Keypoint {
                x: 100.0,
                y: 200.0,
                scale: 2.0,
                response: 0.25
            },
        ]
    );
    for (content, line, needle) in [
        ("1 2\n3\n", "line 2", "found 1 field"),
        ("1 2 3 4 5\n", "line 1", "found 5 field"),
        ("# ok\n1 abc\n", "line 2", "y \"abc\" is not a number"),
        ("1 2\n\nnan 2\n", "line 3", "not finite"),
        ("1 2 -1\n", "line 1", "negative"),
        ("1 2 inf\n", "line 1", "not finite"),
    ] {
        std::fs::write(&path, content).unwrap();
        let msg = read_keypoints_file(&path).unwrap_err().to_string();
        assert!(msg.contains("kp.txt"), "{msg}");
        assert!(msg.contains(line) && msg.contains(needle), "{msg}");
    }
    std::fs::write(&path, b"1 2\n\xff\xfe\n").unwrap();
    let msg = read_keypoints_file(&path).unwrap_err().to_string();
    assert!(msg.contains("line 2") && msg.contains("UTF-8"), "{msg}");
    let missing = dir.path().join("missing.txt");
    let msg = read_keypoints_file(&missing).unwrap_err().to_string();
    assert!(msg.contains("missing.txt"), "{msg}");
    std::fs::write(&path, "").unwrap();
    assert!(read_keypoints_file(&path).unwrap().is_empty());
}

/// Reference for [`KeypointGrid::nearest_within`]: a scan with the documented metric and
/// tie-break.
fn brute_nearest(kps: &[Keypoint], x: f32, y: f32, r: f32) -> Option<(usize, f32)> {
    let mut best: Option<(usize, f64)> = None;
    for (i, k) in kps.iter().enumerate() {
        if !(k.x.is_finite() && k.y.is_finite()) {
            continue;
        }
        let (dx, dy) = (k.x as f64 - x as f64, k.y as f64 - y as f64);
        let d2 = dx * dx + dy * dy;
        if d2 <= r as f64 * r as f64 && best.is_none_or(|(_, b)| d2 < b) {
            best = Some((i, d2));
        }
    }
    best.map(|(i, d2)| (i, d2.sqrt() as f32))
}

fn kp(x: f32, y: f32) -> Keypoint {
    Keypoint {
        x,
        y,
        scale: 1.0,
        response: 0.0,
    }
}

#[test]
fn grid_matches_brute_force_fixed_seed() {
    let mut rng = Rng(42);
    for round in 0..40 {
        let n = 1 + (rng.next_u64() % 400) as usize;
        let extent = 20.0 + rng.unit() * 600.0;
        // Half of the rounds snap to a lattice so that exact distance ties occur.
        let snap = round % 2 == 0;
        let coord = |rng: &mut Rng| {
            let v = (rng.unit() * extent) as f32;
            if snap {
                v.round()
            } else {
                v
            }
        };
        let kps: Vec<Keypoint> = (0..n)
            .map(|_| kp(coord(&mut rng), coord(&mut rng)))
            .collect();
        let cell = [5.0, 0.5, 37.0][round % 3];
        let grid = KeypointGrid::new(&kps, cell);
        assert_eq!(grid.len(), n);
        for _ in 0..300 {
            let x = coord(&mut rng) * 1.2 - 10.0;
            let y = coord(&mut rng) * 1.2 - 10.0;
            let r = [5.0, 0.0, 1.0, 12.5, 100.0][(rng.next_u64() % 5) as usize];
            assert_eq!(
                grid.nearest_within(x, y, r),
                brute_nearest(&kps, x, y, r),
                "round {round} query ({x}, {y}) r={r}"
            );
        }
    }
}

#[test]
fn grid_edge_cases() {
    let empty = KeypointGrid::new(&[], 5.0);
    assert!(empty.is_empty() && empty.nearest_within(0.0, 0.0, 5.0).is_none());

    let kps = vec![
        kp(f32::NAN, 1.0),
        kp(10.0, 10.0),
        kp(13.0, 14.0),
        kp(10.0, 10.0), // duplicate: lower index 1 must win
        kp(f32::INFINITY, 0.0),
    ];
    for cell in [5.0, 0.0, -1.0, f32::NAN, f32::INFINITY, 1e-30] {
        let g = KeypointGrid::new(&kps, cell);
        assert_eq!(g.len(), 3);
        assert_eq!(g.nearest_within(10.0, 10.0, 5.0), Some((1, 0.0)));
        assert_eq!(g.nearest_within(13.0, 10.0, 3.0), Some((1, 3.0)));
        // Exactly on the radius counts; just beyond does not.
        assert_eq!(g.nearest_within(10.0, 5.0, 5.0), Some((1, 5.0)));
        assert_eq!(g.nearest_within(10.0, 5.0, 4.99), None);
        let (i, d) = g.nearest_within(10.0, 15.1, 4.0).unwrap();
        assert!(i == 2 && (d - 1.1f32.hypot(3.0)).abs() < 1e-5, "{i} {d}");
        assert_eq!(g.nearest_within(100.0, 100.0, 5.0), None);
        assert_eq!(
            g.nearest_within(100.0, 100.0, f32::INFINITY).map(|p| p.0),
            Some(2)
        );
        assert_eq!(g.nearest_within(f32::NAN, 10.0, 5.0), None);
        assert_eq!(g.nearest_within(10.0, 10.0, f32::NAN), None);
        assert_eq!(g.nearest_within(10.0, 10.0, -1.0), None);
    }
    // A tiny cell over a huge extent must not allocate a huge grid.
    let far = vec![kp(-3e38, -3e38), kp(3e38, 3e38), kp(0.0, 0.0)];
    let g = KeypointGrid::new(&far, 1e-3);
    assert_eq!(g.nearest_within(1.0, 1.0, 5.0).map(|p| p.0), Some(2));
    assert_eq!(g.nearest_within(3e38, 3e38, 1.0).map(|p| p.0), Some(1));
}

proptest! {
    #[test]
    fn grid_matches_brute_force_prop(
        pts in prop::collection::vec((-50i32..550, -50i32..550, 0u8..4), 0..200),
        queries in prop::collection::vec((-80.0f32..600.0, -80.0f32..600.0, 0.0f32..30.0), 1..50),
        cell in 0.25f32..40.0,
    ) {
        // Mix lattice and quarter-pixel positions so ties and near-ties both occur.
        let kps: Vec<Keypoint> = pts
            .iter()
            .map(|&(x, y, f)| kp(x as f32 + f as f32 * 0.25, y as f32))
            .collect();
        let grid = KeypointGrid::new(&kps, cell);
        for &(x, y, r) in &queries {
            prop_assert_eq!(grid.nearest_within(x, y, r), brute_nearest(&kps, x, y, r));
            let (xs, ys) = (x.round(), y.round());
            prop_assert_eq!(grid.nearest_within(xs, ys, r), brute_nearest(&kps, xs, ys, r));
        }
    }
}

fn linear_image(w: u32, h: u32, a: f64, b: f64, c: f64) -> GrayImage {
    let data = (0..h)
        .flat_map(|row| (0..w).map(move |col| (a * col as f64 + b * row as f64 + c) as f32))
        .collect();
    GrayImage::new(w, h, data).unwrap()
}

#[test]
fn extraction_is_exact_on_linear_images() {
    let (a, b, c) = (0.7, 1.3, 10.0);
    let img = linear_image(100, 90, a, b, c);
    let mut out = [0u8; 4096];
    for &(x, y) in &[
        (50.3, 47.8),
        (32.0, 32.0),
        (68.0, 58.0),
        (41.123, 55.77),
        (33.5, 40.5),
    ] {
        assert!(extract_patch(&img, x, y, &mut out), "({x}, {y})");
        for r in 0..64 {
            for cc in 0..64 {
                // Patch pixel (r, c) samples array (x - 0.5 + c - 31.5, y - 0.5 + r - 31.5).
                let col = x - 0.5 + (cc as f64 - 31.5);
                let row = y - 0.5 + (r as f64 - 31.5);
                let v = a * col + b * row + c;
                let got = out[r * 64 + cc] as f64;
                let tie = (v.fract() - 0.5).abs() < 1e-3;
                assert!(
                    got == v.round() || (tie && (got - v).abs() <= 0.5 + 1e-3),
                    "({x}, {y}) pixel ({r}, {cc}): {got} vs {v}"
                );
            }
        }
    }
    // The patch centre is (x, y): the mean of the four central samples equals the value at
    // array (x - 0.5, y - 0.5), here exactly 100.
    let img = linear_image(100, 100, 1.0, 1.0, 0.0);
    let (x, y) = (50.25, 50.75);
    assert!(extract_patch(&img, x, y, &mut out));
    let centre: f64 = [(31, 31), (31, 32), (32, 31), (32, 32)]
        .iter()
        .map(|&(r, c)| out[r * 64 + c] as f64)
        .sum::<f64>()
        / 4.0;
    assert_eq!(centre, (x - 0.5) + (y - 0.5));
}

#[test]
fn integer_centres_copy_pixels_exactly() {
    let mut rng = Rng(9);
    let (w, h) = (97u32, 83u32);
    let data: Vec<f32> = (0..w * h).map(|_| (rng.next_u64() % 256) as f32).collect();
    let img = GrayImage::new(w, h, data).unwrap();
    let mut out = [0u8; 4096];
    for &(x, y) in &[(32u32, 32u32), (40, 45), (65, 51), (50, 40)] {
        assert!(extract_patch(&img, x as f64, y as f64, &mut out));
        for r in 0..64u32 {
            for c in 0..64u32 {
                let src = img.data[((y - 32 + r) * w + (x - 32 + c)) as usize];
                assert_eq!(
                    out[(r * 64 + c) as usize] as f32,
                    src,
                    "({x}, {y}) at ({r}, {c})"
                );
            }
        }
    }
}

#[test]
fn extraction_bounds_are_exact() {
    let (w, h) = (100u32, 80u32);
    let img = linear_image(w, h, 1.0, 1.0, 0.0);
    let mut out = [0u8; 4096];
    let eps = 1e-9;
    let (xmax, ymax) = (w as f64 - 32.0, h as f64 - 32.0);
    assert!(extract_patch(&img, 32.0, 32.0, &mut out));
    assert!(extract_patch(&img, xmax, ymax, &mut out));
    assert!(extract_patch(&img, 32.0, ymax, &mut out));
    assert!(!extract_patch(&img, 32.0 - eps, 40.0, &mut out));
    assert!(!extract_patch(&img, 40.0, 32.0 - eps, &mut out));
    assert!(!extract_patch(&img, xmax + eps, 40.0, &mut out));
    assert!(!extract_patch(&img, 40.0, ymax + eps, &mut out));
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e300] {
        assert!(!extract_patch(&img, bad, 40.0, &mut out));
        assert!(!extract_patch(&img, 40.0, bad, &mut out));
    }
    // Images smaller than the patch never yield one; exactly 64 px yields one at the centre.
    let small = linear_image(63, 100, 1.0, 0.0, 0.0);
    assert!(!extract_patch(&small, 32.0, 50.0, &mut out));
    let exact = linear_image(64, 64, 1.0, 0.0, 0.0);
    assert!(extract_patch(&exact, 32.0, 32.0, &mut out));
    assert!(!extract_patch(&exact, 32.1, 32.0, &mut out));
    let empty = GrayImage::new(0, 0, vec![]).unwrap();
    assert!(!extract_patch(&empty, 32.0, 32.0, &mut out));
    let bad = GrayImage {
        width: 100,
        height: 100,
        data: vec![0.0; 99],
    };
    assert!(!extract_patch(&bad, 50.0, 50.0, &mut out));
}

#[test]
fn extraction_rounds_and_clamps() {
    let mut img = linear_image(70, 70, 0.0, 0.0, 0.0);
    img.data[0] = -20.0;
    img.data[1] = 400.0;
    img.data[2] = 2.5;
    img.data[3] = 3.49;
    img.data[4] = f32::NAN;
    let mut out = [7u8; 4096];
    assert!(extract_patch(&img, 32.0, 32.0, &mut out));
    assert_eq!(&out[..5], &[0, 255, 3, 3, 0]);
}

#[test]
fn bilinear_sampling_in_array_coordinates() {
    let img = linear_image(5, 4, 2.0, 10.0, 1.0);
    assert_eq!(img.sample_bilinear(0.0, 0.0), Some(1.0));
    assert_eq!(img.sample_bilinear(4.0, 3.0), Some(1.0 + 8.0 + 30.0));
    assert!((img.sample_bilinear(1.5, 2.25).unwrap() - (1.0 + 3.0 + 22.5)).abs() < 1e-5);
    assert_eq!(img.sample_bilinear(4.0001, 1.0), None);
    assert_eq!(img.sample_bilinear(-0.0001, 1.0), None);
    assert_eq!(img.sample_bilinear(f32::NAN, 1.0), None);
    assert_eq!(img.sample_bilinear(1.0, f32::INFINITY), None);
    let one = GrayImage::new(1, 1, vec![42.0]).unwrap();
    assert_eq!(one.sample_bilinear(0.0, 0.0), Some(42.0));
    assert_eq!(one.sample_bilinear(0.5, 0.0), None);
    let empty = GrayImage::new(0, 3, vec![]).unwrap();
    assert_eq!(empty.sample_bilinear(0.0, 0.0), None);
    assert!(GrayImage::new(2, 2, vec![0.0; 3]).is_err());
    let bad = GrayImage {
        width: 3,
        height: 3,
        data: vec![1.0; 4],
    };
    assert_eq!(bad.sample_bilinear(1.0, 1.0), None);
}

fn write_png(
    path: &Path,
    w: u32,
    h: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) {
    let file = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(color);
    enc.set_depth(depth);
    let mut writer = enc.write_header().unwrap();
    writer.write_image_data(data).unwrap();
}

#[test]
fn load_png_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (7u32, 5u32);
    let n = (w * h) as usize;

    let gray: Vec<u8> = (0..n).map(|i| (i * 7 % 256) as u8).collect();
    let p = dir.path().join("gray8.png");
    write_png(
        &p,
        w,
        h,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &gray,
    );
    let img = GrayImage::load_png(&p).unwrap();
    assert_eq!((img.width, img.height), (w, h));
    assert_eq!(img.data, gray.iter().map(|&v| v as f32).collect::<Vec<_>>());

    let rgb: Vec<u8> = (0..n * 3).map(|i| (i * 31 % 256) as u8).collect();
    let luma: Vec<f32> = rgb
        .chunks(3)
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .collect();
    let p = dir.path().join("rgb8.png");
    write_png(&p, w, h, png::ColorType::Rgb, png::BitDepth::Eight, &rgb);
    let img = GrayImage::load_png(&p).unwrap();
    assert_eq!((img.width, img.height), (w, h));
    for (a, b) in img.data.iter().zip(&luma) {
        assert!((a - b).abs() < 1e-3, "{a} vs {b}");
    }

    // RGBA: alpha ignored.
    let rgba: Vec<u8> = rgb
        .chunks(3)
        .enumerate()
        .flat_map(|(i, p)| [p[0], p[1], p[2], (i * 13 % 256) as u8])
        .collect();
    let p = dir.path().join("rgba8.png");
    write_png(&p, w, h, png::ColorType::Rgba, png::BitDepth::Eight, &rgba);
    let img = GrayImage::load_png(&p).unwrap();
    for (a, b) in img.data.iter().zip(&luma) {
        assert!((a - b).abs() < 1e-3, "{a} vs {b}");
    }

    // 16-bit gray keeps precision: v / 257.
    let g16: Vec<u16> = (0..n).map(|i| (i as u16) * 1000 + 3).collect();
    let bytes: Vec<u8> = g16.iter().flat_map(|v| v.to_be_bytes()).collect();
    let p = dir.path().join("gray16.png");
    write_png(
        &p,
        w,
        h,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &bytes,
    );
    let img = GrayImage::load_png(&p).unwrap();
    for (a, &v) in img.data.iter().zip(&g16) {
        assert!((a - v as f32 / 257.0).abs() < 1e-3);
    }

    // Gray+alpha and sub-byte gray are expanded.
    let ga: Vec<u8> = gray.iter().flat_map(|&v| [v, 255 - v]).collect();
    let p = dir.path().join("ga8.png");
    write_png(
        &p,
        w,
        h,
        png::ColorType::GrayscaleAlpha,
        png::BitDepth::Eight,
        &ga,
    );
    assert_eq!(
        GrayImage::load_png(&p).unwrap().data,
        gray.iter().map(|&v| v as f32).collect::<Vec<_>>()
    );
    // 1-bit gray, 8 px wide: one byte per row, MSB first.
    let p = dir.path().join("gray1.png");
    write_png(
        &p,
        8,
        2,
        png::ColorType::Grayscale,
        png::BitDepth::One,
        &[0b1010_0000, 0xFF],
    );
    let img = GrayImage::load_png(&p).unwrap();
    assert_eq!(&img.data[..4], &[255.0, 0.0, 255.0, 0.0]);
    assert!(img.data[8..].iter().all(|&v| v == 255.0));

    // Palette image.
    let p = dir.path().join("pal.png");
    {
        let file = std::fs::File::create(&p).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), 2, 1);
        enc.set_color(png::ColorType::Indexed);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_palette(vec![255, 0, 0, 0, 0, 255]);
        let mut wr = enc.write_header().unwrap();
        wr.write_image_data(&[1, 0]).unwrap();
    }
    let img = GrayImage::load_png(&p).unwrap();
    assert!(
        (img.data[0] - 0.114 * 255.0).abs() < 1e-3 && (img.data[1] - 0.299 * 255.0).abs() < 1e-3
    );
}

#[test]
fn load_png_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.png");
    let msg = GrayImage::load_png(&missing).unwrap_err().to_string();
    assert!(msg.contains("nope.png"), "{msg}");

    let junk = dir.path().join("junk.png");
    std::fs::write(&junk, b"definitely not a png").unwrap();
    let msg = GrayImage::load_png(&junk).unwrap_err().to_string();
    assert!(msg.contains("junk.png"), "{msg}");

    // A valid header followed by truncated image data.
    let good = dir.path().join("good.png");
    let data: Vec<u8> = (0..64 * 64).map(|i| (i % 251) as u8).collect();
    write_png(
        &good,
        64,
        64,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &data,
    );
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.path().join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let msg = GrayImage::load_png(&cut).unwrap_err().to_string();
    assert!(msg.contains("cut.png"), "{msg}");
}

/// CRC-32 (ISO-HDLC, as PNG uses), bitwise.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn a_png_header_claiming_a_huge_image_is_refused_before_decoding() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.png");
    let data = vec![7u8; 16 * 16];
    write_png(
        &good,
        16,
        16,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &data,
    );
    let mut bytes = std::fs::read(&good).unwrap();
    // IHDR: 8-byte signature, length, "IHDR", width, height, ..., CRC over type + data.
    bytes[16..20].copy_from_slice(&60_000u32.to_be_bytes());
    bytes[20..24].copy_from_slice(&60_000u32.to_be_bytes());
    let crc = crc32(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    let huge = dir.path().join("huge.png");
    std::fs::write(&huge, &bytes).unwrap();
    let msg = GrayImage::load(&huge).unwrap_err().to_string();
    assert!(
        msg.contains("huge.png") && msg.contains("60000x60000"),
        "{msg}"
    );
}

#[test]
fn load_reads_jpeg_gray_and_rgb_by_magic_bytes() {
    use jpeg_encoder::{ColorType, Encoder};
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (48u16, 40u16);
    let gray: Vec<u8> = (0..w as usize * h as usize)
        .map(|i| ((i % 48) * 4 + (i / 48) * 2) as u8)
        .collect();
    // A JPEG under a .png name: COLMAP image names say nothing reliable about the encoding.
    let gray_path = dir.path().join("gray.png");
    Encoder::new_file(&gray_path, 100)
        .unwrap()
        .encode(&gray, w, h, ColorType::Luma)
        .unwrap();
    let img = GrayImage::load(&gray_path).unwrap();
    assert_eq!((img.width, img.height), (48, 40));
    let worst = img
        .data
        .iter()
        .zip(&gray)
        .map(|(a, &b)| (a - f32::from(b)).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 4.0, "gray JPEG off by {worst}");

    let rgb: Vec<u8> = gray.iter().flat_map(|&v| [v, v / 2, 255 - v]).collect();
    let rgb_path = dir.path().join("rgb.jpg");
    Encoder::new_file(&rgb_path, 100)
        .unwrap()
        .encode(&rgb, w, h, ColorType::Rgb)
        .unwrap();
    let img = GrayImage::load(&rgb_path).unwrap();
    let want: Vec<f32> = rgb
        .chunks(3)
        .map(|p| 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
        .collect();
    let worst = img
        .data
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 6.0, "RGB JPEG luminance off by {worst}");

    // PNGs still load through the same entry point; junk names the file.
    let junk = dir.path().join("junk.jpg");
    std::fs::write(&junk, [0xFF, 0xD8, 0xFF, 0x00, 0x01]).unwrap();
    let err = GrayImage::load(&junk).unwrap_err().to_string();
    assert!(err.contains("junk.jpg"), "{err}");
    std::fs::write(&junk, [1u8]).unwrap();
    assert!(GrayImage::load(&junk).is_err());
}
