//! Patch extraction: a 64×64 `u8` patch centred on a sub-pixel image position.
//!
//! # Convention (normative for the dataset)
//!
//! The centre `(x, y)` is in COLMAP pixel coordinates: the centre of the top-left image pixel is
//! `(0.5, 0.5)`, so array column = `x - 0.5`, array row = `y - 0.5`. Patch pixel `(r, c)`
//! (row `r`, column `c`, both `0..64`) is the bilinear interpolation of the image at array
//! coordinates
//!
//! ```text
//! col = x - 0.5 + (c - 31.5) = x - 32 + c
//! row = y - 0.5 + (r - 31.5) = y - 32 + r
//! ```
//!
//! so the geometric centre of the patch (the corner shared by patch pixels 31 and 32 in both
//! directions) lies exactly at `(x, y)`, and one patch pixel spans one image pixel. The value is
//! rounded to the nearest integer (halves away from zero) and clamped to `0..=255`.
//!
//! A patch is produced only if every sample lies inside the image, i.e. iff
//! `32 <= x <= W - 32` and `32 <= y <= H - 32` for a `W × H` image. On the boundary the outermost
//! samples fall exactly on the first/last pixel centres and read no pixel outside the image.
//! With integer `x` and `y` the patch is an exact copy of image pixels
//! `[x - 32, x + 32) × [y - 32, y + 32)` (array columns × rows).

use super::image::GrayImage;

/// Side length of a patch in pixels.
pub const PATCH_SIZE: usize = 64;

/// Extracts the 64×64 patch centred at COLMAP pixel position `(x, y)` into `out` (row-major).
///
/// See the [module documentation](self) for the exact sampling convention. Returns `false`, and
/// leaves `out` unspecified, when any sample would need a pixel outside the image (including
/// images smaller than 64 pixels in either direction), when `x` or `y` is not finite, or when
/// the image is inconsistent (`data.len() != width * height`). Non-finite image values become 0.
pub fn extract_patch(img: &GrayImage, x: f64, y: f64, out: &mut [u8; 4096]) -> bool {
    if !img.is_consistent() {
        return false;
    }
    // Array coordinates of patch sample (0, 0); the last sample is 63 pixels further.
    let c_lo = x - 32.0;
    let r_lo = y - 32.0;
    let span = (PATCH_SIZE - 1) as f64;
    let max_c = img.width as f64 - 1.0;
    let max_r = img.height as f64 - 1.0;
    // Negated range tests so NaN is rejected too.
    if !(c_lo >= 0.0 && c_lo + span <= max_c && r_lo >= 0.0 && r_lo + span <= max_r) {
        return false;
    }
    let c0 = c_lo.floor() as usize;
    let r0 = r_lo.floor() as usize;
    let fx = c_lo - c0 as f64;
    let fy = r_lo - r0 as f64;
    let w = img.width as usize;
    let data = &img.data;

    // All samples share the same fractional offsets, so the patch is one fixed 2×2 weighting of
    // a pixel block. When an offset is exactly zero the extra column/row is never read: that is
    // what makes the boundary cases above valid (c0 + 64 may be one past the last column).
    let nc = if fx > 0.0 { PATCH_SIZE + 1 } else { PATCH_SIZE };
    let nr = if fy > 0.0 { PATCH_SIZE + 1 } else { PATCH_SIZE };
    debug_assert!(c0 + nc <= w && r0 + nr <= img.height as usize);

    // Horizontal pass into a 65-row scratch (f64 so integer-centred patches stay exact).
    let mut rows = [[0f64; PATCH_SIZE]; PATCH_SIZE + 1];
    for (i, dst) in rows.iter_mut().take(nr).enumerate() {
        let src = &data[(r0 + i) * w + c0..(r0 + i) * w + c0 + nc];
        for (c, d) in dst.iter_mut().enumerate() {
            let a = src[c] as f64;
            *d = if nc > PATCH_SIZE {
                a + fx * (src[c + 1] as f64 - a)
            } else {
                a
            };
        }
    }
    for (r, line) in out.chunks_exact_mut(PATCH_SIZE).enumerate() {
        for (c, o) in line.iter_mut().enumerate() {
            let top = rows[r][c];
            let v = if nr > PATCH_SIZE {
                top + fy * (rows[r + 1][c] - top)
            } else {
                top
            };
            // `as u8` saturates and maps NaN to 0, so no input can panic here.
            *o = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    true
}
