//! `porepatch._native` metric functions: the Rust evaluator's FPR at recall, ROC AUC and
//! average precision (SPEC.md §8), on numpy arrays.

use numpy::{PyReadonlyArray1, PyUntypedArrayMethods};
use porepatch::eval::metrics::{self, Compat};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::errors::IntoPy;

/// The two columns as slices (C-contiguous: the Python layer makes them so).
fn columns<'a>(
    distances: &'a PyReadonlyArray1<'_, f32>,
    is_match: &'a PyReadonlyArray1<'_, bool>,
) -> PyResult<(&'a [f32], &'a [bool])> {
    if distances.len() != is_match.len() {
        return Err(PyValueError::new_err(format!(
            "{} distances but {} is_match values",
            distances.len(),
            is_match.len()
        )));
    }
    Ok((distances.as_slice()?, is_match.as_slice()?))
}

/// FPR at `recall` (`compat` "exact", "hardnet" or "hynet", SPEC.md §8.1–8.3).
#[pyfunction]
pub fn fpr_at_recall(
    py: Python<'_>,
    distances: PyReadonlyArray1<'_, f32>,
    is_match: PyReadonlyArray1<'_, bool>,
    recall: f64,
    compat: &str,
) -> PyResult<f64> {
    let compat = match compat {
        "exact" => Compat::Exact,
        "hardnet" => Compat::HardNet,
        "hynet" => Compat::HyNet,
        _ => {
            return Err(PyValueError::new_err(format!(
                "compat = {compat:?}: must be \"exact\", \"hardnet\" or \"hynet\""
            )))
        }
    };
    let (d, m) = columns(&distances, &is_match)?;
    metrics::fpr_at_recall(d, m, recall, compat).py_err(py)
}

/// ROC AUC (ties count one half).
#[pyfunction]
pub fn roc_auc(
    py: Python<'_>,
    distances: PyReadonlyArray1<'_, f32>,
    is_match: PyReadonlyArray1<'_, bool>,
) -> PyResult<f64> {
    let (d, m) = columns(&distances, &is_match)?;
    metrics::roc_auc(d, m).py_err(py)
}

/// Average precision (scikit-learn's definition).
#[pyfunction]
pub fn average_precision(
    py: Python<'_>,
    distances: PyReadonlyArray1<'_, f32>,
    is_match: PyReadonlyArray1<'_, bool>,
) -> PyResult<f64> {
    let (d, m) = columns(&distances, &is_match)?;
    metrics::average_precision(d, m).py_err(py)
}

/// L2 distances between rows `a[i]` and `b[i]` of `descriptors` (n × d float32), summed in
/// coordinate order as the Rust evaluator does (so the metrics equal `porepatch eval`'s).
#[pyfunction]
pub fn l2_distances<'py>(
    py: Python<'py>,
    descriptors: numpy::PyReadonlyArray2<'py, f32>,
    a: PyReadonlyArray1<'py, u32>,
    b: PyReadonlyArray1<'py, u32>,
) -> PyResult<Bound<'py, numpy::PyArray1<f32>>> {
    let (rows, dim) = (descriptors.shape()[0], descriptors.shape()[1]);
    let (a, b) = (a.as_slice()?, b.as_slice()?);
    if a.len() != b.len() {
        return Err(PyValueError::new_err(format!(
            "{} rows a but {} rows b",
            a.len(),
            b.len()
        )));
    }
    if let Some(&bad) = a.iter().chain(b).find(|&&i| i as usize >= rows) {
        return Err(pyo3::exceptions::PyIndexError::new_err(format!(
            "row {bad} out of range for {rows} descriptors"
        )));
    }
    let d = descriptors.as_slice()?;
    let out = crate::pool::detach(py, || porepatch::eval::l2_distances(d, dim, a, b));
    Ok(numpy::PyArray1::from_vec(py, out))
}
