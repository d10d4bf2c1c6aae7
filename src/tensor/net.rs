//! An L2Net/HardNet-style descriptor network in `tch`, and its export to TorchScript.
//!
//! The architecture is HardNet's (Mishchuk et al. 2017, after L2Net): seven convolutions, each
//! followed by batch normalization without affine parameters and ReLU except the last, with
//! stride 2 in the 3rd and 5th, dropout before the last, and an L2-normalized output:
//!
//! ```text
//! [B,1,S,S] → 3×3 w → 3×3 w → 3×3/2 2w → 3×3 2w → 3×3/2 4w → 3×3 4w → dropout → (S/4)×(S/4) dim
//!           → BN → L2 normalize → [B, dim]
//! ```
//!
//! HardNet has w = 32 and dim = 128 on S = 32; [`L2NetConfig::width`] scales the widths down
//! for CPU training (w = 8 needs 1/16 of the multiply-adds). Inputs are expected standardized
//! per patch (what [`crate::describe::torchscript`] feeds models), so unlike HardNet the
//! network has no `input_norm` of its own.

use std::path::Path;

use tch::nn::{self, ModuleT};
use tch::{CModule, Kind, Tensor};

use crate::error::{Error, Result};
use crate::tensor::torch_error;

/// Shape of an [`L2Net`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct L2NetConfig {
    /// Channels of the first two layers (HardNet 32); later layers have 2× and 4×.
    pub width: i64,
    /// Descriptor dimension (HardNet 128).
    pub dim: i64,
    /// Input side, 32 or 64 (the last convolution covers the remaining S/4 × S/4).
    pub input_size: i64,
    /// Dropout rate before the last convolution during training (HardNet 0.3).
    pub dropout: f64,
}

impl Default for L2NetConfig {
    /// HardNet: width 32, 128-d, 32×32 input, dropout 0.3.
    fn default() -> Self {
        L2NetConfig {
            width: 32,
            dim: 128,
            input_size: 32,
            dropout: 0.3,
        }
    }
}

/// The network; build it on a [`nn::VarStore`] path, train it with
/// [`crate::tensor::hardest_negative_loss`], export it with [`export_torchscript`].
#[derive(Debug)]
pub struct L2Net {
    config: L2NetConfig,
    convs: Vec<(nn::Conv2D, nn::BatchNorm)>,
}

impl L2Net {
    /// Creates the layers under `path` (randomly initialized from libtorch's generator: call
    /// `tch::manual_seed` first for a reproducible network). Errors on a width or dimension < 1
    /// or an input size other than 32 | 64.
    pub fn new(path: &nn::Path, config: L2NetConfig) -> Result<Self> {
        Self::build(path, config, None)
    }

    /// [`L2Net::new`] with every convolution initialized to `init` when given (used for the
    /// frozen export copy, which must not draw from libtorch's generator).
    fn build(path: &nn::Path, config: L2NetConfig, init: Option<nn::Init>) -> Result<Self> {
        if config.width < 1 || config.dim < 1 {
            return Err(Error::input(
                "L2Net width/dim",
                format!("{}/{}", config.width, config.dim),
                "must be at least 1",
            ));
        }
        if config.input_size != 32 && config.input_size != 64 {
            return Err(Error::input(
                "L2Net input size",
                config.input_size,
                "must be 32 or 64",
            ));
        }
        if !(0.0..1.0).contains(&config.dropout) {
            return Err(Error::input(
                "L2Net dropout",
                config.dropout,
                "must be in [0, 1)",
            ));
        }
        let w = config.width;
        // (in, out, kernel, stride, padding)
        let layers = [
            (1, w, 3, 1, 1),
            (w, w, 3, 1, 1),
            (w, 2 * w, 3, 2, 1),
            (2 * w, 2 * w, 3, 1, 1),
            (2 * w, 4 * w, 3, 2, 1),
            (4 * w, 4 * w, 3, 1, 1),
            (4 * w, config.dim, config.input_size / 4, 1, 0),
        ];
        let bn = nn::BatchNormConfig {
            affine: false,
            ..Default::default()
        };
        let convs = layers
            .iter()
            .enumerate()
            .map(|(i, &(cin, cout, k, stride, padding))| {
                let conv = nn::conv2d(
                    path / format!("conv{i}"),
                    cin,
                    cout,
                    k,
                    nn::ConvConfig {
                        stride,
                        padding,
                        bias: false,
                        ws_init: init.unwrap_or(nn::ConvConfig::default().ws_init),
                        ..Default::default()
                    },
                );
                (conv, nn::batch_norm2d(path / format!("bn{i}"), cout, bn))
            })
            .collect();
        Ok(L2Net { config, convs })
    }

    /// The configuration.
    pub fn config(&self) -> &L2NetConfig {
        &self.config
    }
}

impl ModuleT for L2Net {
    /// `[B, 1, S, S]` f32 → L2-normalized `[B, dim]`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let last = self.convs.len() - 1;
        let mut x = xs.shallow_clone();
        for (i, (conv, bn)) in self.convs.iter().enumerate() {
            if i == last {
                x = x.dropout(self.config.dropout, train);
            }
            x = x.apply(conv).apply_t(bn, train);
            if i != last {
                x = x.relu();
            }
        }
        let x = x.flatten(1, -1);
        let norm = x
            .square()
            .sum_dim_intlist(1, true, None::<Kind>)
            .sqrt()
            .clamp_min(1e-10);
        x / norm
    }
}

/// Traces `net` in eval mode (running batch-norm statistics, no dropout) into a TorchScript
/// module with one `forward(Tensor[B,1,S,S]) -> Tensor[B,dim]` method, its weights baked in,
/// and saves it to `path`: loadable by [`crate::describe::torchscript::TorchScriptDescriptor`]
/// and by PyTorch's `torch.jit.load`. The batch dimension stays dynamic (the graph contains no
/// batch-size-dependent shape). `device` is where `net`'s variables live.
///
/// The tracer stores the tensors it meets as graph constants, and a constant may not require
/// grad, so the trace runs on a frozen copy of the weights (`net` itself is unchanged, and
/// training it further does not alter the returned module). No random numbers are drawn.
pub fn export_torchscript(net: &L2Net, device: tch::Device, path: &Path) -> Result<CModule> {
    let mut vs = nn::VarStore::new(device);
    let frozen = L2Net::build(&vs.root(), net.config, Some(nn::Init::Const(0.0)))?;
    tch::no_grad(|| {
        for ((c, b), (fc, fb)) in net.convs.iter().zip(&frozen.convs) {
            let mut fw = fc.ws.shallow_clone();
            fw.copy_(&c.ws);
            let mut fm = fb.running_mean.shallow_clone();
            fm.copy_(&b.running_mean);
            let mut fv = fb.running_var.shallow_clone();
            fv.copy_(&b.running_var);
        }
    });
    vs.freeze();
    let s = net.config.input_size;
    let example = Tensor::zeros([2, 1, s, s], (Kind::Float, device));
    let module = tch::no_grad(|| {
        let mut closure = |inputs: &[Tensor]| vec![frozen.forward_t(&inputs[0], false)];
        CModule::create_by_tracing("L2Net", "forward", &[example], &mut closure)
    })
    .map_err(|e| torch_error("tracing the network to TorchScript", e))?;
    module
        .save(path)
        .map_err(|e| torch_error(format!("saving TorchScript to {}", path.display()), e))?;
    Ok(module)
}
