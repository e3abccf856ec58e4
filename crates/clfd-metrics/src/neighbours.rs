//! Nearest neighbours of one embedding set in another.

use rayon::prelude::*;

use crate::kernel::{Centre, PackedReference, CHUNK_ROWS};
use crate::{Embeddings, Isa, MetricsError};

/// For each frame of a query set, its nearest frame in a reference set.
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbours {
    /// `index[i]` = argmin_j ||query[i] - reference[j]||_2, ties toward the lower `j`.
    pub index: Vec<u32>,
    /// `distance[i]` = ||query[i] - reference[index[i]]||_2, computed directly (not expanded).
    pub distance: Vec<f32>,
}

/// Nearest neighbour (Euclidean) in `reference` of every frame of `query`.
///
/// The search ranks candidates by `|b|^2 - 2 a.b` in f32 after subtracting the reference set's
/// mean from both sets (so a common offset does not cost precision: the ranking is
/// translation-invariant), and two candidates whose distances differ by less than f32
/// rounding of that expression may be ranked either way; exact ties (duplicate reference
/// frames) always go to the lower index. The returned distance of the
/// winner is recomputed as `sqrt(sum (a - b)^2)`. Runs with [`Isa::selected`].
pub fn nearest_neighbours(
    query: &Embeddings<'_>,
    reference: &Embeddings<'_>,
) -> Result<Neighbours, MetricsError> {
    nearest_neighbours_with(Isa::selected()?, query, reference)
}

/// [`nearest_neighbours`] with a given kernel path, which is an error if this CPU lacks it.
/// Every path ranks by the same expression; the baseline, without FMA, rounds it differently,
/// so it may break a near-tie (within f32 rounding) the other way.
pub fn nearest_neighbours_with(
    isa: Isa,
    query: &Embeddings<'_>,
    reference: &Embeddings<'_>,
) -> Result<Neighbours, MetricsError> {
    let isa = isa.require("isa")?;
    query.check_same_dim(reference)?;
    let packed = PackedReference::new(
        reference.data(),
        reference.len(),
        reference.dim(),
        Centre::OnReferenceMean,
    );
    Ok(nearest_with_packed(isa, query, reference, &packed))
}

pub(crate) fn nearest_with_packed(
    isa: Isa,
    query: &Embeddings<'_>,
    reference: &Embeddings<'_>,
    packed: &PackedReference,
) -> Neighbours {
    let dim = query.dim();
    let (mut index, mut distance) = (vec![0u32; query.len()], vec![0.0f32; query.len()]);
    // One parallel pass: the winners' distances are taken while the chunk is in cache.
    index
        .par_chunks_mut(CHUNK_ROWS)
        .zip(distance.par_chunks_mut(CHUNK_ROWS))
        .zip(query.data().par_chunks(CHUNK_ROWS * dim))
        .for_each(|((index, distance), rows)| {
            packed.nearest_chunk(isa, rows, index);
            for ((d, &j), q) in distance.iter_mut().zip(&*index).zip(rows.chunks_exact(dim)) {
                let sq: f32 = q
                    .iter()
                    .zip(reference.row(j as usize))
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum();
                *d = sq.sqrt();
            }
        });
    Neighbours { index, distance }
}

/// For each frame of a query set, its `k` nearest frames in a reference set, nearest first.
#[derive(Debug, Clone, PartialEq)]
pub struct KNeighbours {
    /// Neighbours per query frame (the `k` asked for, at most the reference length).
    pub k: usize,
    /// `index[i * k + r]`: the `r`-th nearest reference frame of query frame `i`.
    pub index: Vec<u32>,
    /// `distance[i * k + r]`: its Euclidean distance, computed directly.
    pub distance: Vec<f32>,
}

/// The `k` nearest neighbours (Euclidean) in `reference` of every frame of `query`, nearest
/// first: the retrieval kernel. Ranked as [`nearest_neighbours`] ranks (the same centred
/// score, ties toward the lower index), so `k = 1` gives its indices. `k` larger than the
/// reference is cut to its length; `k = 0` is an error. Runs with [`Isa::selected`].
pub fn k_nearest_neighbours(
    query: &Embeddings<'_>,
    reference: &Embeddings<'_>,
    k: usize,
) -> Result<KNeighbours, MetricsError> {
    k_nearest_neighbours_with(Isa::selected()?, query, reference, k)
}

/// [`k_nearest_neighbours`] with a given kernel path, which is an error if this CPU lacks it.
pub fn k_nearest_neighbours_with(
    isa: Isa,
    query: &Embeddings<'_>,
    reference: &Embeddings<'_>,
    k: usize,
) -> Result<KNeighbours, MetricsError> {
    let isa = isa.require("isa")?;
    query.check_same_dim(reference)?;
    if k == 0 {
        return Err(MetricsError::ZeroNeighbours);
    }
    let k = k.min(reference.len());
    let packed = PackedReference::new(
        reference.data(),
        reference.len(),
        reference.dim(),
        Centre::OnReferenceMean,
    );
    let (dim, cols) = (query.dim(), reference.len());
    let norms = packed.half_sq_norms();
    let mut index = vec![0u32; query.len() * k];
    let mut distance = vec![0.0f32; query.len() * k];
    index
        .par_chunks_mut(CHUNK_ROWS * k)
        .zip(distance.par_chunks_mut(CHUNK_ROWS * k))
        .zip(query.data().par_chunks(CHUNK_ROWS * dim))
        .for_each_init(Vec::new, |dots, ((index, distance), rows)| {
            let height = rows.len() / dim;
            dots.clear();
            dots.reserve(height * cols);
            packed.dot_chunk(
                isa,
                rows,
                &mut dots.spare_capacity_mut()[..height * cols],
                false,
            );
            // SAFETY: `dot_chunk` wrote all `height * cols` values.
            unsafe { dots.set_len(height * cols) };
            let mut best: Vec<(f32, u32)> = Vec::with_capacity(k + 1);
            for (r, q) in rows.chunks_exact(dim).enumerate() {
                best.clear();
                for (j, (&dot, &norm)) in
                    dots[r * cols..(r + 1) * cols].iter().zip(norms).enumerate()
                {
                    let score = norm - dot;
                    // Ascending j with a strict comparison: of equal scores the lower index stays.
                    if best.len() == k && score >= best[k - 1].0 {
                        continue;
                    }
                    let at = best.partition_point(|&(s, _)| s <= score);
                    best.insert(at, (score, j as u32));
                    best.truncate(k);
                }
                for (slot, &(_, j)) in best.iter().enumerate() {
                    index[r * k + slot] = j;
                    let sq: f32 = q
                        .iter()
                        .zip(reference.row(j as usize))
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum();
                    distance[r * k + slot] = sq.sqrt();
                }
            }
        });
    Ok(KNeighbours { k, index, distance })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute_force(a: &[f32], b: &[f32], dim: usize) -> Vec<u32> {
        a.chunks(dim)
            .map(|q| {
                let mut best = (f64::INFINITY, 0u32);
                for (j, r) in b.chunks(dim).enumerate() {
                    let d: f64 = q.iter().zip(r).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
                    if d < best.0 {
                        best = (d, j as u32);
                    }
                }
                best.1
            })
            .collect()
    }

    fn pseudo_random(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_on_odd_sizes() {
        for &(la, lb, dim) in &[
            (1, 1, 1),
            (7, 5, 3),
            (50, 33, 32),
            (97, 131, 17),
            (200, 300, 64),
        ] {
            let a = pseudo_random(la * dim, 1);
            let b = pseudo_random(lb * dim, 2);
            let qa = Embeddings::new("a", &a, la, dim).unwrap();
            let qb = Embeddings::new("b", &b, lb, dim).unwrap();
            let got = nearest_neighbours(&qa, &qb).unwrap();
            assert_eq!(
                got.index,
                brute_force(&a, &b, dim),
                "la={la} lb={lb} dim={dim}"
            );
        }
    }

    #[test]
    fn every_supported_path_gives_the_baseline_indices() {
        for &(la, lb, dim) in &[(1, 1, 1), (13, 47, 5), (100, 97, 32), (1000, 1000, 32)] {
            let a = pseudo_random(la * dim, 7);
            let b = pseudo_random(lb * dim, 8);
            let qa = Embeddings::new("a", &a, la, dim).unwrap();
            let qb = Embeddings::new("b", &b, lb, dim).unwrap();
            let want = nearest_neighbours_with(Isa::Baseline, &qa, &qb).unwrap();
            assert_eq!(want.index, brute_force(&a, &b, dim), "baseline, la={la}");
            for isa in Isa::supported() {
                let got = nearest_neighbours_with(isa, &qa, &qb).unwrap();
                assert_eq!(got.index, want.index, "{isa:?}: la={la} lb={lb} dim={dim}");
            }
        }
    }

    #[test]
    fn duplicate_reference_frames_tie_toward_lower_index() {
        let dim = 4;
        let frame = [0.5f32, -1.0, 2.0, 0.25];
        let mut b = pseudo_random(40 * dim, 3);
        for j in [7usize, 23, 35] {
            b[j * dim..(j + 1) * dim].copy_from_slice(&frame);
        }
        let qa = Embeddings::new("a", &frame, 1, dim).unwrap();
        let qb = Embeddings::new("b", &b, 40, dim).unwrap();
        let got = nearest_neighbours(&qa, &qb).unwrap();
        assert_eq!(got.index, vec![7]);
        assert_eq!(got.distance, vec![0.0]);
    }

    #[test]
    fn distances_are_exact_for_the_winner() {
        let a = [0.0f32, 0.0, 3.0, 4.0];
        let b = [3.0f32, 4.0, 10.0, 10.0];
        let qa = Embeddings::new("a", &a, 2, 2).unwrap();
        let qb = Embeddings::new("b", &b, 2, 2).unwrap();
        let got = nearest_neighbours(&qa, &qb).unwrap();
        assert_eq!(got.index, vec![0, 0]);
        assert_eq!(got.distance, vec![5.0, 0.0]);
    }

    fn brute_force_k(a: &[f32], b: &[f32], dim: usize, k: usize) -> Vec<u32> {
        a.chunks(dim)
            .flat_map(|q| {
                let mut d: Vec<(f64, u32)> = b
                    .chunks(dim)
                    .enumerate()
                    .map(|(j, r)| {
                        let d = q.iter().zip(r).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
                        (d, j as u32)
                    })
                    .collect();
                d.sort_by(|x, y| x.partial_cmp(y).unwrap());
                d.into_iter().take(k).map(|(_, j)| j)
            })
            .collect()
    }

    #[test]
    fn k_nearest_matches_brute_force_and_k_1_matches_nearest() {
        for &(la, lb, dim, k) in &[
            (1, 1, 1, 1),
            (7, 5, 3, 5),
            (50, 133, 32, 10),
            (97, 31, 17, 4),
        ] {
            let a = pseudo_random(la * dim, 11);
            let b = pseudo_random(lb * dim, 12);
            let qa = Embeddings::new("a", &a, la, dim).unwrap();
            let qb = Embeddings::new("b", &b, lb, dim).unwrap();
            for isa in Isa::supported() {
                let got = k_nearest_neighbours_with(isa, &qa, &qb, k).unwrap();
                assert_eq!(
                    got.index,
                    brute_force_k(&a, &b, dim, k),
                    "{isa:?} la={la} k={k}"
                );
                let one = k_nearest_neighbours_with(isa, &qa, &qb, 1).unwrap();
                let nearest = nearest_neighbours_with(isa, &qa, &qb).unwrap();
                assert_eq!(one.index, nearest.index, "{isa:?} la={la}");
                assert_eq!(one.distance, nearest.distance, "{isa:?} la={la}");
            }
        }
    }

    #[test]
    fn k_nearest_is_cut_to_the_reference_and_ties_go_low() {
        let b = [1.0f32, 1.0, 0.0, 1.0];
        let qa = Embeddings::new("a", &[0.0f32], 1, 1).unwrap();
        let qb = Embeddings::new("b", &b, 4, 1).unwrap();
        let got = k_nearest_neighbours(&qa, &qb, 10).unwrap();
        assert_eq!(got.k, 4);
        assert_eq!(got.index, vec![2, 0, 1, 3]);
        assert_eq!(got.distance, vec![0.0, 1.0, 1.0, 1.0]);
        assert_eq!(
            k_nearest_neighbours(&qa, &qb, 0).unwrap_err(),
            MetricsError::ZeroNeighbours
        );
    }

    #[test]
    fn mismatched_dimension_is_an_error_naming_both() {
        let a = [0.0f32; 6];
        let qa = Embeddings::new("a", &a, 2, 3).unwrap();
        let qb = Embeddings::new("b", &a, 3, 2).unwrap();
        let err = nearest_neighbours(&qa, &qb).unwrap_err();
        assert_eq!(
            err.to_string(),
            "embedding dimensions differ: a has D = 3, b has D = 2"
        );
    }
}
