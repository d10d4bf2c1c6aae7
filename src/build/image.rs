//! Grayscale images for the builder: PNG loading to luminance and bilinear sampling.
//!
//! Coordinates here are **array** coordinates: `(col, row)` with the centre of the top-left pixel
//! at `(0, 0)`. COLMAP pixel coordinates `(x, y)` map to `col = x - 0.5`, `row = y - 0.5`.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use rayon::prelude::*;

use crate::error::{Error, Result};

/// Largest image [`GrayImage::load_png`] accepts, in pixels (2^28, e.g. 16384 × 16384).
///
/// A PNG header can claim dimensions up to 2^31 × 2^31; refusing absurd sizes up front turns a
/// hostile or corrupt header into an error instead of a multi-gigabyte allocation.
pub const MAX_PIXELS: u64 = 1 << 28;

/// A single-channel image with `f32` intensities in `0.0..=255.0`, row-major.
///
/// Pixel `(col, row)` is `data[row * width + col]`. The fields are public for cheap
/// construction in tests and pipelines; every consumer in this module tree checks
/// `data.len() == width * height` and treats a mismatched image as empty instead of panicking.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    /// Width in pixels (number of columns).
    pub width: u32,
    /// Height in pixels (number of rows).
    pub height: u32,
    /// Row-major intensities, `width * height` values, nominally in `0.0..=255.0`.
    pub data: Vec<f32>,
}

impl GrayImage {
    /// An image from its parts; fails when `data.len() != width * height`.
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Result<GrayImage> {
        let expected = width as u64 * height as u64;
        if data.len() as u64 != expected {
            return Err(Error::input(
                "GrayImage data length",
                data.len(),
                format!("must equal width * height = {width} * {height} = {expected}"),
            ));
        }
        Ok(GrayImage {
            width,
            height,
            data,
        })
    }

    /// Whether `data` holds exactly `width * height` values (the invariant every reader relies
    /// on; the fields are public, so it is checked rather than assumed).
    pub fn is_consistent(&self) -> bool {
        self.data.len() as u64 == self.width as u64 * self.height as u64
    }

    /// The intensity at integer array position `(col, row)`, or `None` outside the image.
    pub fn get(&self, col: u32, row: u32) -> Option<f32> {
        if col >= self.width || row >= self.height {
            return None;
        }
        self.data
            .get(row as usize * self.width as usize + col as usize)
            .copied()
    }

    /// Loads a PNG file and converts it to luminance.
    ///
    /// Accepts every PNG colour type: gray and gray+alpha (1/2/4/8/16-bit), RGB and RGBA (8/16-bit)
    /// and palette images (expanded by the `png` crate). Colour is converted with the Rec.601
    /// luma weights `Y = 0.299 R + 0.587 G + 0.114 B`; alpha is ignored (the stored colour is
    /// used as is); 16-bit samples keep their precision (`value / 257`, so 65535 → 255.0); no
    /// gamma correction is applied. Only the default image of an animated PNG is read.
    ///
    /// Errors ([`Error::Io`] or [`Error::Parse`]) name the file. Images with more than
    /// [`MAX_PIXELS`] pixels or a zero dimension are rejected.
    pub fn load_png(path: &Path) -> Result<GrayImage> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let mut decoder = png::Decoder::new(BufReader::new(file));
        // EXPAND: palette -> RGB(A), sub-byte gray -> 8-bit, tRNS -> alpha. 16-bit is kept
        // (no STRIP_16) so high-bit-depth captures do not lose precision.
        decoder.set_transformations(png::Transformations::EXPAND);
        let mut reader = decoder
            .read_info()
            .map_err(|e| decoding_error(path, "header", e))?;
        let (width, height) = reader.info().size();
        let pixels = width as u64 * height as u64;
        if pixels == 0 || pixels > MAX_PIXELS {
            return Err(Error::parse(
                path,
                "header",
                format!(
                    "image size {width}x{height} is unsupported \
                     (need 1..={MAX_PIXELS} pixels)"
                ),
            ));
        }
        let size = reader
            .output_buffer_size()
            .ok_or_else(|| Error::parse(path, "header", "decoded image does not fit in memory"))?;
        let mut buf = Vec::new();
        buf.try_reserve_exact(size).map_err(|e| {
            Error::parse(path, "header", format!("cannot allocate {size} bytes: {e}"))
        })?;
        buf.resize(size, 0u8);
        let info = reader
            .next_frame(&mut buf)
            .map_err(|e| decoding_error(path, "image data", e))?;

        let channels = match info.color_type {
            png::ColorType::Grayscale => 1,
            png::ColorType::GrayscaleAlpha => 2,
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            png::ColorType::Indexed => {
                // EXPAND always removes palettes; reaching this means the decoder changed.
                return Err(Error::parse(
                    path,
                    "image data",
                    "palette image was not expanded by the decoder",
                ));
            }
        };
        let bytes_per_sample = match info.bit_depth {
            png::BitDepth::Eight => 1,
            png::BitDepth::Sixteen => 2,
            other => {
                return Err(Error::parse(
                    path,
                    "image data",
                    format!("unexpected decoded bit depth {other:?} after expansion"),
                ));
            }
        };
        let (w, h) = (width as usize, height as usize);
        let bytes_per_pixel = channels * bytes_per_sample;
        if info.line_size < w * bytes_per_pixel || buf.len() < info.line_size * h {
            return Err(Error::parse(
                path,
                "image data",
                format!(
                    "decoded rows of {} bytes are too short for {w} pixels of {bytes_per_pixel} bytes",
                    info.line_size
                ),
            ));
        }

        let mut data = vec![0f32; w * h];
        data.par_chunks_mut(w)
            .zip(buf.par_chunks(info.line_size))
            .for_each(|(out, line)| {
                for (o, px) in out.iter_mut().zip(line.chunks_exact(bytes_per_pixel)) {
                    let sample = |i: usize| -> f32 {
                        if bytes_per_sample == 1 {
                            px[i] as f32
                        } else {
                            // PNG stores 16-bit samples big-endian.
                            u16::from_be_bytes([px[2 * i], px[2 * i + 1]]) as f32 / 257.0
                        }
                    };
                    *o = if channels <= 2 {
                        sample(0)
                    } else {
                        0.299 * sample(0) + 0.587 * sample(1) + 0.114 * sample(2)
                    };
                }
            });
        Ok(GrayImage {
            width,
            height,
            data,
        })
    }

    /// Loads a PNG or baseline/progressive JPEG, told apart by their magic bytes (COLMAP
    /// workspaces hold either), as luminance.
    pub fn load(path: &Path) -> Result<GrayImage> {
        let mut magic = [0u8; 3];
        let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
        std::io::Read::read_exact(&mut file, &mut magic).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                Error::parse(path, "header", "shorter than any image header")
            } else {
                // A read that failed is not a malformed image (the build decides what it is).
                Error::io(path, e)
            }
        })?;
        if magic == [0xFF, 0xD8, 0xFF] {
            Self::load_jpeg(path)
        } else {
            Self::load_png(path)
        }
    }

    /// Loads a JPEG (8-bit gray, 16-bit gray or RGB) as luminance (Rec.601 weights for colour).
    pub fn load_jpeg(path: &Path) -> Result<GrayImage> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let mut decoder = jpeg_decoder::Decoder::new(BufReader::new(file));
        let bad = |stage: &str, e: jpeg_decoder::Error| match e {
            jpeg_decoder::Error::Io(io) => Error::io(path, io),
            other => Error::parse(path, format!("JPEG {stage}"), other),
        };
        decoder.read_info().map_err(|e| bad("header", e))?;
        let info = decoder
            .info()
            .ok_or_else(|| Error::parse(path, "JPEG header", "no frame header"))?;
        let (width, height) = (u32::from(info.width), u32::from(info.height));
        let pixels = u64::from(width) * u64::from(height);
        if pixels == 0 || pixels > MAX_PIXELS {
            return Err(Error::parse(
                path,
                "JPEG header",
                format!(
                    "image size {width}x{height} is unsupported (need 1..={MAX_PIXELS} pixels)"
                ),
            ));
        }
        let raw = decoder.decode().map_err(|e| bad("image data", e))?;
        let n = pixels as usize;
        let data: Vec<f32> = match info.pixel_format {
            jpeg_decoder::PixelFormat::L8 if raw.len() >= n => raw[..n].iter().map(|&v| f32::from(v)).collect(),
            jpeg_decoder::PixelFormat::L16 if raw.len() >= 2 * n => raw
                .chunks_exact(2)
                .take(n)
                .map(|b| f32::from(u16::from_be_bytes([b[0], b[1]])) / 257.0)
                .collect(),
            jpeg_decoder::PixelFormat::RGB24 if raw.len() >= 3 * n => raw
                .chunks_exact(3)
                .take(n)
                .map(|p| 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
                .collect(),
            other => {
                return Err(Error::parse(
                    path,
                    "JPEG image data",
                    format!("pixel format {other:?} with {} decoded bytes is not supported (gray or RGB only)", raw.len()),
                ))
            }
        };
        GrayImage::new(width, height, data)
    }

    /// Bilinear interpolation at array coordinates `(col, row)` (pixel centres at integers).
    ///
    /// Defined on the closed rectangle `0 <= col <= width - 1`, `0 <= row <= height - 1`; a
    /// coordinate exactly on the last column/row reads only that column/row. Returns `None`
    /// outside it, for non-finite coordinates and for an inconsistent image.
    pub fn sample_bilinear(&self, col: f32, row: f32) -> Option<f32> {
        if !self.is_consistent() || self.width == 0 || self.height == 0 {
            return None;
        }
        let max_c = (self.width - 1) as f32;
        let max_r = (self.height - 1) as f32;
        // Written as negated range tests so NaN fails them.
        if !(col >= 0.0 && col <= max_c && row >= 0.0 && row <= max_r) {
            return None;
        }
        let c0 = (col.floor() as u32).min(self.width - 1);
        let r0 = (row.floor() as u32).min(self.height - 1);
        let c1 = (c0 + 1).min(self.width - 1);
        let r1 = (r0 + 1).min(self.height - 1);
        let fx = col - c0 as f32;
        let fy = row - r0 as f32;
        let w = self.width as usize;
        let at = |c: u32, r: u32| self.data[r as usize * w + c as usize];
        let top = at(c0, r0) + fx * (at(c1, r0) - at(c0, r0));
        let bottom = at(c0, r1) + fx * (at(c1, r1) - at(c0, r1));
        Some(top + fy * (bottom - top))
    }
}

/// Maps a `png` decoding error to the crate error, keeping I/O errors as [`Error::Io`].
fn decoding_error(path: &Path, stage: &str, e: png::DecodingError) -> Error {
    match e {
        png::DecodingError::IoError(io) => Error::io(path, io),
        other => Error::parse(path, format!("PNG {stage}"), other),
    }
}
