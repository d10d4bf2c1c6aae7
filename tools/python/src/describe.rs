//! `porepatch._native.describe`: the built-in descriptors (`raw`, `sift`, `rootsift`, `psift`,
//! `psift-m3`) on numpy patches.

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods};
use porepatch::describe::{open, ModelOptions};
use porepatch::format::PATCH_SIZE;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use rayon::prelude::*;

use crate::errors::IntoPy;

/// Patches per parallel task: large enough to amortize a descriptor's scratch buffers.
const CHUNK: usize = 256;

/// Describes (n, 64, 64) uint8 patches (C-contiguous) with built-in descriptor `name`:
/// (n, dim) float32, in parallel with the GIL released.
#[pyfunction]
pub fn describe<'py>(
    py: Python<'py>,
    patches: PyReadonlyArray3<'py, u8>,
    name: &str,
) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
    let shape = patches.shape();
    if shape[1] != PATCH_SIZE || shape[2] != PATCH_SIZE {
        return Err(PyValueError::new_err(format!(
            "patches have shape {shape:?}: must be (n, {PATCH_SIZE}, {PATCH_SIZE})"
        )));
    }
    if name.to_ascii_lowercase().ends_with(".pt") {
        return Err(PyValueError::new_err(format!(
            "descriptor {name:?}: only the built-in descriptors run here (a TorchScript model \
             runs in torch directly)"
        )));
    }
    let descriptor = open(name, &ModelOptions::default()).py_err(py)?;
    let (n, dim) = (shape[0], descriptor.dim());
    let pixels = patches.as_slice()?;
    let patch_bytes = PATCH_SIZE * PATCH_SIZE;
    let mut out = vec![0f32; n * dim];
    crate::pool::detach(py, || {
        out.par_chunks_mut(CHUNK * dim)
            .zip(pixels.par_chunks(CHUNK * patch_bytes))
            .try_for_each(|(o, p)| descriptor.describe(p, o))
    })
    .py_err(py)?;
    PyArray1::from_vec(py, out).reshape([n, dim])
}
