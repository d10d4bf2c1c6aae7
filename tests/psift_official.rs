//! `psift` against the PorePatch paper's own code (issue 29): the descriptors that
//! `func_process_multiple_patches` (MATLAB + the mex C files of its `get_sift/`, run under
//! Octave 7.3) returned for 600 patches of the demo version, kept in
//! `tests/fixtures/psift-official/` (how they were made: its README). Every patch's descriptor
//! must agree: cosine ≥ 0.999 and largest absolute difference ≤ 1e-3 (both unit-norm), which
//! leaves room for single-precision rounding and the order of sums, and nothing else.

use porepatch::describe::{Descriptor, PsiftDescriptor};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/psift-official");
const PATCHES: usize = 600;
const DIM: usize = 512;

fn official() -> Vec<f32> {
    let bytes = std::fs::read(format!("{FIXTURE}/official.f32")).expect("official.f32");
    assert_eq!(bytes.len(), PATCHES * DIM * 4);
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn unit(v: &[f32]) -> Vec<f64> {
    let norm = v.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>().sqrt();
    v.iter().map(|&x| f64::from(x) / norm).collect()
}

#[test]
fn psift_equals_the_papers_code_on_its_600_patches() {
    let patches = std::fs::read(format!("{FIXTURE}/patches.u8")).expect("patches.u8");
    assert_eq!(patches.len(), PATCHES * 64 * 64);
    let want = official();
    let psift = PsiftDescriptor::new();
    let mut got = vec![0f32; PATCHES * DIM];
    psift.describe(&patches, &mut got).unwrap();
    let (mut worst_cos, mut worst_diff) = (1f64, 0f64);
    for (i, (g, w)) in got
        .chunks_exact(DIM)
        .zip(want.chunks_exact(DIM))
        .enumerate()
    {
        let (g, w) = (unit(g), unit(w));
        let cos: f64 = g.iter().zip(&w).map(|(a, b)| a * b).sum();
        let diff = g
            .iter()
            .zip(&w)
            .map(|(a, b)| (a - b).abs())
            .fold(0f64, f64::max);
        assert!(cos >= 0.999, "patch {i}: cosine {cos}");
        assert!(diff <= 1e-3, "patch {i}: largest difference {diff}");
        worst_cos = worst_cos.min(cos);
        worst_diff = worst_diff.max(diff);
    }
    eprintln!(
        "psift vs the paper's code, 600 patches: min cosine {worst_cos}, max |diff| {worst_diff:e}"
    );
}
