//! `tch` integration (cargo feature `tch`): dataset batches as [`tch::Tensor`]s and HardNet's
//! in-batch hardest negatives on tensors, both as a differentiable loss and as a selection that
//! matches the CPU [`crate::sample::hardest_negatives`].
//!
//! Batches are `[n, 1, S, S]`: `u8` with S = 64 (the stored pixels), or `f32` with S = 32 | 64
//! converted by [`crate::load::gather::patch_to_f32`] (32 = exact 2×2 mean) with a
//! [`Normalize`]. The patches are gathered in parallel straight from the memory map into the
//! tensor's own CPU storage (one copy, no staging buffer); for another device the finished CPU
//! tensor is then copied once to that device.
//!
//! ```no_run
//! use porepatch::sample::{PointBatchSampler, SamplerConfig};
//! use porepatch::tensor::{from_batch, hardest_negative_loss, LossConfig, PatchFormat};
//! use porepatch::{Dataset, Normalize, Store};
//!
//! let store = Store::open("demo-store")?;
//! let ds = Dataset::open(&store, "demo")?;
//! let sampler = PointBatchSampler::new(&ds.train(), SamplerConfig::default())?;
//! let batch = sampler.batch(0, 0)?;
//! let format = PatchFormat::F32 { size: 32, normalize: Normalize::PerPatch };
//! let (anchors, positives) = from_batch(&ds, &batch, format, tch::Device::Cpu)?;
//! // ... descriptors = net(anchors), net(positives) ...
//! # let (da, dp) = (anchors.flatten(1, -1), positives.flatten(1, -1));
//! let loss = hardest_negative_loss(&da, &dp, &LossConfig::default())?;
//! # let _ = loss;
//! # Ok::<(), porepatch::Error>(())
//! ```

pub mod net;

use tch::{Device, Kind, Tensor};

use crate::error::{Error, Result};
use crate::format::{PATCH_BYTES, PATCH_SIZE};
use crate::load::{Dataset, Normalize};
use crate::sample::{Batch, HardestConfig, HardestNegative, NegativeSide};

/// Element type and geometry of a batch tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PatchFormat {
    /// `u8 [n, 1, 64, 64]`, the stored pixels.
    U8,
    /// `f32 [n, 1, size, size]`, `size` 64 or 32 (exact 2×2 mean), then `normalize`.
    F32 {
        /// Side: 32 or 64.
        size: usize,
        /// Pixel normalization.
        normalize: Normalize,
    },
}

/// Whether `kind` is a floating-point element type.
pub(crate) fn is_float(kind: Kind) -> bool {
    matches!(
        kind,
        Kind::Half | Kind::Float | Kind::Double | Kind::BFloat16
    )
}

/// A libtorch error's message without the C++ backtrace libtorch appends.
pub(crate) fn torch_message(e: &tch::TchError) -> String {
    let text = e.to_string();
    let cut = text.find("\nException raised from").unwrap_or(text.len());
    text[..cut].trim_end().to_owned()
}

/// Wraps a libtorch error with what was being done.
pub(crate) fn torch_error(what: impl Into<String>, e: tch::TchError) -> Error {
    Error::input(what, torch_message(&e), "libtorch reported an error")
}

/// Parses a device spec: `"cpu"`, `"cuda"` (= `cuda:0`), `"cuda:N"`, `"mps"`; `None` = CUDA
/// device 0 when available, else CPU. A CUDA/MPS device that is not available is an
/// [`Error::InvalidInput`] (never a silent CPU fallback).
pub fn parse_device(spec: Option<&str>) -> Result<Device> {
    let Some(spec) = spec else {
        return Ok(Device::cuda_if_available());
    };
    let lower = spec.trim().to_ascii_lowercase();
    let cuda = |n: usize| {
        let count = tch::Cuda::device_count();
        if !tch::Cuda::is_available() || n as i64 >= count {
            Err(Error::input(
                "device",
                spec,
                format!(
                    "CUDA device {n} is not available ({count} CUDA devices visible to libtorch)"
                ),
            ))
        } else {
            Ok(Device::Cuda(n))
        }
    };
    match lower.as_str() {
        "cpu" => Ok(Device::Cpu),
        "cuda" => cuda(0),
        "mps" if tch::utils::has_mps() => Ok(Device::Mps),
        "mps" => Err(Error::input("device", spec, "MPS is not available")),
        _ => match lower.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => cuda(n),
            _ => Err(Error::input(
                "device",
                spec,
                "must be cpu, cuda, cuda:N or mps",
            )),
        },
    }
}

/// Allocates a zero-filled contiguous CPU tensor of `shape` with `T`'s kind and lets `fill`
/// overwrite its elements through a mutable slice of its storage (no staging buffer).
pub(crate) fn fill_cpu<T: tch::kind::Element>(
    shape: [i64; 4],
    fill: impl FnOnce(&mut [T]) -> Result<()>,
) -> Result<Tensor> {
    let numel = shape.iter().product::<i64>() as usize;
    let t = Tensor::f_zeros(shape, (T::KIND, Device::Cpu))
        .map_err(|e| torch_error("allocating a batch tensor", e))?;
    if numel == 0 {
        return Ok(t);
    }
    let ptr = t.data_ptr() as *mut T;
    // SAFETY: `t` was just allocated by libtorch as a zero-initialized contiguous CPU tensor of
    // `numel` elements of kind T::KIND, i.e. of Rust type T (`Element` maps kinds to their
    // layout-identical Rust types), so `ptr` is non-null, aligned and valid for reads and
    // writes of `numel` initialized T; no other handle to the storage exists while the slice
    // lives (it ends before `t` is returned or dropped).
    let slice = unsafe { std::slice::from_raw_parts_mut(ptr, numel) };
    fill(slice)?;
    Ok(t)
}

fn to_device(t: Tensor, device: Device) -> Result<Tensor> {
    if device == Device::Cpu {
        Ok(t)
    } else {
        t.f_to_device(device)
            .map_err(|e| torch_error(format!("copying a batch to {device:?}"), e))
    }
}

/// The patches `indices` (global dataset indices) as `u8 [n, 1, 64, 64]` on `device`: one
/// parallel copy from the memory map into the tensor's storage (plus one to a non-CPU device).
/// The bytes equal [`Dataset::gather`]'s. An index outside the dataset is an
/// [`Error::IndexOutOfRange`].
pub fn batch_u8(ds: &Dataset, indices: &[u32], device: Device) -> Result<Tensor> {
    let s = PATCH_SIZE as i64;
    let t = fill_cpu::<u8>([indices.len() as i64, 1, s, s], |out| {
        debug_assert_eq!(out.len(), indices.len() * PATCH_BYTES);
        ds.gather(indices, out)
    })?;
    to_device(t, device)
}

/// The patches `indices` as `f32 [n, 1, size, size]` on `device`, converted exactly as
/// [`Dataset::gather_f32`] (`size` 64 or 32 = exact 2×2 mean; `normalize`), written straight
/// into the tensor's storage.
pub fn batch_f32(
    ds: &Dataset,
    indices: &[u32],
    size: usize,
    normalize: Normalize,
    device: Device,
) -> Result<Tensor> {
    if size != PATCH_SIZE && size != PATCH_SIZE / 2 {
        return Err(Error::input("batch_f32 size", size, "must be 64 or 32"));
    }
    let s = size as i64;
    let t = fill_cpu::<f32>([indices.len() as i64, 1, s, s], |out| {
        ds.gather_f32(indices, size, normalize, out)
    })?;
    to_device(t, device)
}

/// The patches `indices` in `format` on `device` ([`batch_u8`] or [`batch_f32`]).
pub fn batch(ds: &Dataset, indices: &[u32], format: PatchFormat, device: Device) -> Result<Tensor> {
    match format {
        PatchFormat::U8 => batch_u8(ds, indices, device),
        PatchFormat::F32 { size, normalize } => batch_f32(ds, indices, size, normalize, device),
    }
}

/// A sampler [`Batch`] with k = 2 patches per label as `(anchors, positives)`, each
/// `[B, 1, S, S]`: anchors are `batch.indices[..B]`, positives `batch.indices[B..]` (row i of
/// both shows label `batch.labels[i]`). Both are views of one tensor gathered in one pass.
/// A batch whose `indices` is not exactly 2 × `labels` long is an [`Error::InvalidInput`].
pub fn from_batch(
    ds: &Dataset,
    batch: &Batch,
    format: PatchFormat,
    device: Device,
) -> Result<(Tensor, Tensor)> {
    let b = batch.labels.len();
    if batch.indices.len() != 2 * b {
        return Err(Error::input(
            "from_batch indices length",
            batch.indices.len(),
            format!("must be 2 × {b} labels (k = 2 patches per label)"),
        ));
    }
    let all = self::batch(ds, &batch.indices, format, device)?;
    let b = b as i64;
    Ok((all.narrow(0, 0, b), all.narrow(0, b, b)))
}

/// A streamed batch ([`crate::stream::StreamBatch`]) as `[n, 1, S, S]` on `device`: `u8` with
/// S = 64 or `f32` with the loader's size (one copy into the tensor's storage). For a point
/// stream with k views, `t.chunk(k, 0)` gives the k views of the batch's labels, row i of each
/// showing `batch.labels[i]`.
pub fn from_stream_batch(batch: &crate::stream::StreamBatch, device: Device) -> Result<Tensor> {
    use crate::stream::BatchData;
    let n = batch.indices.len();
    let side = |values: usize| -> Result<i64> {
        match values.checked_div(n) {
            Some(4096) => Ok(64),
            Some(1024) => Ok(32),
            _ => Err(Error::input(
                "stream batch pixels",
                format!("{values} values for {n} patches"),
                "must be 32×32 or 64×64 per patch",
            )),
        }
    };
    let t = match &batch.data {
        BatchData::U8(v) => {
            let s = side(v.len())?;
            fill_cpu::<u8>([n as i64, 1, s, s], |out| {
                out.copy_from_slice(v);
                Ok(())
            })?
        }
        BatchData::F32(v) => {
            let s = side(v.len())?;
            fill_cpu::<f32>([n as i64, 1, s, s], |out| {
                out.copy_from_slice(v);
                Ok(())
            })?
        }
    };
    to_device(t, device)
}

/// Checks that `a` and `p` are float `[B, D]` descriptor matrices of one shape with B ≥ 2 on one
/// device; returns B.
fn check_pair(what: &str, a: &Tensor, p: &Tensor) -> Result<i64> {
    let (sa, sp) = (a.size(), p.size());
    if sa.len() != 2 || sa != sp {
        return Err(Error::input(
            format!("{what}: anchor/positive shapes"),
            format!("{sa:?} / {sp:?}"),
            "must both be [B, D] and equal",
        ));
    }
    if sa[0] < 2 {
        return Err(Error::input(
            format!("{what}: batch size"),
            sa[0],
            "must be at least 2 (a negative needs another label)",
        ));
    }
    if !is_float(a.kind()) || a.kind() != p.kind() || a.device() != p.device() {
        return Err(Error::input(
            format!("{what}: anchor/positive kinds"),
            format!(
                "{:?} on {:?} / {:?} on {:?}",
                a.kind(),
                a.device(),
                p.kind(),
                p.device()
            ),
            "must be the same floating-point kind on the same device",
        ));
    }
    Ok(sa[0])
}

/// Parameters of [`hardest_negative_loss`]; the defaults are HardNet's paper setting.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossConfig {
    /// Triplet margin (HardNet 1.0, HyNet 1.2).
    pub margin: f64,
    /// Candidates closer than this are excluded as likely duplicates (HardNet 0.008).
    pub eps: f64,
    /// Also take the minimum over the column d(a_j, p_i) (HardNet's "min over row and column").
    pub anchor_swap: bool,
    /// Also consider d(a_i, a_j), j ≠ i (HyNet/SOSNet).
    pub anchor_anchor: bool,
    /// Also consider d(p_i, p_j), j ≠ i (HyNet/SOSNet).
    pub positive_positive: bool,
}

impl Default for LossConfig {
    /// Margin 1, eps 0.008, row and column, no anchor–anchor / positive–positive terms.
    fn default() -> Self {
        LossConfig {
            margin: 1.0,
            eps: 0.008,
            anchor_swap: true,
            anchor_anchor: false,
            positive_positive: false,
        }
    }
}

/// HardNet's `distance_matrix_vector`: sqrt(|x_i|² + |y_j|² − 2 x_i·y_j + 1e-6), differentiable
/// everywhere (the 1e-6 keeps the square root's gradient finite on the diagonal).
fn hardnet_distances(x: &Tensor, y: &Tensor) -> Tensor {
    let x2 = x.square().sum_dim_intlist(1, true, None::<Kind>);
    let y2 = y.square().sum_dim_intlist(1, true, None::<Kind>);
    (x2 + y2.tr() - x.matmul(&y.tr()) * 2.0 + 1e-6)
        .clamp_min(0.0)
        .sqrt()
}

/// Adds 10 to the diagonal and to entries < eps, HardNet's masking (keeps the graph finite).
fn hardnet_mask(d: &Tensor, eps: f64) -> Tensor {
    let eye = Tensor::eye(d.size()[0], (d.kind(), d.device()));
    let d = d + eye * 10.0;
    let close = d.lt(eps).to_kind(d.kind());
    d + close * 10.0
}

/// The HardNet loss: mean over i of max(0, margin + d(a_i, p_i) − d_neg(i)), d_neg(i) the
/// hardest in-batch negative (row, optionally column, anchor–anchor and positive–positive;
/// diagonal and distances < eps masked by +10 as HardNet does). `anchors`, `positives`:
/// float `[B, D]`, B ≥ 2, typically L2-normalized. Returns a differentiable scalar.
pub fn hardest_negative_loss(
    anchors: &Tensor,
    positives: &Tensor,
    config: &LossConfig,
) -> Result<Tensor> {
    check_pair("hardest_negative_loss", anchors, positives)?;
    let d = hardnet_distances(anchors, positives);
    let pos = d.diagonal(0, 0, 1);
    let masked = hardnet_mask(&d, config.eps);
    let mut neg = masked.min_dim(1, false).0;
    if config.anchor_swap {
        neg = neg.minimum(&masked.min_dim(0, false).0);
    }
    if config.anchor_anchor {
        let aa = hardnet_mask(&hardnet_distances(anchors, anchors), config.eps);
        neg = neg.minimum(&aa.min_dim(1, false).0);
    }
    if config.positive_positive {
        let pp = hardnet_mask(&hardnet_distances(positives, positives), config.eps);
        neg = neg.minimum(&pp.min_dim(1, false).0);
    }
    Ok((pos - neg + config.margin)
        .clamp_min(0.0)
        .mean(None::<Kind>))
}

/// The result of [`hardest_negatives_tensor`], one entry per anchor, on the input's device.
#[derive(Debug)]
pub struct TensorHardest {
    /// `i64 [B]`: the index j of the hardest negative.
    pub index: Tensor,
    /// `i64 [B]`: where it was found: 0 = [`NegativeSide::Positive`] (d(a_i, p_j)),
    /// 1 = [`NegativeSide::Anchor`] (d(a_j, p_i)), 2 = [`NegativeSide::AnchorAnchor`],
    /// 3 = [`NegativeSide::PositivePositive`].
    pub side: Tensor,
    /// `[B]`, the input's kind: its L2 distance.
    pub distance: Tensor,
}

impl TensorHardest {
    /// Copies the result to the CPU as the CPU sampler's [`HardestNegative`]s.
    pub fn to_negatives(&self) -> Result<Vec<HardestNegative>> {
        let conv = |e| torch_error("reading hardest negatives", e);
        let cpu = Device::Cpu;
        let index = Vec::<i64>::try_from(&self.index.to_device(cpu)).map_err(conv)?;
        let side = Vec::<i64>::try_from(&self.side.to_device(cpu)).map_err(conv)?;
        let distance = Vec::<f32>::try_from(&self.distance.to_device(cpu).to_kind(Kind::Float))
            .map_err(conv)?;
        let sides = [
            NegativeSide::Positive,
            NegativeSide::Anchor,
            NegativeSide::AnchorAnchor,
            NegativeSide::PositivePositive,
        ];
        index
            .iter()
            .zip(&side)
            .zip(&distance)
            .map(|((&j, &s), &d)| {
                let side = *sides.get(s as usize).ok_or_else(|| {
                    Error::input("hardest negative side code", s, "must be 0..=3")
                })?;
                Ok(HardestNegative {
                    index: j as u32,
                    side,
                    distance: d,
                })
            })
            .collect()
    }
}

/// In-batch hardest negatives on tensors, the same selection as the CPU
/// [`crate::sample::hardest_negatives`]: for each anchor i the smallest L2 distance among
/// d(a_i, p_j) and d(a_j, p_i) (and d(a_i, a_j), d(p_i, p_j) when enabled), j ≠ i, excluding
/// distances < `config.eps`; ties go to the smallest j, then to the side in the order Positive,
/// Anchor, AnchorAnchor, PositivePositive; an anchor without a candidate gets index −1
/// (`u32::MAX` in [`TensorHardest::to_negatives`]), side 0, distance +∞. As on the CPU, the
/// distances are sqrt(Σ (x − y)²) in f64 (inputs widened; torch's non-matmul `cdist`), so the
/// selections agree except for candidates within f64 rounding of each other. Not differentiable
/// (use [`hardest_negative_loss`] to train). `anchors`, `positives`: float `[B, D]`, B ≥ 2.
pub fn hardest_negatives_tensor(
    anchors: &Tensor,
    positives: &Tensor,
    config: &HardestConfig,
) -> Result<TensorHardest> {
    let b = check_pair("hardest_negatives_tensor", anchors, positives)?;
    if !(config.eps.is_finite() && config.eps >= 0.0) {
        return Err(Error::input(
            "hardest negatives eps",
            config.eps,
            "must be finite and ≥ 0",
        ));
    }
    let kind = anchors.kind();
    Ok(tch::no_grad(|| {
        let a = anchors.to_kind(Kind::Double);
        let p = positives.to_kind(Kind::Double);
        // compute_mode 2 = "donot_use_mm_for_euclid_dist": sums of squared differences.
        let cdist = |x: &Tensor, y: &Tensor| Tensor::cdist(x, y, 2.0, 2);
        let ap = cdist(&a, &p);
        // Sides last: [B, B, sides] flattened to [B, B·sides], so the first minimum along a
        // row is the smallest j, then the earliest side.
        let mut sides = vec![ap.shallow_clone(), ap.tr()];
        if config.anchor_anchor {
            sides.push(cdist(&a, &a));
        }
        if config.positive_positive {
            sides.push(cdist(&p, &p));
        }
        let n = sides.len() as i64;
        let all = Tensor::stack(&sides, 2).reshape([b, b * n]);
        let diagonal = Tensor::eye(b, (Kind::Bool, all.device()))
            .unsqueeze(2)
            .expand([b, b, n], false)
            .reshape([b, b * n]);
        let excluded = diagonal.logical_or(&all.lt(f64::from(config.eps)));
        let masked = all.masked_fill(&excluded, f64::INFINITY);
        let (distance, flat) = masked.min_dim(1, false);
        let none = distance.isinf();
        TensorHardest {
            index: flat.floor_divide_scalar(n).masked_fill(&none, -1),
            side: flat.remainder(n).masked_fill(&none, 0),
            distance: distance.to_kind(kind),
        }
    }))
}
