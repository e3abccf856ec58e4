//! Cosine-similarity matrices.

use rayon::prelude::*;

use crate::kernel::{Centre, PackedReference, CHUNK_ROWS};
use crate::{Embeddings, Isa, MetricsError};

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
    let dim = a.dim();
    let a_unit = normalised(a);
    let packed = PackedReference::new(&normalised(b), b.len(), dim, Centre::No);
    // Not zeroed first: at large L, writing the matrix is most of the work.
    let total = a.len() * b.len();
    let mut out: Vec<f32> = Vec::with_capacity(total);
    out.spare_capacity_mut()[..total]
        .par_chunks_mut(CHUNK_ROWS * b.len())
        .zip(a_unit.par_chunks(CHUNK_ROWS * dim))
        .for_each(|(out, rows)| packed.dot_chunk(isa, rows, out));
    // SAFETY: `dot_chunk` wrote every element of each chunk, and the chunks cover `total`.
    unsafe { out.set_len(total) };
    Ok(out)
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

    #[test]
    fn every_supported_path_agrees_with_the_baseline() {
        let (la, lb, dim) = (61, 75, 32);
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
            let got = cosine_similarity_with(isa, &ea, &eb).unwrap();
            assert_eq!(got.len(), want.len());
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!((g - w).abs() < 1e-6, "{isa:?} at {i}: {g} vs {w}");
            }
        }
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
