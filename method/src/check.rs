//! The range checks every section's validation is made of; each error names the field.

use crate::{Error, Result};

/// `v` is finite and `> 0`.
pub fn positive(field: &str, v: f64) -> Result<()> {
    finite_and(field, v, v > 0.0, "> 0")
}

/// `v` is finite and `>= 0`.
pub fn non_negative(field: &str, v: f64) -> Result<()> {
    finite_and(field, v, v >= 0.0, ">= 0")
}

fn finite_and(field: &str, v: f64, ok: bool, what: &str) -> Result<()> {
    if v.is_finite() && ok {
        Ok(())
    } else {
        Err(Error::config(
            field,
            format!("must be finite and {what}, got {v}"),
        ))
    }
}

/// A range `[low, high]` of non-negative values, `high` finite and above `low`; the errors
/// name `low_field` or `high_field`.
pub fn range_above_zero(low_field: &str, low: f64, high_field: &str, high: f64) -> Result<()> {
    non_negative(low_field, low)?;
    if high.is_finite() && high > low {
        Ok(())
    } else {
        Err(Error::config(
            high_field,
            format!("must be finite and > {low_field} = {low}, got {high}"),
        ))
    }
}

/// `v` is a count of at least `min`.
pub fn at_least(field: &str, v: usize, min: usize) -> Result<()> {
    if v >= min {
        Ok(())
    } else {
        Err(Error::config(field, format!("must be >= {min}, got {v}")))
    }
}

/// `v` is in the interval `range` (its text, e.g. "(0.5, 1]", for the message).
pub fn within(field: &str, v: f64, ok: bool, range: &str) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(Error::config(field, format!("must be in {range}, got {v}")))
    }
}
