//! `clfd._native`: the Rust core as a Python extension module.
//!
//! Python code should import from `clfd` (which re-exports and documents this module, see
//! `python/clfd/_native.pyi`), not from here.

mod data;
mod errors;
mod import;
mod metrics;
mod pool;
mod sim;

use pyo3::prelude::*;

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add(
        "PHASES",
        pyo3::types::PyTuple::new(m.py(), clfd_data::PHASES)?,
    )?;
    clfd_sim::ensure_runtime_dir(); // import is single-threaded; rendering comes later
    errors::register(m)?;
    metrics::register(m)?;
    data::register(m)?;
    sim::register(m)?;
    import::register(m)?;
    Ok(())
}
