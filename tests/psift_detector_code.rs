//! The PSIFT detector as the paper's code runs it (`porepatch::build::psift_code`) against that
//! code's own output under Octave (issue 29, item 3): `tests/fixtures/psift-detector` holds one
//! image and the 4353 keypoints `func_detect_pore_no_looser_boundaries` returned for a target of
//! 5000 (how they were made: its README). Every keypoint must be found, in the same order, at
//! the same position and scale (to 1e-9: double precision throughout, sums in the same order).

use porepatch::build::image::GrayImage;
use porepatch::build::psift_code::detect_psift_as_the_code;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/psift-detector");

#[test]
fn the_detector_equals_the_papers_code_on_its_image() {
    let img = GrayImage::load(std::path::Path::new(&format!("{FIXTURE}/image.png"))).unwrap();
    let bytes = std::fs::read(format!("{FIXTURE}/official_frames.f64")).unwrap();
    let want: Vec<[f64; 4]> = bytes
        .chunks_exact(32)
        .map(|k| {
            let v = |i: usize| f64::from_le_bytes(k[8 * i..8 * i + 8].try_into().unwrap());
            [v(0), v(1), v(2), v(3)]
        })
        .collect();
    assert_eq!(want.len(), 4353);
    let got = detect_psift_as_the_code(&img, 5000);
    eprintln!(
        "paper's detector: {} keypoints (code: {}), pore ratio {}, {} iterations",
        got.keypoints.len(),
        want.len(),
        got.pore_ratio,
        got.iterations
    );
    assert_eq!(got.iterations, 20);
    assert_eq!(got.keypoints.len(), want.len());
    let mut worst = 0f64;
    for (i, (g, w)) in got.keypoints.iter().zip(&want).enumerate() {
        let d = (g.x - w[0])
            .abs()
            .max((g.y - w[1]).abs())
            .max((g.sigma - w[2]).abs());
        assert!(d <= 1e-9, "keypoint {i}: ours {g:?}, the code's {w:?}");
        worst = worst.max(d);
    }
    eprintln!("largest difference {worst:e}");
}

#[test]
fn images_too_small_for_a_maximum_give_none() {
    for (w, h) in [(0, 0), (0, 5), (1, 1), (2, 2), (3, 2)] {
        let img = GrayImage::new(w, h, vec![128.0; (w * h) as usize]).unwrap();
        assert!(
            detect_psift_as_the_code(&img, 10).keypoints.is_empty(),
            "{w}×{h}"
        );
    }
}
