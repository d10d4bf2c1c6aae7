//! `porepatch._native.PointBatchSampler`: the Rust HardNet/HyNet point-batch sampler.

use numpy::{PyArray1, PyArray2};
use porepatch::format::Split;
use porepatch::sample::{PointBatchSampler as Sampler, SamplerConfig, SamplerMode};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::dataset::Dataset;
use crate::errors::IntoPy;

/// Deterministic, rank-partitioned point batches of a dataset's split (see
/// `porepatch.torch.PointBatchSampler`).
#[pyclass(frozen, module = "porepatch._native")]
pub struct PointBatchSampler {
    inner: Sampler,
}

fn mode_of(name: &str) -> PyResult<SamplerMode> {
    match name {
        "hynet" => Ok(SamplerMode::HyNet),
        "hardnet" => Ok(SamplerMode::HardNet),
        _ => Err(PyValueError::new_err(format!(
            "mode = {name:?}: must be \"hynet\" (each patch once per epoch) or \"hardnet\""
        ))),
    }
}

#[pymethods]
impl PointBatchSampler {
    /// `batch_size` distinct points per batch and rank, `views` patches each (distinct
    /// images), over the subjects of `split` ("train", "test", "holdout" or "all").
    #[new]
    #[pyo3(signature = (dataset, split="train", batch_size=512, views=2, mode="hynet", seed=0, rank=0, world_size=1))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        dataset: &Dataset,
        split: &str,
        batch_size: usize,
        views: usize,
        mode: &str,
        seed: u64,
        rank: usize,
        world_size: usize,
    ) -> PyResult<Self> {
        let config = SamplerConfig {
            labels_per_batch: batch_size,
            patches_per_label: views,
            mode: mode_of(mode)?,
            seed,
            rank,
            world_size,
            ..SamplerConfig::default()
        };
        let ds = dataset.inner();
        let split = match split {
            "all" => None,
            name => Some(Split::parse(name).ok_or_else(|| {
                PyValueError::new_err(format!(
                    "split {name:?}: must be \"train\", \"test\", \"holdout\" or \"all\""
                ))
            })?),
        };
        let inner = crate::pool::detach(py, || {
            let view = match split {
                Some(s) => ds.split(s),
                None => ds.all(),
            };
            Sampler::new(&view, config)
        })
        .py_err(py)?;
        Ok(PointBatchSampler { inner })
    }

    /// Batches per epoch (the same on every rank).
    fn __len__(&self) -> usize {
        self.inner.batches_per_epoch()
    }

    /// Batch `step` of `epoch`: its `views × batch_size` dataset indices, patch-major (the
    /// j-th view of every point, then the next view), and its `batch_size` labels (points);
    /// both uint32.
    #[allow(clippy::type_complexity)]
    fn batch<'py>(
        &self,
        py: Python<'py>,
        epoch: u64,
        step: usize,
    ) -> PyResult<(Bound<'py, PyArray1<u32>>, Bound<'py, PyArray1<u32>>)> {
        let batch = self.inner.batch(epoch, step).py_err(py)?;
        Ok((
            PyArray1::from_vec(py, batch.indices),
            PyArray1::from_vec(py, batch.labels),
        ))
    }

    /// Every batch of `epoch` as a (batches, views × batch_size) uint32 array.
    fn epoch<'py>(&self, py: Python<'py>, epoch: u64) -> PyResult<Bound<'py, PyArray2<u32>>> {
        let sampler = &self.inner;
        let rows: Vec<Vec<u32>> = crate::pool::detach(py, || {
            sampler
                .epoch(epoch)
                .map(|b| b.map(|b| b.indices))
                .collect::<porepatch::Result<_>>()
        })
        .py_err(py)?;
        PyArray2::from_vec2(py, &rows).map_err(|e| PyValueError::new_err(e.to_string()))
    }
}
