//! `porepatch._native.Stream`: one consumer's share of a stream (SPEC.md §9) — a rank, or one
//! loader worker of a rank — yielding its batches from the Rust pipeline.

use std::sync::Mutex;

use numpy::ndarray::{ArrayViewMut, Dimension, Ix3, Ix4};
use numpy::{Element, PyArray, PyArray1};
use porepatch::format::PATCH_SIZE;
use porepatch::stream::{
    BatchData, Decode, LoaderOptions, Recycler, StreamBatch, StreamLoader, StreamOptions,
    StreamState, Topology,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::dataset::{normalize_of, Dataset};
use crate::errors::IntoPy;

/// A batch as Python receives it: `(epoch, step, labels, indices, pixels, state)`, `state`
/// the consumer's resume state (JSON) once it has taken this batch.
type PyBatch<'py> = (
    u64,
    u64,
    Bound<'py, PyArray1<u32>>,
    Bound<'py, PyArray1<u32>>,
    Bound<'py, PyAny>,
    String,
);

/// One consumer's stream of batches (see `porepatch.torch.StreamingPatchDataset`).
#[pyclass(frozen, module = "porepatch._native")]
pub struct Stream {
    loader: Mutex<StreamLoader>,
    recycler: Recycler,
    decode: Decode,
}

/// Owns one batch's pixel buffer: the base object of the array Python receives. When the
/// array (and every tensor sharing it) is gone, the buffer goes back to the loader, whose
/// decoder fills it again instead of allocating and zeroing a new one per batch.
#[pyclass(frozen, module = "porepatch._native")]
pub struct BatchPixels {
    data: Mutex<Option<BatchData>>,
    recycler: Recycler,
}

impl Drop for BatchPixels {
    fn drop(&mut self) {
        if let Some(data) = self.data.get_mut().ok().and_then(Option::take) {
            self.recycler.give(data);
        }
    }
}

/// `state` (JSON) checked against the dataset's version and `options` (JSON): a state saved by
/// another stream is refused, naming what differs.
fn parse(py: Python<'_>, dataset: &Dataset, state: &str, options: &str) -> PyResult<StreamState> {
    let options: StreamOptions = serde_json::from_str(options)
        .map_err(|e| PyValueError::new_err(format!("stream options {options}: {e}")))?;
    options.check().py_err(py)?;
    let state = StreamState::from_json(state).py_err(py)?;
    state.check(&dataset.inner().id(), &options).py_err(py)?;
    Ok(state)
}

/// Checks `state` as [`Stream`] would (an `InputError` saying what differs).
#[pyfunction]
pub fn check_stream_state(
    py: Python<'_>,
    dataset: &Dataset,
    state: &str,
    options: &str,
) -> PyResult<()> {
    parse(py, dataset, state, options).map(|_| ())
}

fn decode_of(dtype: &str, size: usize, normalize: &str) -> PyResult<Decode> {
    match dtype {
        "uint8" => Ok(Decode::U8),
        "float32" if size == 32 || size == 64 => Ok(Decode::F32 {
            size,
            normalize: normalize_of(normalize)?,
        }),
        "float32" => Err(PyValueError::new_err(format!(
            "size = {size}: must be 32 or 64"
        ))),
        _ => Err(PyValueError::new_err(format!(
            "dtype = {dtype:?}: must be \"float32\" or \"uint8\""
        ))),
    }
}

/// `v` as a writable numpy array of `shape`, no copy: its base object owns `v` (as `wrap(v)`)
/// and hands it back to `recycler` when the array and every view of it are freed.
fn owned_array<'py, T: Element, D: Dimension>(
    py: Python<'py>,
    mut v: Vec<T>,
    shape: D,
    wrap: fn(Vec<T>) -> BatchData,
    recycler: &Recycler,
) -> PyResult<Bound<'py, PyAny>> {
    if v.len() != shape.size() {
        return Err(PyRuntimeError::new_err(format!(
            "stream batch of {} values for shape {:?}",
            v.len(),
            shape.slice()
        )));
    }
    // The heap buffer stays where it is when `v` moves into the owner.
    let ptr = v.as_mut_ptr();
    let owner = Bound::new(
        py,
        BatchPixels {
            data: Mutex::new(Some(wrap(v))),
            recycler: recycler.clone(),
        },
    )?;
    // SAFETY: `ptr` is the start of the owner's buffer, whose length is the shape's element
    // count (checked above). The owner — the array's base object — keeps the buffer, unmoved
    // and untouched by Rust, until the array and every view of it are freed; only then does
    // its Drop hand the buffer back. The view is made from the raw pointer, so no Rust
    // reference aliases what Python may write.
    let array = unsafe {
        let view = ArrayViewMut::from_shape_ptr(shape, ptr);
        PyArray::borrow_from_array(&view, owner.into_any())
    };
    Ok(array.into_any())
}

impl Stream {
    /// The batch's pixels, no copy: (n, 1, s, s) float32 or (n, 64, 64) uint8.
    fn pixels<'py>(
        &self,
        py: Python<'py>,
        data: BatchData,
        n: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        match (data, self.decode) {
            (BatchData::F32(v), Decode::F32 { size, .. }) => {
                owned_array(py, v, Ix4(n, 1, size, size), BatchData::F32, &self.recycler)
            }
            (BatchData::U8(v), Decode::U8) => owned_array(
                py,
                v,
                Ix3(n, PATCH_SIZE, PATCH_SIZE),
                BatchData::U8,
                &self.recycler,
            ),
            // The loader delivers what it was asked for.
            _ => Err(PyRuntimeError::new_err("stream batch of the wrong kind")),
        }
    }

    fn with<T>(&self, f: impl FnOnce(&mut StreamLoader) -> T) -> PyResult<T> {
        let mut loader = self
            .loader
            .lock()
            .map_err(|_| PyRuntimeError::new_err("stream used after a panic"))?;
        Ok(f(&mut loader))
    }
}

#[pymethods]
impl Stream {
    /// Rank `rank` of `world_size` (worker `worker` of `workers`, or every step when `None`)
    /// from `state`, which must belong to `options` (both JSON, as SPEC.md §9 states them).
    #[new]
    #[pyo3(signature = (dataset, state, options, *, world_size=1, rank=0, workers=1, worker=None, batch_size=1024, dtype="float32", size=32, normalize="per_patch", prefetch=2))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        dataset: &Dataset,
        state: &str,
        options: &str,
        world_size: u32,
        rank: u32,
        workers: u32,
        worker: Option<u32>,
        batch_size: u32,
        dtype: &str,
        size: usize,
        normalize: &str,
        prefetch: usize,
    ) -> PyResult<Self> {
        let state = parse(py, dataset, state, options)?;
        let decode = decode_of(dtype, size, normalize)?;
        let mut settings = LoaderOptions::default();
        settings.decode = decode;
        settings.prefetch = prefetch;
        let topology = Topology {
            world_size,
            workers,
            batch_size,
        };
        let ds = dataset.shared();
        let mut loader = py
            .detach(|| StreamLoader::resume(ds, &state, topology, rank, settings))
            .py_err(py)?;
        if let Some(w) = worker {
            loader = loader.for_worker(w).py_err(py)?;
        }
        if let Some(pool) = crate::pool::pool() {
            loader = loader.on_pool(pool);
        }
        Ok(Stream {
            recycler: loader.recycler(),
            loader: Mutex::new(loader),
            decode,
        })
    }

    /// Steps every rank runs in this epoch from the state's position (S).
    #[getter]
    fn steps(&self) -> PyResult<u64> {
        self.with(|l| l.plan().steps())
    }

    /// The consumer's resume state (JSON) after the batches taken so far.
    fn state(&self) -> PyResult<String> {
        self.with(|l| l.state().to_json())
    }

    /// The next batch, or `None` at the end of this share of the epoch (the GIL is released
    /// while it waits).
    fn next<'py>(&self, py: Python<'py>) -> PyResult<Option<PyBatch<'py>>> {
        let taken: Option<(porepatch::Result<StreamBatch>, String)> =
            py.detach(|| self.with(|l| l.next().map(|b| (b, l.state().to_json()))))?;
        let Some((batch, state)) = taken else {
            return Ok(None);
        };
        let b = batch.py_err(py)?;
        let n = b.indices.len();
        let pixels = self.pixels(py, b.data, n)?;
        Ok(Some((
            b.epoch,
            b.step,
            PyArray1::from_vec(py, b.labels),
            PyArray1::from_vec(py, b.indices),
            pixels,
            state,
        )))
    }
}
