//! Cosine-similarity matrices.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::kernel::{Centre, PackedReference, CHUNK_ROWS};
use crate::{Embeddings, Isa, MetricsError};

/// Matrices larger than this are written with streaming stores.
const STREAMING_BYTES: usize = 32 << 20;

/// Row-wise L2-normalised copy; a zero row stays zero, so its similarities are 0.
fn normalised(x: &Embeddings<'_>) -> Vec<f32> {
    let mut out = x.data().to_vec();
    out.par_chunks_mut(x.dim()).for_each(|row| {
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            row.iter_mut().for_each(|v| *v /= norm);
        }
    });
    out
}

/// The `len(a) x len(b)` matrix of cosine similarities, row-major.
///
/// A frame whose embedding is all zeros has similarity 0 with everything (as
/// `torch.nn.functional.cosine_similarity` gives with its `eps`). Runs with [`Isa::selected`].
pub fn cosine_similarity(a: &Embeddings<'_>, b: &Embeddings<'_>) -> Result<Vec<f32>, MetricsError> {
    cosine_similarity_with(Isa::selected()?, a, b)
}

/// [`cosine_similarity`] with a given kernel path, which is an error if this CPU lacks it.
pub fn cosine_similarity_with(
    isa: Isa,
    a: &Embeddings<'_>,
    b: &Embeddings<'_>,
) -> Result<Vec<f32>, MetricsError> {
    let isa = isa.require("isa")?;
    a.check_same_dim(b)?;
    // Not zeroed first: at large L, writing the matrix is most of the work.
    let total = a.len() * b.len();
    let mut out: Vec<f32> = Vec::with_capacity(total);
    fill(isa, a, b, &mut out.spare_capacity_mut()[..total]);
    // SAFETY: `fill` wrote every one of the `total` elements.
    unsafe { out.set_len(total) };
    Ok(out)
}

/// [`cosine_similarity_with`] into a caller's `len(a) x len(b)` row-major buffer, so that a
/// caller can reuse one, or hand over memory it allocated its own way (numpy's allocator
/// asks the kernel for huge pages, which makes first touch of a large matrix cheaper).
pub fn cosine_similarity_into(
    isa: Isa,
    a: &Embeddings<'_>,
    b: &Embeddings<'_>,
    out: &mut [f32],
) -> Result<(), MetricsError> {
    let isa = isa.require("isa")?;
    a.check_same_dim(b)?;
    if out.len() != a.len() * b.len() {
        return Err(MetricsError::OutputSize {
            values: out.len(),
            rows: a.len(),
            cols: b.len(),
        });
    }
    // SAFETY: `MaybeUninit<f32>` has the layout of `f32`, and only initialised values are
    // written through the view, so `out` stays initialised.
    let view = unsafe { &mut *(out as *mut [f32] as *mut [MaybeUninit<f32>]) };
    fill(isa, a, b, view);
    Ok(())
}

/// Writes every element of the `len(a) x len(b)` similarity matrix into `out`.
fn fill(isa: Isa, a: &Embeddings<'_>, b: &Embeddings<'_>, out: &mut [MaybeUninit<f32>]) {
    let dim = a.dim();
    let a_unit = normalised(a);
    let packed = PackedReference::new(&normalised(b), b.len(), dim, Centre::No);
    // Past the caches, write around them (measured on a Xeon at L = 10000: about half the time).
    let streaming = std::mem::size_of_val(out) > STREAMING_BYTES;
    out.par_chunks_mut(CHUNK_ROWS * b.len())
        .zip(a_unit.par_chunks(CHUNK_ROWS * dim))
        .for_each(|(out, rows)| packed.dot_chunk(isa, rows, out, streaming));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_direct_formula() {
        let (la, lb, dim) = (53, 70, 9);
        let a: Vec<f32> = (0..la * dim)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0)
            .collect();
        let b: Vec<f32> = (0..lb * dim)
            .map(|i| ((i * 53 % 89) as f32 - 44.0) / 5.0)
            .collect();
        let ea = Embeddings::new("a", &a, la, dim).unwrap();
        let eb = Embeddings::new("b", &b, lb, dim).unwrap();
        let got = cosine_similarity(&ea, &eb).unwrap();
        for i in 0..la {
            for j in 0..lb {
                let (x, y) = (ea.row(i), eb.row(j));
                let dot: f32 = x.iter().zip(y).map(|(p, q)| p * q).sum();
                let nx = x.iter().map(|v| v * v).sum::<f32>().sqrt();
                let ny = y.iter().map(|v| v * v).sum::<f32>().sqrt();
                let want = dot / (nx * ny);
                assert!(
                    (got[i * lb + j] - want).abs() < 1e-5,
                    "({i}, {j}): {} vs {want}",
                    got[i * lb + j]
                );
            }
        }
    }

    /// Every supported path's `la x lb` matrix of fixed `dim`-d inputs against the baseline's,
    /// written through `cosine_similarity_into` (so both the regular and the streaming-store
    /// writes are covered, depending on the size).
    fn assert_every_path_matches_the_baseline(la: usize, lb: usize, dim: usize) {
        let a: Vec<f32> = (0..la * dim)
            .map(|i| ((i * 37 % 101) as f32).sin())
            .collect();
        let b: Vec<f32> = (0..lb * dim)
            .map(|i| ((i * 53 % 89) as f32).cos())
            .collect();
        let ea = Embeddings::new("a", &a, la, dim).unwrap();
        let eb = Embeddings::new("b", &b, lb, dim).unwrap();
        let want = cosine_similarity_with(Isa::Baseline, &ea, &eb).unwrap();
        for isa in Isa::supported() {
            let mut got = vec![f32::NAN; la * lb];
            cosine_similarity_into(isa, &ea, &eb, &mut got).unwrap();
            let worst = got
                .iter()
                .zip(&want)
                .map(|(g, w)| (g - w).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-6, "{isa:?} {la}x{lb}: worst difference {worst}");
        }
    }

    #[test]
    fn every_supported_path_agrees_with_the_baseline() {
        assert_every_path_matches_the_baseline(61, 75, 32);
    }

    #[test]
    fn large_matrices_written_with_streaming_stores_match_the_baseline() {
        // 2900 x 2903 floats is past `STREAMING_BYTES`, and an odd width mixes aligned and
        // unaligned rows.
        const { assert!(2900 * 2903 * 4 > STREAMING_BYTES) };
        assert_every_path_matches_the_baseline(2900, 2903, 8);
    }

    #[test]
    fn a_wrongly_sized_output_is_an_error() {
        let a = [1.0f32, 0.0, 0.0, 1.0];
        let ea = Embeddings::new("a", &a, 2, 2).unwrap();
        let err = cosine_similarity_into(Isa::Baseline, &ea, &ea, &mut [0.0; 3]).unwrap_err();
        assert_eq!(err.to_string(), "out: holds 3 values, which is not 2 x 2");
    }

    #[test]
    fn zero_rows_have_zero_similarity() {
        let a = [0.0f32, 0.0, 1.0, 0.0];
        let ea = Embeddings::new("a", &a, 2, 2).unwrap();
        assert_eq!(
            cosine_similarity(&ea, &ea).unwrap(),
            vec![0.0, 0.0, 0.0, 1.0]
        );
    }
}
