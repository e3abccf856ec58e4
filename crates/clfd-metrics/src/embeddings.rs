//! A validated, borrowed `L x D` block of embeddings.

use crate::MetricsError;

/// A row-major `len x dim` block of finite `f32` embeddings, one row per frame.
///
/// Construction checks the shape and that every value is finite, so the kernels never see NaN.
/// The `name` is only used in error messages (`"a"`, `"demos[3][1]"`).
#[derive(Debug, Clone, Copy)]
pub struct Embeddings<'a> {
    name: &'a str,
    data: &'a [f32],
    len: usize,
    dim: usize,
}

impl<'a> Embeddings<'a> {
    /// Checks that `data` holds `len x dim` finite values, with `len > 0` and `dim > 0`.
    pub fn new(
        name: &'a str,
        data: &'a [f32],
        len: usize,
        dim: usize,
    ) -> Result<Self, MetricsError> {
        if len == 0 {
            return Err(MetricsError::EmptySequence { name: name.into() });
        }
        if dim == 0 {
            return Err(MetricsError::ZeroDimension { name: name.into() });
        }
        if len.checked_mul(dim) != Some(data.len()) {
            return Err(MetricsError::ShapeMismatch {
                name: name.into(),
                values: data.len(),
                rows: len,
                dim,
            });
        }
        if let Some(at) = data.iter().position(|v| !v.is_finite()) {
            return Err(MetricsError::NonFinite {
                name: name.into(),
                value: data[at],
                frame: at / dim,
                component: at % dim,
            });
        }
        Ok(Self {
            name,
            data,
            len,
            dim,
        })
    }

    /// The name used in error messages.
    pub fn name(&self) -> &'a str {
        self.name
    }

    /// The values, row-major.
    pub fn data(&self) -> &'a [f32] {
        self.data
    }

    /// Number of frames (rows).
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false: an empty block is rejected on construction.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Embedding dimension (columns).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Frame `i` as a slice of `dim` values.
    pub fn row(&self, i: usize) -> &'a [f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    pub(crate) fn check_same_dim(&self, other: &Embeddings<'_>) -> Result<(), MetricsError> {
        if self.dim != other.dim {
            return Err(MetricsError::DimensionMismatch {
                a_name: self.name.into(),
                a_dim: self.dim,
                b_name: other.name.into(),
                b_dim: other.dim,
            });
        }
        Ok(())
    }
}
