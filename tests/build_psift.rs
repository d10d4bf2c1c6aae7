//! PSIFT's detector (`porepatch::build::psift`): the paper's parameters, the adaptive pore-ratio
//! search hitting its keypoint band on synthetic faces, and the options it adds to the DoG
//! detector (maxima only, ×2 upsampling, scale-proportional border).

use porepatch::build::detect::{detect_dog, DogOptions, Polarity};
use porepatch::build::image::GrayImage;
use porepatch::build::psift::{
    detect_psift, pore_ratio_threshold, psift_dog_options, KeypointDetector, PsiftOptions,
};
use porepatch::synth::{SynthOptions, SynthScene};

/// The frontal view of a synthetic face (480×640, the generator's default size).
fn face(seed: u64) -> GrayImage {
    let options = SynthOptions {
        subjects: 1,
        seed,
        ..Default::default()
    };
    let scene = SynthScene::new(&options, 0).unwrap();
    let view = scene.render(0).unwrap();
    let data = view.pixels.iter().map(|&p| f32::from(p)).collect();
    GrayImage::new(view.width, view.height, data).unwrap()
}

/// Flat grey with Gaussian blobs of amplitude `amp` (negative = dark) at COLMAP coordinates.
fn blobs(w: u32, h: u32, at: &[(f64, f64)], sigma: f64, amp: f64) -> GrayImage {
    let mut data = Vec::new();
    for row in 0..h {
        for col in 0..w {
            let (px, py) = (col as f64 + 0.5, row as f64 + 0.5);
            let v: f64 = at
                .iter()
                .map(|(x, y)| {
                    let d2 = (px - x).powi(2) + (py - y).powi(2);
                    amp * (-d2 / (2.0 * sigma * sigma)).exp()
                })
                .sum();
            data.push((128.0 + v) as f32);
        }
    }
    GrayImage::new(w, h, data).unwrap()
}

#[test]
fn paper_parameters() {
    let o = psift_dog_options(1.0);
    assert_eq!((o.octaves, o.scales_per_octave), (3, 8));
    assert!((o.sigma0 - 2f32.powf(0.125)).abs() < 1e-7);
    assert_eq!(o.polarity, Polarity::Maxima);
    assert_eq!(
        (o.edge_threshold, o.pre_threshold, o.border_scale),
        (3.0, 0.8, 12.0)
    );
    assert!(o.upsample);
    let k = 2f64.powf(0.125);
    let expected = 2.5 * (k - 1.0) / (k + 1.0);
    assert!((f64::from(pore_ratio_threshold(2.5)) - expected).abs() < 1e-7);
    assert_eq!(PsiftOptions::default().target, 10_000);
}

#[test]
fn pore_ratio_search_hits_the_target_band_on_synthetic_faces() {
    for (seed, target) in [(1, 1000), (2, 2500), (3, 400)] {
        let img = face(seed);
        let opts = PsiftOptions {
            target,
            upsample: true,
        };
        let det = detect_psift(&img, &opts).unwrap();
        let n = det.keypoints.len() as f64;
        assert!(det.in_band, "seed {seed}: {det:?}");
        // The band of the iteration it stopped at: ±10 % before 20 iterations.
        let band = match det.iterations {
            0..=20 => 0.10,
            21..=40 => 0.15,
            _ => 0.20,
        };
        assert!(
            (n - target as f64).abs() <= band * target as f64,
            "seed {seed}: {n} keypoints for a target of {target} after {} iterations",
            det.iterations
        );
        // Exactly the DoG detector at the pore ratio found: one detection, recounted.
        let direct = detect_dog(&img, &psift_dog_options(det.pore_ratio));
        assert_eq!(direct, det.keypoints, "seed {seed}");
        assert_eq!(det.threshold, pore_ratio_threshold(det.pore_ratio));
        // Positions inside the image, beyond the 12σ boundary; scales in input pixels.
        for k in &det.keypoints {
            let b = 12.0 * k.scale;
            let (col, row) = (k.x - 0.5, k.y - 0.5);
            assert!(
                col >= b - 1e-3 && col <= img.width as f32 - 1.0 - b + 1e-3,
                "{k:?}"
            );
            assert!(
                row >= b - 1e-3 && row <= img.height as f32 - 1.0 - b + 1e-3,
                "{k:?}"
            );
            assert!(k.scale > 0.5 && k.scale < 8.0, "{k:?}");
        }
    }
}

#[test]
fn a_larger_target_lowers_the_threshold_and_keeps_every_keypoint() {
    let img = face(4);
    let small = detect_psift(
        &img,
        &PsiftOptions {
            target: 300,
            upsample: true,
        },
    )
    .unwrap();
    let large = detect_psift(
        &img,
        &PsiftOptions {
            target: 1200,
            upsample: true,
        },
    )
    .unwrap();
    assert!(large.threshold < small.threshold);
    for k in &small.keypoints {
        assert!(
            large.keypoints.contains(k),
            "{k:?} lost at the lower threshold"
        );
    }
}

#[test]
fn maxima_only_keeps_dark_pores_and_drops_bright_specks() {
    let dark = [(40.5, 40.5), (90.25, 60.75)];
    let mut img = blobs(140, 110, &dark, 1.5, -40.0);
    let bright = blobs(140, 110, &[(60.5, 85.5)], 1.5, 40.0);
    for (p, q) in img.data.iter_mut().zip(&bright.data) {
        *p += q - 128.0;
    }
    let both = DogOptions {
        border: 8,
        ..Default::default()
    };
    let maxima = DogOptions {
        polarity: Polarity::Maxima,
        ..both.clone()
    };
    let near = |kps: &[porepatch::build::detect::Keypoint], (x, y): (f64, f64)| {
        kps.iter()
            .any(|k| (f64::from(k.x) - x).hypot(f64::from(k.y) - y) < 1.0)
    };
    let all = detect_dog(&img, &both);
    let dark_only = detect_dog(&img, &maxima);
    assert!(near(&all, (60.5, 85.5)) && near(&all, dark[0]) && near(&all, dark[1]));
    assert!(near(&dark_only, dark[0]) && near(&dark_only, dark[1]));
    assert!(!near(&dark_only, (60.5, 85.5)), "{dark_only:?}");
}

#[test]
fn upsampled_detection_reports_input_coordinates_and_scales() {
    let at = [(30.5, 30.5), (71.3, 44.8), (52.7, 70.1)];
    for sigma in [0.9, 1.6] {
        let img = blobs(100, 100, &at, sigma, -50.0);
        let opts = DogOptions {
            upsample: true,
            ..psift_dog_options(0.05)
        };
        let kps = detect_dog(&img, &opts);
        for &(x, y) in &at {
            let k = kps
                .iter()
                .find(|k| (f64::from(k.x) - x).hypot(f64::from(k.y) - y) < 0.3)
                .unwrap_or_else(|| panic!("σ {sigma}: no keypoint near ({x}, {y}): {kps:?}"));
            let s = f64::from(k.scale);
            // The DoG scale is coarse (as for the plain detector: within a factor 2).
            assert!(s > 0.5 * sigma && s < 2.0 * sigma, "σ {sigma}: scale {s}");
        }
    }
}

#[test]
fn scale_border_rejects_keypoints_whose_support_leaves_the_image() {
    // A σ = 2 blob 20 px from the left edge: inside a 4 px border, outside a 12σ = 24 px one.
    let img = blobs(120, 80, &[(20.5, 40.5), (70.5, 40.5)], 2.0, -50.0);
    let plain = DogOptions {
        polarity: Polarity::Maxima,
        ..Default::default()
    };
    let scaled = DogOptions {
        border_scale: 12.0,
        ..plain.clone()
    };
    let near_edge = |kps: &[porepatch::build::detect::Keypoint]| kps.iter().any(|k| k.x < 30.0);
    assert!(near_edge(&detect_dog(&img, &plain)));
    let kept = detect_dog(&img, &scaled);
    assert!(!near_edge(&kept) && !kept.is_empty(), "{kept:?}");
}

#[test]
fn too_few_candidates_return_all_of_them_without_searching() {
    let flat = GrayImage::new(64, 64, vec![100.0; 64 * 64]).unwrap();
    let det = detect_psift(&flat, &PsiftOptions::default()).unwrap();
    assert!(det.keypoints.is_empty() && !det.in_band && det.iterations == 0);
    let few = blobs(120, 120, &[(60.5, 60.5)], 1.5, -40.0);
    let det = detect_psift(&few, &PsiftOptions::default()).unwrap();
    assert!(
        !det.keypoints.is_empty() && det.keypoints.len() <= 3,
        "{det:?}"
    );
    assert_eq!(det.iterations, 0);
}

#[test]
fn bad_options_are_errors_not_empty_lists() {
    let img = face(5);
    let zero = PsiftOptions {
        target: 0,
        upsample: true,
    };
    let err = detect_psift(&img, &zero).unwrap_err().to_string();
    assert!(err.contains("target"), "{err}");
    let bad_dog = KeypointDetector::Dog(DogOptions {
        pre_threshold: 0.0,
        ..Default::default()
    });
    let err = bad_dog.detect(&img).unwrap_err().to_string();
    assert!(err.contains("pre_threshold"), "{err}");
    assert!(DogOptions {
        border_scale: f32::NAN,
        ..Default::default()
    }
    .validate()
    .is_err());
}

#[test]
fn the_builder_can_detect_with_psift_and_records_it() {
    use porepatch::build::pipeline::PipelineOptions;
    use porepatch::build::subjects::read_subjects;
    use porepatch::build::version::{build_version, BuildOptions};
    use porepatch::{Dataset, NoProgress, RefExpect, Store};

    let dir = tempfile::tempdir().unwrap();
    let synth = SynthOptions {
        subjects: 1,
        seed: 6,
        width: 320,
        height: 400,
        dense_points: 3000,
        ..Default::default()
    };
    porepatch::synth::generate_workspace(&dir.path().join("ws"), &synth, &NoProgress).unwrap();
    let specs = read_subjects(&dir.path().join("ws").join("subjects.toml")).unwrap();
    let store = Store::create(dir.path().join("store"), porepatch::Encoding::Raw).unwrap();
    let build = |psift: Option<PsiftOptions>, r: &str| {
        let options = BuildOptions {
            pipeline: PipelineOptions {
                psift,
                ..Default::default()
            },
            pairs: 100,
            ..Default::default()
        };
        build_version(&store, &specs, &options, r, RefExpect::Any, &NoProgress).unwrap();
        Dataset::open(&store, r).unwrap()
    };
    let dog = build(None, "dog");
    let psift = build(
        Some(PsiftOptions {
            target: 800,
            upsample: true,
        }),
        "psift",
    );
    assert!(!psift.is_empty());
    let p = &psift.manifest().provenance;
    assert!(
        p.keypoint_detector.contains("PSIFT"),
        "{}",
        p.keypoint_detector
    );
    assert_eq!(p.builder.options["psift"]["target"], 800);
    // Without psift the options (and so the version ids of earlier builds) are unchanged.
    assert!(!dog
        .manifest()
        .provenance
        .builder
        .options
        .contains_key("psift"));
    assert_ne!(dog.manifest().stats, psift.manifest().stats);
}
