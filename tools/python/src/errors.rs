//! Rust errors as the Python exceptions of `porepatch._errors` (a hierarchy under
//! `porepatch.Error` that also derives from the matching built-ins: `NotFoundError` is a
//! `LookupError`, `InputError` a `ValueError`, `StoreError` an `OSError`).

use porepatch::Error;
use pyo3::exceptions::{PyIndexError, PyRuntimeError};
use pyo3::prelude::*;
use pyo3::types::PyType;

/// The `porepatch._errors` class for `e` (an index out of range is Python's `IndexError`, so
/// that iteration and `except IndexError` work as for any sequence).
fn class_name(e: &Error) -> Option<&'static str> {
    Some(match e {
        Error::IndexOutOfRange { .. } => return None,
        Error::RefNotFound { .. } | Error::ObjectMissing { .. } => "NotFoundError",
        Error::InvalidName { .. } | Error::InvalidInput { .. } | Error::Unsupported { .. } => {
            "InputError"
        }
        Error::Io { .. }
        | Error::Remote { .. }
        | Error::RefConflict { .. }
        | Error::StoreBusy { .. }
        | Error::Encode { .. } => "StoreError",
        // Everything else says a file or object broke a rule of the format.
        _ => "IntegrityError",
    })
}

/// The message: the error and each of its sources, as the CLI prints them.
fn message(e: &Error) -> String {
    let mut text = e.to_string();
    let mut source = std::error::Error::source(e);
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// `e` as a Python exception.
pub fn to_py(py: Python<'_>, e: Error) -> PyErr {
    let text = message(&e);
    let Some(name) = class_name(&e) else {
        return PyIndexError::new_err(text);
    };
    let class = py
        .import("porepatch._errors")
        .and_then(|m| m.getattr(name))
        .and_then(|c| c.cast_into::<PyType>().map_err(PyErr::from));
    match class {
        Ok(class) => PyErr::from_type(class, text),
        // The package is broken (its Python half missing): still say what failed.
        Err(_) => PyRuntimeError::new_err(text),
    }
}

/// `Result` → `PyResult`, for `?` in the bindings.
pub trait IntoPy<T> {
    /// Converts the error, if any.
    fn py_err(self, py: Python<'_>) -> PyResult<T>;
}

impl<T> IntoPy<T> for porepatch::Result<T> {
    fn py_err(self, py: Python<'_>) -> PyResult<T> {
        self.map_err(|e| to_py(py, e))
    }
}
