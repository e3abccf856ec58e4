//! The exception hierarchy and the one mapping from Rust errors to Python exceptions.
//!
//! `ClfdError` is the root; `InvalidInputError` is also a `ValueError`, and `DataError` also an
//! `OSError` and a `ValueError` (as `io.UnsupportedOperation` is both), so callers can catch
//! the library's class or Python's usual ones: code that caught the `ValueError`s the Python
//! layer raised for corrupt files before it raised `DataError` still catches them. The classes
//! are made with `type(...)` at import because pyo3's `create_exception!` takes one base.

use pyo3::exceptions::{PyException, PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyTuple, PyType};

static CLFD_ERROR: PyOnceLock<Py<PyType>> = PyOnceLock::new();
static INVALID_INPUT_ERROR: PyOnceLock<Py<PyType>> = PyOnceLock::new();
static DATA_ERROR: PyOnceLock<Py<PyType>> = PyOnceLock::new();

fn new_class<'py>(
    py: Python<'py>,
    name: &str,
    doc: &str,
    bases: Vec<Bound<'py, PyType>>,
) -> PyResult<Bound<'py, PyType>> {
    let namespace = PyDict::new(py);
    namespace.set_item("__doc__", doc)?;
    namespace.set_item("__module__", "clfd")?;
    let class = py
        .get_type::<PyType>()
        .call1((name, PyTuple::new(py, bases)?, namespace))?;
    Ok(class.cast_into::<PyType>()?)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    let root = new_class(
        py,
        "ClfdError",
        "Root of every error raised by clfd.",
        vec![py.get_type::<PyException>()],
    )?;
    let invalid = new_class(
        py,
        "InvalidInputError",
        "An argument has the wrong shape, type or value; the message names it.",
        vec![root.clone(), py.get_type::<PyValueError>()],
    )?;
    let data = new_class(
        py,
        "DataError",
        "A file is missing, truncated or corrupt; the message names it.",
        vec![
            root.clone(),
            py.get_type::<PyOSError>(),
            py.get_type::<PyValueError>(),
        ],
    )?;
    m.add("ClfdError", &root)?;
    m.add("InvalidInputError", &invalid)?;
    m.add("DataError", &data)?;
    let _ = CLFD_ERROR.set(py, root.unbind());
    let _ = INVALID_INPUT_ERROR.set(py, invalid.unbind());
    let _ = DATA_ERROR.set(py, data.unbind());
    Ok(())
}

fn raise(py: Python<'_>, class: &PyOnceLock<Py<PyType>>, message: String) -> PyErr {
    match class.get(py) {
        Some(class) => PyErr::from_type(class.bind(py).clone(), message),
        None => PyException::new_err(message),
    }
}

/// Bad input from the caller: becomes `clfd.InvalidInputError` (a `ValueError`).
pub(crate) fn invalid_input(message: impl Into<String>) -> PyErr {
    Python::attach(|py| raise(py, &INVALID_INPUT_ERROR, message.into()))
}

/// A corrupt or missing file: becomes `clfd.DataError` (an `OSError` and a `ValueError`).
pub(crate) fn data_error(message: impl Into<String>) -> PyErr {
    Python::attach(|py| raise(py, &DATA_ERROR, message.into()))
}

/// Everything the Rust core can fail with, mapped in one place.
pub(crate) enum Error {
    Metrics(clfd_metrics::MetricsError),
    Data(clfd_data::DataError),
    Sim(clfd_sim::SimError),
}

impl From<clfd_metrics::MetricsError> for Error {
    fn from(e: clfd_metrics::MetricsError) -> Self {
        Error::Metrics(e)
    }
}

impl From<clfd_data::DataError> for Error {
    fn from(e: clfd_data::DataError) -> Self {
        Error::Data(e)
    }
}

impl From<clfd_sim::SimError> for Error {
    fn from(e: clfd_sim::SimError) -> Self {
        Error::Sim(e)
    }
}

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        use clfd_data::DataError as D;
        use clfd_sim::SimError as S;
        let message = match &e {
            Error::Metrics(e) => e.to_string(),
            Error::Data(e) => e.to_string(),
            Error::Sim(e) => e.to_string(),
        };
        match e {
            Error::Sim(S::Data(inner)) => Error::Data(inner).into(),
            Error::Metrics(_) => invalid_input(message),
            Error::Data(D::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
                pyo3::exceptions::PyFileNotFoundError::new_err(message)
            }
            Error::Data(D::Io { .. } | D::Corrupt { .. } | D::Manifest { .. }) => {
                data_error(message)
            }
            Error::Data(
                D::MissingCamera { .. }
                | D::MissingStep { .. }
                | D::MissingDemo { .. }
                | D::InvalidInput(_),
            ) => invalid_input(message),
            Error::Sim(S::Urdf { .. } | S::Mesh { .. } | S::ConfigFile { .. } | S::Snapshot(_)) => {
                data_error(message)
            }
            Error::Sim(
                S::InvalidAction(_)
                | S::Config(_)
                | S::UnknownCamera { .. }
                | S::Resolution { .. }
                | S::NotPandaLike { .. },
            ) => invalid_input(message),
            Error::Sim(S::NoAdapter { .. } | S::Render(_)) => clfd_error(message),
        }
    }
}

/// Anything else that went wrong inside clfd: `clfd.ClfdError`.
pub(crate) fn clfd_error(message: impl Into<String>) -> PyErr {
    Python::attach(|py| raise(py, &CLFD_ERROR, message.into()))
}

/// The memory this machine can still hand out (Linux `MemAvailable`), if it says.
fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Refuses an allocation the machine cannot hold before making it (4 million frames in
/// `read_batch`, or a 200k x 200k cosine matrix, aborted the process).
pub(crate) fn check_fits_in_memory(bytes: Option<u64>, what: &str) -> PyResult<()> {
    let available = available_memory().unwrap_or(u64::MAX);
    match bytes {
        Some(b) if b <= available => Ok(()),
        _ => Err(invalid_input(format!(
            "{what} needs {} bytes, more than the {available} this machine has available: \
             work in smaller blocks",
            bytes.map_or("more than 2^64".to_owned(), |b| b.to_string())
        ))),
    }
}
