//! Bindings of `clfd-metrics` on numpy arrays: no copy of the input, GIL released while working.

use clfd_metrics::{AlignmentSet, Embeddings, Isa};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArray};
use numpy::{PyUntypedArrayMethods, ToPyArray};
use pyo3::prelude::*;

use crate::errors::{check_fits_in_memory, invalid_input, Error};
use crate::pool::in_process_pool;

/// Borrows a C-contiguous 2-d float32 array, or says which argument is wrong and why.
fn borrow_matrix<'py>(name: &str, obj: &Bound<'py, PyAny>) -> PyResult<PyReadonlyArray2<'py, f32>> {
    let Ok(untyped) = obj.cast::<PyUntypedArray>() else {
        let type_name = obj.get_type().name()?;
        return Err(invalid_input(format!(
            "{name}: expected a numpy array, got {type_name}"
        )));
    };
    if untyped.ndim() != 2 {
        return Err(invalid_input(format!(
            "{name}: expected a 2-d (frames x dim) array, got {} dimension(s) with shape {:?}",
            untyped.ndim(),
            untyped.shape()
        )));
    }
    let Ok(array) = obj.cast::<PyArray2<f32>>() else {
        return Err(invalid_input(format!(
            "{name}: expected dtype float32, got {} (clfd.metrics converts; _native does not)",
            untyped.dtype()
        )));
    };
    if !array.is_c_contiguous() {
        return Err(invalid_input(format!(
            "{name}: array is not C-contiguous (clfd.metrics converts; _native does not)"
        )));
    }
    Ok(array.readonly())
}

fn embeddings<'a>(name: &'a str, array: &'a PyReadonlyArray2<'_, f32>) -> PyResult<Embeddings<'a>> {
    let shape = array.shape();
    let data = array
        .as_slice()
        .map_err(|_| invalid_input(format!("{name}: array is not C-contiguous")))?;
    Ok(Embeddings::new(name, data, shape[0], shape[1]).map_err(Error::from)?)
}

/// The kernel path named by a call's `isa` argument, or the process-wide one (`CLFD_ISA`).
fn kernel_path(isa: Option<&str>) -> PyResult<Isa> {
    Ok(isa
        .map_or_else(Isa::selected, Isa::parse)
        .map_err(Error::from)?)
}

type NeighboursArrays<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<f32>>);

/// Nearest neighbour in `reference` of every row of `query`: (indices int64, distances float32).
#[pyfunction]
#[pyo3(signature = (query, reference, *, isa=None))]
fn nearest_neighbours<'py>(
    py: Python<'py>,
    query: &Bound<'py, PyAny>,
    reference: &Bound<'py, PyAny>,
    isa: Option<&str>,
) -> PyResult<NeighboursArrays<'py>> {
    let isa = kernel_path(isa)?;
    let (qa, ra) = (
        borrow_matrix("query", query)?,
        borrow_matrix("reference", reference)?,
    );
    let (q, r) = (embeddings("query", &qa)?, embeddings("reference", &ra)?);
    let found = py
        .detach(|| in_process_pool(|| clfd_metrics::nearest_neighbours_with(isa, &q, &r)))
        .map_err(Error::from)?;
    let index: Vec<i64> = found.index.iter().map(|&j| j as i64).collect();
    Ok((index.into_pyarray(py), found.distance.into_pyarray(py)))
}

type KNeighboursArrays<'py> = (Bound<'py, PyArray2<i64>>, Bound<'py, PyArray2<f32>>);

/// The `k` nearest rows of `reference` for every row of `query`, nearest first:
/// (indices int64, distances float32), both `len(query) x min(k, len(reference))`.
#[pyfunction]
#[pyo3(signature = (query, reference, k, *, isa=None))]
fn k_nearest_neighbours<'py>(
    py: Python<'py>,
    query: &Bound<'py, PyAny>,
    reference: &Bound<'py, PyAny>,
    k: i64,
    isa: Option<&str>,
) -> PyResult<KNeighboursArrays<'py>> {
    let isa = kernel_path(isa)?;
    if k < 1 {
        return Err(invalid_input(format!("k: must be at least 1, got {k}")));
    }
    let (qa, ra) = (
        borrow_matrix("query", query)?,
        borrow_matrix("reference", reference)?,
    );
    let (q, r) = (embeddings("query", &qa)?, embeddings("reference", &ra)?);
    let found = py
        .detach(|| {
            in_process_pool(|| clfd_metrics::k_nearest_neighbours_with(isa, &q, &r, k as usize))
        })
        .map_err(Error::from)?;
    let rows = q.len();
    let index: Vec<i64> = found.index.iter().map(|&j| j as i64).collect();
    let index =
        Array2::from_shape_vec((rows, found.k), index).map_err(|e| invalid_input(e.to_string()))?;
    let distance = Array2::from_shape_vec((rows, found.k), found.distance)
        .map_err(|e| invalid_input(e.to_string()))?;
    Ok((index.into_pyarray(py), distance.into_pyarray(py)))
}

/// Kendall's tau (TCC's definition) of the nearest-neighbour alignment of `query` to
/// `reference`; NaN where it is undefined (every frame matched to one frame).
#[pyfunction]
fn kendall_tau(
    py: Python<'_>,
    query: &Bound<'_, PyAny>,
    reference: &Bound<'_, PyAny>,
) -> PyResult<f64> {
    let (qa, ra) = (
        borrow_matrix("query", query)?,
        borrow_matrix("reference", reference)?,
    );
    let (q, r) = (embeddings("query", &qa)?, embeddings("reference", &ra)?);
    let tau = py
        .detach(|| in_process_pool(|| clfd_metrics::alignment_kendall_tau(&q, &r)))
        .map_err(Error::from)?;
    Ok(tau.unwrap_or(f64::NAN))
}

/// [`kendall_tau`] of every `(query, reference)` pair of indices into `sequences`, float64
/// with NaN where undefined.
#[pyfunction]
fn kendall_tau_pairs<'py>(
    py: Python<'py>,
    sequences: &Bound<'py, PyAny>,
    pairs: Vec<(i64, i64)>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let mut arrays: Vec<(String, PyReadonlyArray2<'py, f32>)> = Vec::new();
    for (i, s) in sequences.try_iter()?.enumerate() {
        let name = format!("sequences[{i}]");
        let array = borrow_matrix(&name, &s?)?;
        arrays.push((name, array));
    }
    let views: Vec<Embeddings<'_>> = arrays
        .iter()
        .map(|(n, a)| embeddings(n, a))
        .collect::<PyResult<_>>()?;
    let mut checked = Vec::with_capacity(pairs.len());
    for (p, &(q, r)) in pairs.iter().enumerate() {
        if q < 0 || r < 0 {
            return Err(invalid_input(format!(
                "pairs[{p}] = ({q}, {r}): indices must not be negative"
            )));
        }
        checked.push((q as usize, r as usize));
    }
    let taus = py
        .detach(|| in_process_pool(|| clfd_metrics::alignment_kendall_tau_pairs(&views, &checked)))
        .map_err(Error::from)?;
    let values: Vec<f64> = taus.into_iter().map(|t| t.unwrap_or(f64::NAN)).collect();
    Ok(values.into_pyarray(py))
}

/// Alignment error of view `a` against view `b` of one demo, in percent.
#[pyfunction]
fn alignment_error(py: Python<'_>, a: &Bound<'_, PyAny>, b: &Bound<'_, PyAny>) -> PyResult<f64> {
    let (aa, ba) = (borrow_matrix("a", a)?, borrow_matrix("b", b)?);
    let (ea, eb) = (embeddings("a", &aa)?, embeddings("b", &ba)?);
    Ok(py
        .detach(|| in_process_pool(|| clfd_metrics::alignment_error(&ea, &eb)))
        .map_err(Error::from)?)
}

/// Alignment error of `demos[d][v]` arrays: (mean percent, pairs as an `P x 4` float64 array of
/// demo, query view, reference view, percent).
#[pyfunction]
fn alignment_error_set<'py>(
    py: Python<'py>,
    demos: &Bound<'py, PyAny>,
) -> PyResult<(f64, Bound<'py, PyArray2<f64>>)> {
    let mut arrays: Vec<Vec<(String, PyReadonlyArray2<'py, f32>)>> = Vec::new();
    for (d, views) in demos.try_iter()?.enumerate() {
        let views = views?;
        let mut row = Vec::new();
        let iter = views.try_iter().map_err(|_| {
            invalid_input(format!("demos[{d}]: expected a sequence of view arrays"))
        })?;
        for (v, view) in iter.enumerate() {
            let name = format!("demos[{d}][{v}]");
            let array = borrow_matrix(&name, &view?)?;
            row.push((name, array));
        }
        arrays.push(row);
    }
    let demos: Vec<Vec<Embeddings<'_>>> = arrays
        .iter()
        .map(|views| views.iter().map(|(n, a)| embeddings(n, a)).collect())
        .collect::<PyResult<_>>()?;
    let AlignmentSet { mean, pairs } = py
        .detach(|| in_process_pool(|| clfd_metrics::alignment_error_set(&demos)))
        .map_err(Error::from)?;
    let table = Array2::from_shape_fn((pairs.len(), 4), |(i, c)| {
        let p = &pairs[i];
        [
            p.demo as f64,
            p.query_view as f64,
            p.reference_view as f64,
            p.error,
        ][c]
    });
    Ok((mean, table.to_pyarray(py)))
}

/// Cosine-similarity matrix `len(a) x len(b)`, float32.
#[pyfunction]
#[pyo3(signature = (a, b, *, isa=None))]
fn cosine_similarity<'py>(
    py: Python<'py>,
    a: &Bound<'py, PyAny>,
    b: &Bound<'py, PyAny>,
    isa: Option<&str>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let isa = kernel_path(isa)?;
    let (aa, ba) = (borrow_matrix("a", a)?, borrow_matrix("b", b)?);
    let (ea, eb) = (embeddings("a", &aa)?, embeddings("b", &ba)?);
    let bytes = (ea.len() as u64 * 4).checked_mul(eb.len() as u64);
    let what = format!("a {} x {} cosine-similarity matrix", ea.len(), eb.len());
    check_fits_in_memory(bytes, &what)?;
    // numpy allocates the result: its allocator asks for huge pages on large arrays, which
    // makes the first touch of an L x L matrix far cheaper than a fresh Rust allocation.
    // SAFETY: the array is not visible to Python until `cosine_similarity_into` below has
    // written every element (or failed, and the array is dropped).
    let matrix = unsafe { PyArray2::<f32>::new(py, [ea.len(), eb.len()], false) };
    {
        let mut view = matrix.readwrite();
        let out = view
            .as_slice_mut()
            .map_err(|e| invalid_input(e.to_string()))?;
        py.detach(|| in_process_pool(|| clfd_metrics::cosine_similarity_into(isa, &ea, &eb, out)))
            .map_err(Error::from)?;
    }
    Ok(matrix)
}

/// The kernel path the metrics use here (`CLFD_ISA`, else the best this CPU has).
#[pyfunction]
fn metrics_instruction_set() -> PyResult<&'static str> {
    Ok(clfd_metrics::instruction_set().map_err(Error::from)?)
}

/// Every kernel path this CPU can run, best first.
#[pyfunction]
fn metrics_instruction_sets() -> Vec<&'static str> {
    Isa::supported().into_iter().map(Isa::name).collect()
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(nearest_neighbours, m)?)?;
    m.add_function(wrap_pyfunction!(alignment_error, m)?)?;
    m.add_function(wrap_pyfunction!(k_nearest_neighbours, m)?)?;
    m.add_function(wrap_pyfunction!(kendall_tau, m)?)?;
    m.add_function(wrap_pyfunction!(kendall_tau_pairs, m)?)?;
    m.add_function(wrap_pyfunction!(alignment_error_set, m)?)?;
    m.add_function(wrap_pyfunction!(cosine_similarity, m)?)?;
    m.add_function(wrap_pyfunction!(metrics_instruction_set, m)?)?;
    m.add_function(wrap_pyfunction!(metrics_instruction_sets, m)?)?;
    Ok(())
}
