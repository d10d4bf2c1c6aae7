//! Patch descriptors: a [`Descriptor`] maps 64×64 u8 patches to fixed-length f32 vectors that
//! are compared by L2 distance (the evaluator's and the samplers' convention).
//!
//! Built in (all deterministic, CPU, no allocation per patch):
//!
//! | spec | type | dim | what |
//! |---|---|---|---|
//! | `raw` | [`RawDescriptor`] | 1024 | the patch at 32×32 (exact 2×2 mean), zero-mean, unit L2 norm |
//! | `sift` | [`SiftDescriptor`] | 128 | Lowe's SIFT for a keypoint at the patch centre whose 4×4 cells cover the patch |
//! | `rootsift` | [`SiftDescriptor`] | 128 | `sift`, L1-normalized, element-wise square root (Arandjelović & Zisserman 2012) |
//! | `psift` | [`PsiftDescriptor`] | 512 | PSIFT (Li et al., pore-scale SIFT) exactly as the paper's code computes it (SPEC.md §4.7): keypoint (31, 31) at σ = 2 of its scale space, 8×8×8 bins of 12 px, magnification 6 |
//! | `psift-m3` | [`SiftDescriptor`] | 512 | 8×8×8 bins of 8 px over the whole patch, SIFT's magnification 3, clip 0.1 (this crate's `psift` before it followed the paper's code) |
//!
//! Behind the `tch` feature, a path ending in `.pt` opens a TorchScript model
//! (`torchscript::TorchScriptDescriptor`). [`open`] turns a spec string into a descriptor;
//! [`describe_indices`] describes dataset patches in parallel batches.
//!
//! Descriptors are not part of the on-disk format (SPEC.md); the exact definitions are in the
//! docs of each type ([`SiftConfig`] lists every parameter of the gradient-histogram family).
//! The SIFT family does no dominant-orientation rotation (patches are extracted upright and
//! aligned across views) and pre-smooths to the keypoint scale implied by its cell size, as
//! Lowe's scale space does. On the 2-subject demo version of `tests/describe_descriptors.rs`
//! (2000 + 2000 pairs) FPR95 is: raw 31.7 %, sift 26.4 %, rootsift 18.9 %, psift-m3 27.8 %,
//! psift 47.9 % (the paper's PSIFT; sift with a light σ = 1 smoothing instead: 58 %).
//!
//! ```no_run
//! use porepatch::describe::{describe_indices, open, ModelOptions};
//! use porepatch::{Dataset, NoProgress, Store};
//!
//! let store = Store::open("demo-store")?;
//! let ds = Dataset::open(&store, "demo")?;
//! let sift = open("sift", &ModelOptions::default())?;
//! let indices: Vec<u32> = (0..ds.len() as u32).collect();
//! let descriptors = describe_indices(&ds, sift.as_ref(), &indices, &NoProgress)?;
//! assert_eq!(descriptors.len(), indices.len() * sift.dim());
//! # Ok::<(), porepatch::Error>(())
//! ```

mod hist;
pub(crate) mod psift;
mod raw;
mod sift;
#[cfg(feature = "tch")]
pub mod torchscript;

use rayon::prelude::*;

pub use psift::PsiftDescriptor;
pub use raw::RawDescriptor;
pub use sift::{SiftConfig, SiftDescriptor};

use crate::error::{Error, Result};
use crate::format::PATCH_BYTES;
use crate::load::Dataset;
use crate::progress::Progress;

/// Maps 64×64 u8 patches to f32 vectors of a fixed dimension.
pub trait Descriptor: Send + Sync {
    /// Short name: `"raw"`, `"sift"`, `"psift"`, `"rootsift"`, or a model's file stem.
    fn name(&self) -> &str;
    /// Length of one descriptor.
    fn dim(&self) -> usize;
    /// Describes `n` patches. `patches`: n × 4096 u8 (64×64 row-major, patch after patch);
    /// `out`: n × [`dim`](Descriptor::dim) f32, row-major. Any other lengths are an
    /// [`Error::InvalidInput`]. Built-in descriptors work serially on the calling thread;
    /// [`describe_indices`] parallelizes over batches.
    fn describe(&self, patches: &[u8], out: &mut [f32]) -> Result<()>;
    /// Patches per call that suit this descriptor (e.g. 256 for CPU, 1024 for a model).
    fn batch_size(&self) -> usize {
        256
    }
    /// Whether [`describe_indices`] may call [`describe`](Descriptor::describe) from several
    /// threads at once (true for the built-in CPU descriptors). Models that serialize calls
    /// internally or run their own thread pool or device return false, and then get one
    /// batch at a time.
    fn parallel(&self) -> bool {
        true
    }
}

/// Options for model descriptors (TorchScript files); built-in descriptors ignore them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelOptions {
    /// Side of the model's input patches: 32 (exact 2×2 mean of the 64×64 patch) or 64.
    pub input_size: usize,
    /// Device: `"cpu"`, `"cuda"`, `"cuda:N"`; `None` = CUDA when available, else CPU.
    pub device: Option<String>,
}

impl Default for ModelOptions {
    /// 32×32 input (HardNet, HyNet, SOSNet), device chosen automatically.
    fn default() -> Self {
        ModelOptions {
            input_size: 32,
            device: None,
        }
    }
}

/// Opens a descriptor by spec: `"raw"`, `"sift"`, `"rootsift"`, `"psift"`, `"psift-m3"`, or a path ending in
/// `.pt` (a TorchScript model; needs the `tch` feature, otherwise a clear
/// [`Error::InvalidInput`] naming the file and saying to build with `--features tch`).
pub fn open(spec: &str, options: &ModelOptions) -> Result<Box<dyn Descriptor>> {
    match spec {
        "raw" => return Ok(Box::new(RawDescriptor::new())),
        "sift" => return Ok(Box::new(SiftDescriptor::sift())),
        "rootsift" => return Ok(Box::new(SiftDescriptor::rootsift())),
        "psift" => return Ok(Box::new(PsiftDescriptor::new())),
        "psift-m3" => return Ok(Box::new(SiftDescriptor::psift_m3())),
        _ => {}
    }
    if spec.to_ascii_lowercase().ends_with(".pt") {
        return open_model(spec, options);
    }
    Err(Error::input(
        "descriptor",
        format!("{spec:?}"),
        "must be raw, sift, rootsift, psift, psift-m3 or a TorchScript model file ending in .pt",
    ))
}

#[cfg(feature = "tch")]
fn open_model(spec: &str, options: &ModelOptions) -> Result<Box<dyn Descriptor>> {
    let path = std::path::Path::new(spec);
    Ok(Box::new(torchscript::TorchScriptDescriptor::load(
        path, options,
    )?))
}

#[cfg(not(feature = "tch"))]
fn open_model(spec: &str, _options: &ModelOptions) -> Result<Box<dyn Descriptor>> {
    Err(Error::input(
        "descriptor",
        spec,
        format!(
            "TorchScript model {spec} needs porepatch built with `--features tch` \
             (e.g. `cargo build --release --features tch`, libtorch via tools/setup-torch.sh)"
        ),
    ))
}

/// Describes the dataset patches `indices` (global indices, any order, repeats allowed) and
/// returns `indices.len() × d.dim()` f32, row `k` describing `indices[k]`.
///
/// Patches are gathered and described in chunks of `d.batch_size()`; chunks run in parallel
/// (rayon) when `d.parallel()`. Each chunk is independent and written to its own rows, so the
/// result does not depend on the thread count. Progress: one stage `"describe"` of
/// `indices.len()` patches, advanced per chunk. An index outside the dataset is an
/// [`Error::IndexOutOfRange`].
pub fn describe_indices(
    ds: &Dataset,
    d: &dyn Descriptor,
    indices: &[u32],
    progress: &dyn Progress,
) -> Result<Vec<f32>> {
    let dim = d.dim();
    let batch = d.batch_size().max(1);
    progress.stage("describe", indices.len() as u64);
    let mut out = vec![0f32; indices.len() * dim];
    if indices.is_empty() || dim == 0 {
        return Ok(out);
    }
    let run = |idx: &[u32], dst: &mut [f32], pixels: &mut Vec<u8>| -> Result<()> {
        pixels.clear();
        for &i in idx {
            pixels.extend_from_slice(ds.patch(i as usize)?);
        }
        d.describe(pixels, dst)?;
        progress.advance(idx.len() as u64);
        Ok(())
    };
    if d.parallel() {
        out.par_chunks_mut(batch * dim)
            .zip(indices.par_chunks(batch))
            .try_for_each_init(
                || Vec::with_capacity(batch * PATCH_BYTES),
                |pixels, (dst, idx)| run(idx, dst, pixels),
            )?;
    } else {
        let mut pixels = Vec::with_capacity(batch * PATCH_BYTES);
        for (dst, idx) in out.chunks_mut(batch * dim).zip(indices.chunks(batch)) {
            run(idx, dst, &mut pixels)?;
        }
    }
    Ok(out)
}

/// Checks the buffer lengths of a [`Descriptor::describe`] call; returns the patch count.
pub(crate) fn check_buffers(name: &str, dim: usize, patches: &[u8], out: &[f32]) -> Result<usize> {
    if !patches.len().is_multiple_of(PATCH_BYTES) {
        return Err(Error::input(
            format!("{name} describe: patches buffer length"),
            patches.len(),
            format!("must be a multiple of {PATCH_BYTES} (64×64 u8 patches)"),
        ));
    }
    let n = patches.len() / PATCH_BYTES;
    if out.len() != n * dim {
        return Err(Error::input(
            format!("{name} describe: output buffer length"),
            out.len(),
            format!("must be {} ({n} patches × dim {dim})", n * dim),
        ));
    }
    Ok(n)
}

/// Scales `v` to unit L2 norm (accumulated in f64); an all-zero vector stays zero.
pub(crate) fn l2_normalize(v: &mut [f32]) {
    let norm = v
        .iter()
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt();
    if norm > 1e-30 {
        let inv = (1.0 / norm) as f32;
        v.iter_mut().for_each(|x| *x *= inv);
    }
}
