//! Arguments that are arrays, read as numpy's conventions have them: any array-like (a numpy
//! array of any real or boolean dtype, a list, a tuple) converted as `numpy.asarray(obj,
//! dtype="float64")` converts it, as scikit-learn's `check_array` does. What cannot be read
//! is a `ValueError` that names the argument; NaN and infinity are each caller's to refuse,
//! with the argument and the index.

use metastep_method::matrix::Matrix;
use numpy::{PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

fn value_error(message: String) -> PyErr {
    PyValueError::new_err(message)
}

/// `obj` as a float64 numpy array of `ndim` dimensions, or a `ValueError` naming `what`.
fn float_array<'py>(what: &str, obj: &Bound<'py, PyAny>, ndim: usize) -> PyResult<Bound<'py, PyAny>> {
    let py = obj.py();
    let array = py
        .import("numpy")?
        .call_method1("asarray", (obj, "float64"))
        .map_err(|e| {
            value_error(format!(
                "{what}: cannot be read as an array of numbers ({})",
                e.value(py)
            ))
        })?;
    let got: usize = array.getattr("ndim")?.extract()?;
    if got != ndim {
        let shape = array.getattr("shape")?;
        return Err(value_error(format!(
            "{what} must be {ndim}-dimensional, got shape {shape}"
        )));
    }
    Ok(array)
}

/// A 1-D array-like as its values.
pub fn floats(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    let array: PyReadonlyArray1<f64> = float_array(what, obj, 1)?.extract()?;
    let view = array.as_array();
    Ok(view.to_vec())
}

/// A 1-D array-like whose values are all finite, or a `ValueError` naming the first that is
/// not.
pub fn finite(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    let v = floats(what, obj)?;
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(value_error(format!("{what}[{i}] is {}, not finite", v[i]))),
        None => Ok(v),
    }
}

/// A 2-D array-like as a row-major matrix (NaNs are the dataset's to refuse, with the column
/// they are in).
pub fn matrix(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Matrix> {
    let array: PyReadonlyArray2<f64> = float_array(what, obj, 2)?.extract()?;
    let view = array.as_array();
    let (rows, cols) = view.dim();
    Ok(Matrix::from_row_major(rows, cols, view.iter().copied().collect()))
}

/// A 1-D array-like of whole numbers ≥ 0 (numpy's default int64, any other integer dtype,
/// or floats that are whole), as `u64`; a `ValueError` naming the first value that is not.
pub fn whole_numbers(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<u64>> {
    // Every whole number up to 2⁵³ is a float64 exactly.
    const EXACT: f64 = 9_007_199_254_740_992.0;
    let v = floats(what, obj)?;
    v.iter()
        .enumerate()
        .map(|(i, &x)| {
            if x >= 0.0 && x.fract() == 0.0 && x <= EXACT {
                Ok(x as u64)
            } else {
                Err(value_error(format!(
                    "{what}[{i}] is {x}, not a whole number ≥ 0"
                )))
            }
        })
        .collect()
}
