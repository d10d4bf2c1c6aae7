//! `porepatch._native`: the Rust core of the `porepatch` Python package (see
//! `python/porepatch/__init__.py` for the documented, typed API built on it).
//!
//! Everything here is a thin layer over the `porepatch` crate: errors become the Python
//! exceptions of `porepatch._errors` with the Rust message; pixels are borrowed from the
//! memory map (no copy) or gathered with the GIL released.

mod dataset;
mod describe;
mod errors;
mod metrics;
mod pool;
mod sampler;
mod stream;

use pyo3::prelude::*;

/// The native module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<dataset::Dataset>()?;
    m.add_class::<dataset::ShardPixels>()?;
    m.add_class::<sampler::PointBatchSampler>()?;
    m.add_class::<stream::Stream>()?;
    m.add_class::<stream::BatchPixels>()?;
    m.add_function(wrap_pyfunction!(stream::check_stream_state, m)?)?;
    m.add_function(wrap_pyfunction!(dataset::open, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::fpr_at_recall, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::roc_auc, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::average_precision, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::l2_distances, m)?)?;
    m.add_function(wrap_pyfunction!(describe::describe, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
