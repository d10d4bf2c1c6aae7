//! Grayscale images for the builder: PNG and JPEG loading to luminance (the `image` crate, with
//! its decoding limits set) and bilinear sampling.
//!
//! Coordinates here are **array** coordinates: `(col, row)` with the centre of the top-left pixel
//! at `(0, 0)`. COLMAP pixel coordinates `(x, y)` map to `col = x - 0.5`, `row = y - 0.5`.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use image::{DynamicImage, ImageDecoder, ImageError, ImageFormat, ImageReader, Limits};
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
    pub(crate) fn is_consistent(&self) -> bool {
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
    /// and palette images. Colour is converted with the Rec.601 luma weights
    /// `Y = 0.299 R + 0.587 G + 0.114 B`; alpha is ignored (the stored colour is used as is);
    /// 16-bit samples keep their precision (`value / 257`, so 65535 → 255.0); no gamma
    /// correction is applied. Only the default image of an animated PNG is read.
    ///
    /// Errors ([`Error::Io`] or [`Error::Parse`]) name the file. Images with more than
    /// [`MAX_PIXELS`] pixels or a zero dimension are rejected before any pixel is decoded.
    pub fn load_png(path: &Path) -> Result<GrayImage> {
        Self::decode(path, Some(ImageFormat::Png))
    }

    /// Loads a PNG or baseline/progressive JPEG, told apart by their magic bytes (COLMAP
    /// workspaces hold either), as luminance.
    pub fn load(path: &Path) -> Result<GrayImage> {
        Self::decode(path, None)
    }

    /// Loads a JPEG (8-bit gray or RGB) as luminance (Rec.601 weights for colour).
    pub fn load_jpeg(path: &Path) -> Result<GrayImage> {
        Self::decode(path, Some(ImageFormat::Jpeg))
    }

    /// Decodes with the `image` crate under [`MAX_PIXELS`]-derived [`Limits`], then converts
    /// to luminance. `format` `None` tells PNG from JPEG by the file's magic bytes.
    fn decode(path: &Path, format: Option<ImageFormat>) -> Result<GrayImage> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let mut reader = ImageReader::new(BufReader::new(file));
        match format {
            Some(f) => reader.set_format(f),
            None => {
                reader = reader
                    .with_guessed_format()
                    .map_err(|e| Error::io(path, e))?;
                if !matches!(reader.format(), Some(ImageFormat::Png | ImageFormat::Jpeg)) {
                    return Err(Error::parse(
                        path,
                        "header",
                        "neither a PNG nor a JPEG file",
                    ));
                }
            }
        }
        let mut limits = Limits::default();
        // At most MAX_PIXELS of up to 8 bytes (RGBA, 16-bit), plus decoder working memory.
        limits.max_alloc = Some(MAX_PIXELS * 8 + (64 << 20));
        reader.limits(limits);
        let decoder = reader
            .into_decoder()
            .map_err(|e| image_error(path, "header", e))?;
        let (width, height) = decoder.dimensions();
        let pixels = u64::from(width) * u64::from(height);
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
        let image =
            DynamicImage::from_decoder(decoder).map_err(|e| image_error(path, "image data", e))?;
        GrayImage::new(width, height, luminance(path, image)?)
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

/// An `image` error as the crate error: I/O stays [`Error::Io`] (a failing read is not a
/// malformed image), everything else is a [`Error::Parse`] naming the file and the stage.
fn image_error(path: &Path, stage: &str, e: ImageError) -> Error {
    match e {
        ImageError::IoError(io) => Error::io(path, io),
        other => Error::parse(path, stage, other),
    }
}

/// Rec.601 luma of 8- or 16-bit samples (16-bit scaled by 1/257 to 0..=255).
fn luminance(path: &Path, image: DynamicImage) -> Result<Vec<f32>> {
    fn luma<const N: usize, T: Copy + Into<f32> + Send + Sync>(raw: &[T], scale: f32) -> Vec<f32> {
        raw.par_chunks_exact(N)
            .map(|px| {
                let v = |i: usize| px[i].into() * scale;
                if N <= 2 {
                    v(0)
                } else {
                    0.299 * v(0) + 0.587 * v(1) + 0.114 * v(2)
                }
            })
            .collect()
    }
    const WIDE: f32 = 1.0 / 257.0;
    Ok(match image {
        DynamicImage::ImageLuma8(b) => luma::<1, u8>(b.as_raw(), 1.0),
        DynamicImage::ImageLumaA8(b) => luma::<2, u8>(b.as_raw(), 1.0),
        DynamicImage::ImageRgb8(b) => luma::<3, u8>(b.as_raw(), 1.0),
        DynamicImage::ImageRgba8(b) => luma::<4, u8>(b.as_raw(), 1.0),
        DynamicImage::ImageLuma16(b) => luma::<1, u16>(b.as_raw(), WIDE),
        DynamicImage::ImageLumaA16(b) => luma::<2, u16>(b.as_raw(), WIDE),
        DynamicImage::ImageRgb16(b) => luma::<3, u16>(b.as_raw(), WIDE),
        DynamicImage::ImageRgba16(b) => luma::<4, u16>(b.as_raw(), WIDE),
        other => {
            return Err(Error::parse(
                path,
                "image data",
                format!(
                    "decoded pixel type {:?} is not supported (8- or 16-bit gray or colour)",
                    other.color()
                ),
            ))
        }
    })
}
