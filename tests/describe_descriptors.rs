//! Built-in descriptors (`raw`, `sift`, `rootsift`, `psift`): definitions checked on
//! constructed patches, and discrimination checked on a real built demo version.

use std::path::PathBuf;
use std::sync::OnceLock;

use porepatch::build::subjects::read_subjects;
use porepatch::build::version::{build_version, BuildOptions};
use porepatch::describe::{
    describe_indices, open, Descriptor, ModelOptions, PsiftDescriptor, RawDescriptor, SiftConfig,
    SiftDescriptor,
};
use porepatch::format::PATCH_BYTES;
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{Dataset, Error, NoProgress, RefExpect, Store};

/// A deterministic pseudo-random stream (SplitMix64), independent of the library's.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// A smooth random texture with values in `0..=max` (sum of a few random blobs plus noise).
fn texture(seed: u64, max: u8) -> Vec<u8> {
    let mut rng = Rng(seed);
    let blobs: Vec<(f64, f64, f64, f64)> = (0..12)
        .map(|_| {
            let v = |r: &mut Rng| (r.next() % 10_000) as f64 / 10_000.0;
            (
                v(&mut rng) * 64.0,
                v(&mut rng) * 64.0,
                2.0 + 6.0 * v(&mut rng),
                v(&mut rng) - 0.5,
            )
        })
        .collect();
    let mut field: Vec<f64> = (0..PATCH_BYTES)
        .map(|i| {
            let (x, y) = ((i % 64) as f64, (i / 64) as f64);
            let noise = (rng.next() % 1000) as f64 / 1000.0 * 0.1;
            blobs
                .iter()
                .map(|&(bx, by, s, a)| {
                    a * (-((x - bx).powi(2) + (y - by).powi(2)) / (2.0 * s * s)).exp()
                })
                .sum::<f64>()
                + noise
        })
        .collect();
    let (lo, hi) = field
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), &v| (l.min(v), h.max(v)));
    field.iter_mut().for_each(|v| *v = (*v - lo) / (hi - lo));
    field
        .iter()
        .map(|v| (v * f64::from(max)).round() as u8)
        .collect()
}

fn builtins() -> Vec<Box<dyn Descriptor>> {
    ["raw", "sift", "rootsift", "psift", "psift-m3"]
        .iter()
        .map(|s| open(s, &ModelOptions::default()).unwrap())
        .collect()
}

fn describe(d: &dyn Descriptor, patches: &[u8]) -> Vec<f32> {
    let mut out = vec![f32::NAN; patches.len() / PATCH_BYTES * d.dim()];
    d.describe(patches, &mut out).unwrap();
    out
}

fn norm(v: &[f32]) -> f64 {
    v.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>().sqrt()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn patch(v: &[u8]) -> &[u8; PATCH_BYTES] {
    v.try_into().unwrap()
}

#[test]
fn dimensions_names_and_unit_norms() {
    let expected = [
        ("raw", 1024),
        ("sift", 128),
        ("rootsift", 128),
        ("psift", 512),
        ("psift-m3", 512),
    ];
    let patches: Vec<u8> = (0..5).flat_map(|s| texture(s, 255)).collect();
    for (d, (name, dim)) in builtins().iter().zip(expected) {
        assert_eq!((d.name(), d.dim()), (name, dim));
        let out = describe(d.as_ref(), &patches);
        for row in out.chunks(dim) {
            assert!(row.iter().all(|x| x.is_finite()));
            assert!((norm(row) - 1.0).abs() < 1e-5, "{name}: norm {}", norm(row));
        }
        if name != "raw" {
            assert!(out.iter().all(|&x| x >= 0.0), "{name} has negative entries");
        }
    }
    assert_eq!(PsiftDescriptor::new().dim(), 512);
    // psift-m3 keeps SIFT's magnification 3 over 8 px cells: σ_k = 8/3 px.
    let pre = |c: &SiftConfig| c.smoothing_sigma;
    assert!((pre(&SiftConfig::psift_m3()) - ((8.0f32 / 3.0).powi(2) - 0.25).sqrt()).abs() < 1e-6);
    assert_eq!(SiftConfig::psift_m3().clip, Some(0.1));
    assert_eq!(SiftConfig::psift_m3().dim(), 512);
    assert_eq!(SiftDescriptor::psift_m3().name(), "psift-m3");
    assert_eq!(RawDescriptor::new().dim(), 1024);
}

#[test]
fn constant_patches_describe_to_zero_without_nan() {
    let patches: Vec<u8> = [0u8, 77, 255]
        .iter()
        .flat_map(|&v| vec![v; PATCH_BYTES])
        .collect();
    for d in builtins() {
        let out = describe(d.as_ref(), &patches);
        assert!(
            out.iter().all(|&x| x == 0.0),
            "{}: {:?}",
            d.name(),
            &out[..8]
        );
    }
}

#[test]
fn affine_brightness_changes_do_not_change_descriptors() {
    // p ∈ [0, 100] and 2p + 20 ∈ [20, 220]: exact in u8, gradients scale by exactly 2.
    for seed in 0..4 {
        let p = texture(100 + seed, 100);
        let q: Vec<u8> = p.iter().map(|&v| 2 * v + 20).collect();
        for d in builtins() {
            let (a, b) = (describe(d.as_ref(), &p), describe(d.as_ref(), &q));
            assert!(
                max_abs_diff(&a, &b) < 1e-5,
                "{}: {}",
                d.name(),
                max_abs_diff(&a, &b)
            );
        }
        // Before normalization the histogram scales by exactly the contrast factor.
        let sift = SiftDescriptor::sift();
        let (mut hp, mut hq) = (vec![0f32; 128], vec![0f32; 128]);
        sift.histogram(patch(&p), &mut hp).unwrap();
        sift.histogram(patch(&q), &mut hq).unwrap();
        let scale = hp.iter().sum::<f32>();
        for (x, y) in hp.iter().zip(&hq) {
            assert!((2.0 * x - y).abs() <= 1e-5 * scale, "{x} vs {y}");
        }
    }
}

/// Mass of the histogram per orientation bin (summed over cells).
fn orientation_mass(h: &[f32], orientations: usize) -> Vec<f64> {
    let mut mass = vec![0f64; orientations];
    for (i, &v) in h.iter().enumerate() {
        mass[i % orientations] += f64::from(v);
    }
    mass
}

#[test]
fn step_edges_vote_for_the_gradient_orientation() {
    let step = |f: &dyn Fn(usize, usize) -> bool| -> Vec<u8> {
        (0..PATCH_BYTES)
            .map(|i| if f(i % 64, i / 64) { 200 } else { 50 })
            .collect()
    };
    // Bins are 45° apart, bin 0 at +x; y points down.
    let cases: [(Vec<u8>, usize); 4] = [
        (step(&|x, _| x >= 30), 0), // brighter to the right: gradient +x
        (step(&|x, _| x < 30), 4),  // brighter to the left: gradient −x
        (step(&|_, y| y >= 30), 2), // brighter below: gradient +y (down)
        (step(&|_, y| y < 30), 6),
    ];
    let sift = SiftDescriptor::sift();
    let psift = PsiftDescriptor::new();
    for (p, bin) in &cases {
        let mut h128 = vec![0f32; 128];
        sift.histogram(patch(p), &mut h128).unwrap();
        // psift counts θ = −atan2(Dy, Dx) as the paper's code does (`LOWE_COMPATIBLE`): the
        // y-axis cases swap bins (+y is bin 6, −y bin 2).
        let mut h512 = vec![0f32; 512];
        psift.describe(p, &mut h512).unwrap();
        let psift_bin = (8 - bin) % 8;
        for (h, bin) in [(h128, *bin), (h512, psift_bin)] {
            let mass = orientation_mass(&h, 8);
            let total: f64 = mass.iter().sum();
            assert!(total > 0.0);
            assert!(
                mass[bin] / total > 0.999,
                "dim {}, bin {bin}: {mass:?}",
                h.len()
            );
        }
    }
    // Without pre-smoothing only x = 29 and 30 have a gradient (cell coordinates 1.34 and
    // 1.41): the second cell column gets most of the mass, the third the rest, and the
    // outer columns nothing.
    let unsmoothed = SiftDescriptor::with_config(
        "sift-unsmoothed",
        SiftConfig {
            smoothing_sigma: 0.0,
            ..SiftConfig::sift()
        },
    )
    .unwrap();
    let mut h = vec![0f32; 128];
    unsmoothed.histogram(patch(&cases[0].0), &mut h).unwrap();
    let column = |cx: usize| (0..4).map(|cy| h[(cy * 4 + cx) * 8]).sum::<f32>();
    assert!(column(1) > column(2) && column(2) > 0.0, "{h:?}");
    assert!(column(0) == 0.0 && column(3) == 0.0, "{h:?}");
    // Rows are identical, so the four cell rows get Gaussian-weighted, symmetric shares.
    let cell = |cy: usize| h[(cy * 4 + 1) * 8];
    assert!((cell(0) - cell(3)).abs() <= 1e-4 * cell(0) && cell(1) > cell(0));
}

/// L2 normalization, as the definition says.
fn l2(v: &[f32]) -> Vec<f32> {
    let n = norm(v);
    v.iter().map(|&x| (f64::from(x) / n) as f32).collect()
}

#[test]
fn clipping_matches_its_definition() {
    let unclipped = SiftDescriptor::with_config(
        "sift-noclip",
        SiftConfig {
            clip: None,
            ..SiftConfig::sift()
        },
    )
    .unwrap();
    let sift = SiftDescriptor::sift();
    let edge: Vec<u8> = (0..PATCH_BYTES)
        .map(|i| if i % 64 >= 30 { 200 } else { 50 })
        .collect();
    for p in [edge, texture(7, 255), texture(8, 255)] {
        let n = describe(&unclipped, &p);
        let s = describe(&sift, &p);
        let clipped: Vec<f32> = n.iter().map(|&x| x.min(0.2)).collect();
        let expected = l2(&clipped);
        assert!(max_abs_diff(&s, &expected) < 1e-6);
        // After renormalization no entry exceeds 0.2 / ‖clipped‖, and every entry that was
        // clipped ends at that maximum: the ordering of the others is untouched.
        let bound = 0.2 / norm(&clipped) as f32;
        let over = n.iter().filter(|&&x| x > 0.2).count();
        let at_max = s.iter().filter(|&&x| (x - bound).abs() < 1e-6).count();
        assert!(s.iter().all(|&x| x <= bound + 1e-6));
        assert_eq!(at_max, over);
    }
    // The step edge concentrates its mass: clipping really happened there.
    let edge: Vec<u8> = (0..PATCH_BYTES)
        .map(|i| if i % 64 >= 30 { 200 } else { 50 })
        .collect();
    assert!(describe(&unclipped, &edge).iter().any(|&x| x > 0.2));
    assert!(SiftDescriptor::with_config(
        "bad",
        SiftConfig {
            clip: Some(0.0),
            ..SiftConfig::sift()
        }
    )
    .is_err());
    assert!(SiftDescriptor::with_config(
        "bad",
        SiftConfig {
            cells: 3,
            ..SiftConfig::sift()
        }
    )
    .is_err());
}

#[test]
fn rootsift_is_the_square_root_of_l1_normalized_sift() {
    let patches: Vec<u8> = (20..24).flat_map(|s| texture(s, 255)).collect();
    let sift = describe(&SiftDescriptor::sift(), &patches);
    let root = describe(&SiftDescriptor::rootsift(), &patches);
    for (s, r) in sift.chunks(128).zip(root.chunks(128)) {
        let l1: f32 = s.iter().sum();
        let expected: Vec<f32> = s.iter().map(|&x| (x / l1).sqrt()).collect();
        assert!(max_abs_diff(r, &expected) < 1e-6);
    }
}

#[test]
fn bad_buffers_and_specs_are_typed_errors() {
    for d in builtins() {
        let mut out = vec![0f32; d.dim()];
        assert!(matches!(
            d.describe(&[0u8; 100], &mut out),
            Err(Error::InvalidInput { .. })
        ));
        let mut short = vec![0f32; d.dim() - 1];
        assert!(matches!(
            d.describe(&[0u8; PATCH_BYTES], &mut short),
            Err(Error::InvalidInput { .. })
        ));
        // Zero patches into an empty buffer is fine.
        d.describe(&[], &mut []).unwrap();
    }
    let err = open("nope", &ModelOptions::default()).err().unwrap();
    assert!(matches!(err, Error::InvalidInput { .. }), "{err}");
    #[cfg(not(feature = "tch"))]
    {
        let err = open("models/x.pt", &ModelOptions::default()).err().unwrap();
        let msg = err.to_string();
        assert!(matches!(err, Error::InvalidInput { .. }));
        assert!(
            msg.contains("models/x.pt") && msg.contains("--features tch"),
            "{msg}"
        );
    }
}

/// A demo version built once per test binary: 2 synthetic subjects through the real builder.
fn demo() -> &'static (tempfile::TempDir, PathBuf) {
    static DEMO: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    DEMO.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let ws = dir.path().join("ws");
        let synth = SynthOptions {
            subjects: 2,
            seed: 23,
            width: 320,
            height: 400,
            dense_points: 3000,
            test_every: 2,
            ..Default::default()
        };
        generate_workspace(&ws, &synth, &NoProgress).unwrap();
        let store_dir = dir.path().join("store");
        let store = Store::create(&store_dir, porepatch::Encoding::Raw).unwrap();
        let specs = read_subjects(&ws.join("subjects.toml")).unwrap();
        let options = BuildOptions {
            pairs: 4000,
            pair_seed: 3,
            created: Some("2026-01-02T03:04:05Z".into()),
            ..Default::default()
        };
        build_version(
            &store,
            &specs,
            &options,
            "main",
            RefExpect::Any,
            &NoProgress,
        )
        .unwrap();
        (dir, store_dir)
    })
}

fn open_demo() -> Dataset {
    let store = Store::open(&demo().1).unwrap();
    Dataset::open(&store, "main").unwrap()
}

#[test]
fn describe_indices_is_deterministic_across_thread_counts() {
    let ds = open_demo();
    let n = ds.len() as u32;
    // Any order, with repeats, not a multiple of the batch size.
    let indices: Vec<u32> = (0..700u32).map(|k| (k * 7919 + 13) % n).collect();
    for d in [
        open("sift", &ModelOptions::default()).unwrap(),
        Box::new(PsiftDescriptor::new()),
    ] {
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| describe_indices(&ds, d.as_ref(), &indices, &NoProgress).unwrap())
        };
        let one = run(1);
        assert_eq!(one.len(), indices.len() * d.dim());
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
        // Row k describes indices[k].
        for k in [0usize, 1, 255, 256, 699] {
            let expected = describe(d.as_ref(), ds.patch(indices[k] as usize).unwrap());
            assert_eq!(&one[k * d.dim()..(k + 1) * d.dim()], &expected[..]);
        }
    }
    let raw = RawDescriptor::new();
    assert!(describe_indices(&ds, &raw, &[], &NoProgress)
        .unwrap()
        .is_empty());
    assert!(matches!(
        describe_indices(&ds, &raw, &[0, n], &NoProgress),
        Err(Error::IndexOutOfRange { .. })
    ));
}

/// FPR at 95 % recall as SPEC.md defines it: d* = the ceil(0.95·P)-th smallest positive
/// distance, FPR = share of negatives with d ≤ d*.
fn fpr95(pos: &[f32], neg: &[f32]) -> f64 {
    let mut p = pos.to_vec();
    p.sort_by(f32::total_cmp);
    let k = (0.95 * p.len() as f64).ceil() as usize;
    let threshold = p[k - 1];
    neg.iter().filter(|&&d| d <= threshold).count() as f64 / neg.len() as f64
}

#[test]
fn descriptors_separate_matching_from_non_matching_pairs_on_a_demo_version() {
    let ds = open_demo();
    let pairs = ds.pairs().unwrap();
    let indices: Vec<u32> = pairs.iter().flat_map(|p| [p.patch_a, p.patch_b]).collect();
    let mut fprs = Vec::new();
    for d in builtins() {
        let desc = describe_indices(&ds, d.as_ref(), &indices, &NoProgress).unwrap();
        let dim = d.dim();
        let (mut pos, mut neg) = (Vec::new(), Vec::new());
        for (k, p) in pairs.iter().enumerate() {
            let a = &desc[2 * k * dim..(2 * k + 1) * dim];
            let b = &desc[(2 * k + 1) * dim..(2 * k + 2) * dim];
            let dist = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
                .sqrt();
            if p.is_match {
                pos.push(dist)
            } else {
                neg.push(dist)
            }
        }
        assert!(pos.len() > 100 && neg.len() > 100);
        let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
        let fpr = fpr95(&pos, &neg);
        eprintln!(
            "{:>8}: mean d+ {:.3}, mean d- {:.3}, FPR95 {:.2} %",
            d.name(),
            mean(&pos),
            mean(&neg),
            100.0 * fpr
        );
        assert!(mean(&pos) < mean(&neg), "{}", d.name());
        fprs.push((d.name().to_string(), fpr));
    }
    let fpr = |name: &str| fprs.iter().find(|(n, _)| n == name).unwrap().1;
    assert!(fpr("sift") < fpr("raw"), "{fprs:?}");
    assert!(fpr("psift-m3") < fpr("raw"), "{fprs:?}");
    // The paper's PSIFT (its code's scale space, σ = 2 and 12 px cells, 47.9 % here) ranks
    // matches far better than chance (95 %); on this synthetic skin the magnification-3
    // variant, smoothed to σ ≈ 2.6 px, beats it.
    assert!(
        fpr("psift") < 0.6 && fpr("psift-m3") < fpr("psift"),
        "{fprs:?}"
    );
}
