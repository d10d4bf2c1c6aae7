//! TorchScript model descriptors (cargo feature `tch`): any `torch.jit` module that maps
//! `f32 [B, 1, S, S]` patches to `[B, D]` descriptors, e.g. HardNet, HyNet, SOSNet exported with
//! `torch.jit.trace`/`torch.jit.script`, or a model written by `examples/train_hardnet.rs`.
//!
//! Input normalisation (done here, not expected inside the model):
//!
//! * `input_size` 32: each 64×64 patch is downsampled by the exact 2×2 mean, then standardized
//!   per patch (subtract the mean, divide by the population standard deviation; a constant patch
//!   becomes zeros): [`Normalize::PerPatch`] of [`crate::load::gather::patch_to_f32`]. This is
//!   the input HardNet/HyNet/SOSNet were trained on (their 32×32 PhotoTour patches, per-patch
//!   `input_norm`).
//! * `input_size` 64: the 64×64 patch at full resolution, scaled to [0, 1] and standardized per
//!   patch as HardNet's `input_norm` does. Standardization is invariant to the /255 scaling, so
//!   this is computed as [`Normalize::PerPatch`] of the raw intensities (identical up to float
//!   rounding).
//!
//! Models run in batches of [`BATCH`] patches under `no_grad`, in eval mode, on the device of
//! [`ModelOptions::device`] (`None` = CUDA when available, else CPU). The output must be a
//! float `[B, D]` tensor; the descriptor dimension D is read from a probe batch at load time.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rayon::prelude::*;
use tch::{CModule, Device, Kind, Tensor};

use super::{check_buffers, Descriptor, ModelOptions};
use crate::error::{Error, Result};
use crate::format::{PATCH_BYTES, PATCH_SIZE};
use crate::load::gather::patch_to_f32;
use crate::load::Normalize;
use crate::tensor::{fill_cpu, is_float, parse_device, torch_message};

/// Patches per model call.
pub const BATCH: usize = 1024;

/// A TorchScript model as a [`Descriptor`]. The module sits behind a mutex: calls are
/// serialized (libtorch parallelizes each call itself), so [`Descriptor::parallel`] is false.
pub struct TorchScriptDescriptor {
    name: String,
    path: PathBuf,
    dim: usize,
    input_size: usize,
    device: Device,
    module: Mutex<CModule>,
}

impl std::fmt::Debug for TorchScriptDescriptor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TorchScriptDescriptor")
            .field("path", &self.path)
            .field("dim", &self.dim)
            .field("input_size", &self.input_size)
            .field("device", &self.device)
            .finish()
    }
}

impl TorchScriptDescriptor {
    /// Loads the TorchScript file `path` onto the device of `options` and probes its output
    /// dimension with a 2-patch batch. Errors: `input_size` not 32 | 64 or an unavailable device
    /// ([`Error::InvalidInput`]); a missing file ([`Error::Io`]); a file that libtorch cannot
    /// load, a forward that fails, or an output that is not a float `[B, D]` tensor with D ≥ 1
    /// ([`Error::Parse`] naming the file).
    pub fn load(path: &Path, options: &ModelOptions) -> Result<Self> {
        let input_size = options.input_size;
        if input_size != PATCH_SIZE && input_size != PATCH_SIZE / 2 {
            return Err(Error::input(
                "model input size",
                input_size,
                "must be 32 or 64",
            ));
        }
        let device = parse_device(options.device.as_deref())?;
        if !path.is_file() {
            return Err(Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "TorchScript model not found"),
            ));
        }
        let mut module = CModule::load_on_device(path, device)
            .map_err(|e| Error::parse(path, "TorchScript module", torch_message(&e)))?;
        module.set_eval();
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "model".to_owned());
        let mut d = TorchScriptDescriptor {
            name,
            path: path.to_owned(),
            dim: 0,
            input_size,
            device,
            module: Mutex::new(module),
        };
        let s = input_size as i64;
        let probe = Tensor::zeros([2, 1, s, s], (Kind::Float, device));
        let out = d.forward(&probe, 2)?;
        d.dim = out.size()[1] as usize;
        Ok(d)
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The device the model runs on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Side of the input patches (32 or 64).
    pub fn input_size(&self) -> usize {
        self.input_size
    }

    /// Runs the module on `input` (`[n, 1, S, S]` on the model's device) and checks that the
    /// result is a float `[n, D]` (D = `self.dim` once known).
    fn forward(&self, input: &Tensor, n: usize) -> Result<Tensor> {
        let module = self
            .module
            .lock()
            .map_err(|_| Error::parse(&self.path, "TorchScript module", "poisoned by a panic"))?;
        let out = tch::no_grad(|| module.forward_ts(&[input]))
            .map_err(|e| Error::parse(&self.path, "forward", torch_message(&e)))?;
        let size = out.size();
        let dim_ok =
            size.len() == 2 && size[1] >= 1 && (self.dim == 0 || size[1] == self.dim as i64);
        if !dim_ok || size[0] != n as i64 || !is_float(out.kind()) {
            return Err(Error::parse(
                &self.path,
                "output",
                format!(
                    "the model returned a {:?} tensor of shape {size:?} for a batch of {n} \
                     patches; a descriptor model must return float [{n}, D]{}",
                    out.kind(),
                    if self.dim == 0 {
                        String::new()
                    } else {
                        format!(" with D = {}", self.dim)
                    }
                ),
            ));
        }
        Ok(out)
    }
}

impl Descriptor for TorchScriptDescriptor {
    fn name(&self) -> &str {
        &self.name
    }

    fn dim(&self) -> usize {
        self.dim
    }

    fn describe(&self, patches: &[u8], out: &mut [f32]) -> Result<()> {
        check_buffers(&self.name, self.dim, patches, out)?;
        let size = self.input_size;
        let per = size * size;
        let s = size as i64;
        for (src, dst) in patches
            .chunks(BATCH * PATCH_BYTES)
            .zip(out.chunks_mut(BATCH * self.dim))
        {
            let b = src.len() / PATCH_BYTES;
            let input = fill_cpu::<f32>([b as i64, 1, s, s], |buf| {
                buf.par_chunks_mut(per)
                    .zip(src.par_chunks_exact(PATCH_BYTES))
                    .for_each(|(o, p)| {
                        // Invariant: par_chunks_exact yields PATCH_BYTES-long chunks.
                        let p: &[u8; PATCH_BYTES] = p.try_into().expect("patch-sized chunk");
                        patch_to_f32(p, size, Normalize::PerPatch, o);
                    });
                Ok(())
            })?;
            let input = if self.device == Device::Cpu {
                input
            } else {
                input.to_device(self.device)
            };
            let y = self
                .forward(&input, b)?
                .to_device(Device::Cpu)
                .to_kind(Kind::Float)
                .contiguous();
            y.f_copy_data(dst, b * self.dim)
                .map_err(|e| Error::parse(&self.path, "output", torch_message(&e)))?;
        }
        Ok(())
    }

    fn batch_size(&self) -> usize {
        BATCH
    }

    fn parallel(&self) -> bool {
        false
    }
}
