//! The UBC patch sheet: a 1024×1024, 8-bit indexed BMP with a 256-entry grey palette holding a
//! 16×16 grid of 64×64 patches (left to right, then top to bottom).
//!
//! The writer emits exactly one layout: `BITMAPFILEHEADER` (14 bytes) + `BITMAPINFOHEADER`
//! (40 bytes, `BI_RGB`, 2835 px/m, 256 colours used and important) + the identity grey palette
//! (entry `i` = blue, green, red `i`, reserved 0) + bottom-up rows of 1024 bytes, 1,049,654 bytes
//! in all. Readers such as PIL open it as mode `"L"` with pixel value = patch byte.
//!
//! The reader accepts any uncompressed 8-bit, 1024×1024 indexed BMP (bottom-up or top-down,
//! info header of 40 bytes or larger) whose palette entries are grey (blue = green = red): a
//! pixel's grey value is its palette entry, so a non-identity grey palette is applied, not
//! ignored. A colour palette entry is refused, since a grey patch cannot represent it.

use std::path::Path;

use crate::error::{Error, Result};
use crate::format::PATCH_BYTES;

/// Width and height of a patch sheet, pixels.
pub const SHEET_SIZE: usize = 1024;
/// Patches per sheet row and column.
pub const CELLS_PER_SIDE: usize = SHEET_SIZE / 64;
/// Patches per sheet.
pub const CELLS: usize = CELLS_PER_SIDE * CELLS_PER_SIDE;
/// Offset of the pixel array: 14 + 40 + 256 × 4.
const DATA_OFFSET: usize = 14 + 40 + 256 * 4;
/// Size of every sheet this module writes.
pub const SHEET_BYTES: usize = DATA_OFFSET + SHEET_SIZE * SHEET_SIZE;

/// Encodes up to [`CELLS`] patches (`cells.len()` a multiple of 4096, at most 256 patches) as a
/// sheet; cells after the last patch are black.
pub fn encode_sheet(cells: &[u8]) -> Result<Vec<u8>> {
    if !cells.len().is_multiple_of(PATCH_BYTES) || cells.len() > CELLS * PATCH_BYTES {
        return Err(Error::input(
            "sheet cells",
            format!("{} bytes", cells.len()),
            format!("must be a multiple of {PATCH_BYTES} bytes, at most {CELLS} patches"),
        ));
    }
    let mut out = Vec::with_capacity(SHEET_BYTES);
    out.extend_from_slice(b"BM");
    out.extend_from_slice(&(SHEET_BYTES as u32).to_le_bytes());
    out.extend_from_slice(&[0; 4]); // reserved
    out.extend_from_slice(&(DATA_OFFSET as u32).to_le_bytes());
    out.extend_from_slice(&40u32.to_le_bytes());
    out.extend_from_slice(&(SHEET_SIZE as i32).to_le_bytes());
    out.extend_from_slice(&(SHEET_SIZE as i32).to_le_bytes()); // positive: bottom-up
    out.extend_from_slice(&1u16.to_le_bytes()); // planes
    out.extend_from_slice(&8u16.to_le_bytes()); // bits per pixel
    out.extend_from_slice(&0u32.to_le_bytes()); // BI_RGB
    out.extend_from_slice(&((SHEET_SIZE * SHEET_SIZE) as u32).to_le_bytes());
    out.extend_from_slice(&2835i32.to_le_bytes()); // 72 dpi
    out.extend_from_slice(&2835i32.to_le_bytes());
    out.extend_from_slice(&256u32.to_le_bytes()); // colours used
    out.extend_from_slice(&256u32.to_le_bytes()); // colours important
    for i in 0..=255u8 {
        out.extend_from_slice(&[i, i, i, 0]);
    }
    debug_assert_eq!(out.len(), DATA_OFFSET);
    let n = cells.len() / PATCH_BYTES;
    // Bottom-up: file row k is image row 1023 - k.
    for k in 0..SHEET_SIZE {
        let y = SHEET_SIZE - 1 - k;
        let (grid_row, py) = (y / 64, y % 64);
        for grid_col in 0..CELLS_PER_SIDE {
            let cell = grid_row * CELLS_PER_SIDE + grid_col;
            if cell < n {
                let start = cell * PATCH_BYTES + py * 64;
                out.extend_from_slice(&cells[start..start + 64]);
            } else {
                out.extend_from_slice(&[0u8; 64]);
            }
        }
    }
    Ok(out)
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Decodes a sheet read from `path` into its 256 patches (256 × 4096 bytes, cell order).
/// Errors name the file and the header field or palette entry at fault.
pub fn decode_sheet(path: &Path, bytes: &[u8]) -> Result<Vec<u8>> {
    let bad = |record: &str, reason: String| Error::parse(path, record, reason);
    if bytes.len() < 54 || &bytes[..2] != b"BM" {
        return Err(bad(
            "header",
            format!(
                "not a BMP file ({} bytes, no \"BM\" signature with a 40-byte info header)",
                bytes.len()
            ),
        ));
    }
    let offset = u32_at(bytes, 10) as usize;
    let header = u32_at(bytes, 14) as usize;
    if header < 40 {
        return Err(bad(
            "info header",
            format!("size {header}: only BITMAPINFOHEADER (40 bytes) or later are supported"),
        ));
    }
    let width = u32_at(bytes, 18) as i32;
    let height = u32_at(bytes, 22) as i32;
    let bpp = u16_at(bytes, 28);
    let compression = u32_at(bytes, 30);
    if width != SHEET_SIZE as i32 || height.unsigned_abs() as usize != SHEET_SIZE || bpp != 8 {
        return Err(bad(
            "info header",
            format!(
                "{width}×{} pixels at {bpp} bits per pixel: a UBC patch sheet is 1024×1024, 8-bit indexed",
                height.unsigned_abs()
            ),
        ));
    }
    if compression != 0 {
        return Err(bad(
            "info header",
            format!(
                "compression {compression}: only uncompressed (BI_RGB = 0) sheets are supported"
            ),
        ));
    }
    let used = match u32_at(bytes, 46) {
        0 => 256,
        n if n <= 256 => n as usize,
        n => {
            return Err(bad(
                "info header",
                format!("{n} palette colours: at most 256"),
            ))
        }
    };
    let palette_at = 14 + header;
    let data_len = SHEET_SIZE * SHEET_SIZE;
    if palette_at + used * 4 > offset
        || offset
            .checked_add(data_len)
            .is_none_or(|end| end > bytes.len())
    {
        return Err(bad(
            "pixel data",
            format!(
                "file has {} bytes: a {used}-colour palette at byte {palette_at} and 1024×1024 pixels at byte {offset} do not fit",
                bytes.len()
            ),
        ));
    }
    // grey[i] = grey value of palette index i; None for indices past the palette.
    let mut grey = [None::<u8>; 256];
    let mut identity = used == 256;
    for (i, g) in grey.iter_mut().enumerate().take(used) {
        let e = &bytes[palette_at + 4 * i..palette_at + 4 * i + 3];
        if e[0] != e[1] || e[1] != e[2] {
            return Err(bad(
                &format!("palette entry {i}"),
                format!(
                    "colour (r {}, g {}, b {}) is not grey: patch sheets use a grey palette",
                    e[2], e[1], e[0]
                ),
            ));
        }
        identity &= usize::from(e[0]) == i;
        *g = Some(e[0]);
    }
    let data = &bytes[offset..offset + data_len];
    let mut cells = vec![0u8; CELLS * PATCH_BYTES];
    for y in 0..SHEET_SIZE {
        let file_row = if height > 0 { SHEET_SIZE - 1 - y } else { y };
        let row = &data[file_row * SHEET_SIZE..(file_row + 1) * SHEET_SIZE];
        let (grid_row, py) = (y / 64, y % 64);
        for grid_col in 0..CELLS_PER_SIDE {
            let cell = grid_row * CELLS_PER_SIDE + grid_col;
            let dst = &mut cells[cell * PATCH_BYTES + py * 64..cell * PATCH_BYTES + py * 64 + 64];
            let src = &row[grid_col * 64..grid_col * 64 + 64];
            if identity {
                dst.copy_from_slice(src);
            } else {
                for (x, (d, &s)) in dst.iter_mut().zip(src).enumerate() {
                    *d = grey[usize::from(s)].ok_or_else(|| {
                        bad(
                            &format!("pixel ({}, {y})", grid_col * 64 + x),
                            format!("palette index {s} beyond the {used}-colour palette"),
                        )
                    })?;
                }
            }
        }
    }
    Ok(cells)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_padding() {
        let cells: Vec<u8> = (0..3 * PATCH_BYTES).map(|i| (i * 7 % 251) as u8).collect();
        let sheet = encode_sheet(&cells).unwrap();
        assert_eq!(sheet.len(), 1_049_654);
        let back = decode_sheet(Path::new("t.bmp"), &sheet).unwrap();
        assert_eq!(&back[..cells.len()], &cells[..]);
        assert!(back[cells.len()..].iter().all(|&v| v == 0));
        // Top-left pixel of cell 0 is the first byte of the last file row.
        assert_eq!(sheet[DATA_OFFSET + 1023 * 1024], cells[0]);
    }

    #[test]
    fn inverted_grey_palette_is_applied_and_colour_refused() {
        let mut sheet = encode_sheet(&[5u8; PATCH_BYTES]).unwrap();
        for i in 0..256 {
            let v = 255 - i as u8;
            sheet[54 + 4 * i..54 + 4 * i + 3].copy_from_slice(&[v, v, v]);
        }
        let back = decode_sheet(Path::new("t.bmp"), &sheet).unwrap();
        assert_eq!(back[0], 250);
        assert_eq!(back[PATCH_BYTES], 255);
        sheet[54 + 4 * 9] = 1;
        let e = decode_sheet(Path::new("t.bmp"), &sheet)
            .unwrap_err()
            .to_string();
        assert!(e.contains("t.bmp") && e.contains("palette entry 9"), "{e}");
    }
}
