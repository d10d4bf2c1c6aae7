//! `porepatch._native.Dataset`: an opened version, its patches borrowed from the memory map.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use numpy::ndarray::{ArrayView2, Dimension, Ix3, Ix4};
use numpy::{
    Element, PyArray, PyArray1, PyArray2, PyArray3, PyArray4, PyArrayMethods, PyReadonlyArray1,
    PyUntypedArrayMethods,
};
use porepatch::format::shard::ShardColumns;
use porepatch::format::{Split, TableKind, PATCH_BYTES, PATCH_SIZE};
use porepatch::{Normalize, Store, StoreOptions};
use pyo3::exceptions::{PyIndexError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use crate::errors::IntoPy;

/// Keeps one shard's read-only memory map alive: the base object of every array borrowing
/// pixels from it (so an array outlives the `Dataset` it came from).
#[pyclass(frozen, module = "porepatch._native")]
pub struct ShardPixels {
    columns: ShardColumns,
}

/// An opened version (see `porepatch.Dataset`).
#[pyclass(frozen, module = "porepatch._native")]
pub struct Dataset {
    inner: Arc<porepatch::Dataset>,
    /// One owner per shard, made on its first borrowed patch.
    owners: Vec<OnceLock<Py<ShardPixels>>>,
}

/// Opens version `reference` (a ref name or a version id) of the store at `store` (a path or
/// a store URL) with the store `settings` (as the CLI's `--store-option KEY=VALUE`), reading a
/// remote store through `cache_dir` (at most `cache_limit`, e.g. "2g" or a byte count).
#[pyfunction]
#[pyo3(signature = (store, reference, cache_dir=None, cache_limit=None, settings=Vec::new()))]
pub fn open(
    py: Python<'_>,
    store: &str,
    reference: &str,
    cache_dir: Option<PathBuf>,
    cache_limit: Option<&str>,
    settings: Vec<(String, String)>,
) -> PyResult<Dataset> {
    let mut options = StoreOptions::default();
    for (key, value) in settings {
        options = options.setting(key, value);
    }
    if let Some(dir) = cache_dir {
        options = options.cache_dir(dir);
    }
    if let Some(limit) = cache_limit {
        options = options.cache_limit(Some(porepatch::store::parse_bytes(limit).py_err(py)?));
    }
    let ds = crate::pool::detach(py, || {
        let store = Store::open_with(store, &options)?;
        porepatch::Dataset::open(&store, reference)
    })
    .py_err(py)?;
    let owners = (0..ds.num_shards()).map(|_| OnceLock::new()).collect();
    Ok(Dataset {
        inner: Arc::new(ds),
        owners,
    })
}

/// Indices as numpy gives them: uint32 as is, anything else converted to int64 by the
/// Python layer and checked here.
#[derive(FromPyObject)]
pub enum Indices<'py> {
    /// Already dataset indices.
    U32(PyReadonlyArray1<'py, u32>),
    /// Python's default integer type.
    I64(PyReadonlyArray1<'py, i64>),
}

impl Indices<'_> {
    /// The indices as u32, each checked against `len` (an `IndexError` naming the first bad one).
    fn to_u32(&self, len: usize) -> PyResult<Vec<u32>> {
        let bad =
            |v: i64| PyIndexError::new_err(format!("index {v} out of range for {len} patches"));
        match self {
            Indices::U32(a) => {
                let v = a.as_array().to_vec();
                match v.iter().find(|&&i| i as usize >= len) {
                    Some(&i) => Err(bad(i64::from(i))),
                    None => Ok(v),
                }
            }
            Indices::I64(a) => a
                .as_array()
                .iter()
                .map(|&i| match usize::try_from(i) {
                    Ok(u) if u < len => Ok(u as u32),
                    _ => Err(bad(i)),
                })
                .collect(),
        }
    }
}

pub(crate) fn normalize_of(name: &str) -> PyResult<Normalize> {
    match name {
        "per_patch" => Ok(Normalize::PerPatch),
        "unit" => Ok(Normalize::Unit),
        "none" => Ok(Normalize::None),
        _ => Err(PyValueError::new_err(format!(
            "normalize = {name:?}: must be \"per_patch\", \"unit\" or \"none\""
        ))),
    }
}

/// `out`'s shape must be `want` (C-contiguous: checked when its slice is taken).
fn check_shape(out: &Bound<'_, numpy::PyUntypedArray>, want: &[usize]) -> PyResult<()> {
    if out.shape() == want {
        Ok(())
    } else {
        Err(PyValueError::new_err(format!(
            "out has shape {:?}, must be {want:?}",
            out.shape()
        )))
    }
}

/// `out` (checked to have `shape`; C-contiguous, checked when its slice is taken) or a new
/// array of `shape`, filled by `fill` with the GIL released.
fn fill_out<'py, T, D>(
    py: Python<'py>,
    out: Option<Bound<'py, PyArray<T, D>>>,
    shape: D,
    fill: impl FnOnce(&mut [T]) -> porepatch::Result<()> + Send,
) -> PyResult<Bound<'py, PyArray<T, D>>>
where
    T: Element + Send,
    D: Dimension,
{
    let out = match out {
        Some(out) => {
            check_shape(out.as_untyped(), shape.slice())?;
            out
        }
        None => PyArray::zeros(py, shape, false),
    };
    {
        let mut rw = out.try_readwrite()?;
        let slice = rw.as_slice_mut()?;
        crate::pool::detach(py, || fill(slice)).py_err(py)?;
    }
    Ok(out)
}

fn read_only(array: &Bound<'_, PyAny>) -> PyResult<()> {
    let kwargs = PyDict::new(array.py());
    kwargs.set_item("write", false)?;
    array.call_method("setflags", (), Some(&kwargs))?;
    Ok(())
}

impl Dataset {
    /// The Rust dataset.
    pub(crate) fn inner(&self) -> &porepatch::Dataset {
        &self.inner
    }

    /// The Rust dataset, shared.
    pub(crate) fn shared(&self) -> Arc<porepatch::Dataset> {
        Arc::clone(&self.inner)
    }

    /// `i` as an index (negative from the end), or an `IndexError`.
    fn index(&self, i: i64) -> PyResult<usize> {
        let len = self.inner.len();
        let at = if i < 0 { i + len as i64 } else { i };
        usize::try_from(at)
            .ok()
            .filter(|&u| u < len)
            .ok_or_else(|| {
                PyIndexError::new_err(format!("index {i} out of range for {len} patches"))
            })
    }

    /// The owner of shard `s`'s mapping (mapping it, with the GIL released, on first use).
    fn owner(&self, py: Python<'_>, s: usize) -> PyResult<Py<ShardPixels>> {
        if let Some(owner) = self.owners[s].get() {
            return Ok(owner.clone_ref(py));
        }
        let ds = &self.inner;
        let columns = crate::pool::detach(py, || ds.kept_shard(s)).py_err(py)?;
        let made = Py::new(py, ShardPixels { columns })?;
        // A racing thread may have set it first: either owner maps the same shard.
        let _ = self.owners[s].set(made);
        Ok(self.owners[s].get().expect("set above").clone_ref(py))
    }
}

#[pymethods]
impl Dataset {
    fn __len__(&self) -> usize {
        self.inner.len()
    }

    /// Patch `i` as a read-only (64, 64) uint8 array borrowing the shard's memory map.
    fn patch<'py>(&self, py: Python<'py>, i: i64) -> PyResult<Bound<'py, PyArray2<u8>>> {
        let index = self.index(i)?;
        let ds = &self.inner;
        let s = ds.shard_of(index).py_err(py)?;
        let row = index - ds.shard_range(s).py_err(py)?.start as usize;
        let owner = self.owner(py, s)?;
        let pixels: &[u8; PATCH_BYTES] = owner.get().columns.pixels_of(row);
        let view = ArrayView2::from_shape((PATCH_SIZE, PATCH_SIZE), &pixels[..])
            .expect("4096 bytes are 64 × 64");
        // SAFETY: the view borrows the shard's memory map, which `owner` — the array's base
        // object, referenced by it — keeps mapped for the array's whole life; the mapping is
        // never written or unmapped meanwhile, and the array is made read-only before Python
        // can reach it (writes would fault on the read-only mapping).
        let base = owner.clone_ref(py).into_bound(py).into_any();
        let array = unsafe { PyArray2::borrow_from_array(&view, base) };
        read_only(array.as_any())?;
        Ok(array)
    }

    /// Patches `indices` into `out` (n, 64, 64) uint8, or a new array.
    #[pyo3(signature = (indices, out=None))]
    fn gather<'py>(
        &self,
        py: Python<'py>,
        indices: Indices<'py>,
        out: Option<Bound<'py, PyArray3<u8>>>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let idx = indices.to_u32(self.inner.len())?;
        let shape = Ix3(idx.len(), PATCH_SIZE, PATCH_SIZE);
        let ds = &self.inner;
        fill_out(py, out, shape, |slice| ds.gather(&idx, slice))
    }

    /// Patches `indices` as (n, 1, size, size) float32 into `out`, or a new array.
    #[pyo3(signature = (indices, size=32, normalize="per_patch", out=None))]
    fn gather_f32<'py>(
        &self,
        py: Python<'py>,
        indices: Indices<'py>,
        size: usize,
        normalize: &str,
        out: Option<Bound<'py, PyArray4<f32>>>,
    ) -> PyResult<Bound<'py, PyArray4<f32>>> {
        let normalize = normalize_of(normalize)?;
        if size != 32 && size != 64 {
            return Err(PyValueError::new_err(format!(
                "size = {size}: must be 32 or 64"
            )));
        }
        let idx = indices.to_u32(self.inner.len())?;
        let shape = Ix4(idx.len(), 1, size, size);
        let ds = &self.inner;
        fill_out(py, out, shape, |slice| {
            ds.gather_f32(&idx, size, normalize, slice)
        })
    }

    /// The label (3D point) of every patch, uint32.
    fn labels<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<u32>>> {
        let labels = self.inner.labels_in(0..self.inner.len()).py_err(py)?;
        Ok(PyArray1::from_vec(py, labels))
    }

    /// The number of labels.
    fn num_labels(&self) -> usize {
        self.inner.num_labels()
    }

    /// The patches of `label`, uint32 (one contiguous range).
    fn patches_of<'py>(&self, py: Python<'py>, label: u32) -> PyResult<Bound<'py, PyArray1<u32>>> {
        let range = self.inner.patches_of(label).map_err(|e| match e {
            porepatch::Error::IndexOutOfRange { index, len } => {
                PyIndexError::new_err(format!("label {index} out of range for {len} labels"))
            }
            e => crate::errors::to_py(py, e),
        })?;
        Ok(PyArray1::from_iter(py, range))
    }

    /// The patches of split `name` ("train", "test", "holdout" or "all"), uint32.
    fn split<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyArray1<u32>>> {
        let view = match name {
            "all" => self.inner.all(),
            _ => match Split::parse(name) {
                Some(split) => self.inner.split(split),
                None => {
                    return Err(PyValueError::new_err(format!(
                        "split {name:?}: must be \"train\", \"test\", \"holdout\" or \"all\""
                    )))
                }
            },
        };
        Ok(PyArray1::from_iter(py, view.indices()))
    }

    /// The verification pairs (`hard`: the mined ones, `None` when the version has none) as
    /// (patch_a, patch_b, is_match) arrays.
    #[allow(clippy::type_complexity)]
    #[pyo3(signature = (hard=false))]
    fn pairs<'py>(
        &self,
        py: Python<'py>,
        hard: bool,
    ) -> PyResult<
        Option<(
            Bound<'py, PyArray1<u32>>,
            Bound<'py, PyArray1<u32>>,
            Bound<'py, PyArray1<bool>>,
        )>,
    > {
        let ds = &self.inner;
        let rows = if hard {
            crate::pool::detach(py, || ds.pairs_hard()).py_err(py)?
        } else {
            Some(crate::pool::detach(py, || ds.pairs()).py_err(py)?)
        };
        Ok(rows.map(|rows| {
            (
                PyArray1::from_iter(py, rows.iter().map(|p| p.patch_a)),
                PyArray1::from_iter(py, rows.iter().map(|p| p.patch_b)),
                PyArray1::from_iter(py, rows.iter().map(|p| p.is_match)),
            )
        }))
    }

    /// Table `name`'s Parquet object, hash-verified (`None`: the version has no such table).
    fn table_bytes<'py>(
        &self,
        py: Python<'py>,
        name: &str,
    ) -> PyResult<Option<Bound<'py, PyBytes>>> {
        let Some(kind) = TableKind::ALL.into_iter().find(|k| k.name() == name) else {
            let names: Vec<&str> = TableKind::ALL.iter().map(|k| k.name()).collect();
            return Err(PyValueError::new_err(format!(
                "table {name:?}: must be one of {names:?}"
            )));
        };
        let ds = &self.inner;
        let bytes = crate::pool::detach(py, || ds.table_bytes(kind)).py_err(py)?;
        Ok(bytes.map(|b| PyBytes::new(py, &b)))
    }

    /// The manifest as canonical JSON (RFC 8785).
    fn manifest_json(&self, py: Python<'_>) -> PyResult<String> {
        let bytes = self.inner.manifest().to_canonical_json().py_err(py)?;
        // Canonical JSON is UTF-8 by construction.
        Ok(String::from_utf8(bytes).expect("canonical JSON is UTF-8"))
    }

    /// The version id (hex).
    #[getter]
    fn id(&self) -> String {
        self.inner.id().to_hex()
    }

    /// The number of shards.
    #[getter]
    fn num_shards(&self) -> usize {
        self.inner.num_shards()
    }
}
