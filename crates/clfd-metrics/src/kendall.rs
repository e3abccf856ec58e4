//! Kendall's tau of nearest-neighbour alignment, as Temporal Cycle-Consistency defines it.
//!
//! For two sequences `u` and `v`, each frame `i` of `u` is matched to its nearest frame
//! `j*(i)` of `v` (Euclidean, as [`nearest_neighbours`](crate::nearest_neighbours) ranks;
//! TCC ranks by squared Euclidean distance, which orders the same). A pair of frames
//! `i < i'` is concordant when `j*(i) < j*(i')` and discordant when `j*(i) > j*(i')`;
//! pairs matched to the same frame are ties. The value is Kendall's tau-b of
//! `(i, j*(i))`, `(C - D) / sqrt(n0 (n0 - T))` with `n0 = n (n - 1) / 2` and `T` the tied
//! pairs: what TCC's evaluation computes (`scipy.stats.kendalltau` of `arange(n)` and the
//! matches). It is 1 for a sequence against itself and -1 against its reverse, and undefined
//! (`None`) when every frame matches one frame or there is a single frame.

use rayon::prelude::*;

use crate::kernel::{Centre, PackedReference};
use crate::neighbours::{nearest_neighbours, nearest_with_packed};
use crate::{Embeddings, Isa, MetricsError};

/// Kendall's tau-b between the frame order `0..n` and `matches` (the frame each one was
/// matched to); `None` where it is undefined (fewer than 2 frames, or all matches equal).
/// O(n log n): discordant pairs are the strict inversions of `matches`, counted by merging.
pub fn kendall_tau(matches: &[u32]) -> Option<f64> {
    let n = matches.len() as u64;
    if n < 2 {
        return None;
    }
    let total = n * (n - 1) / 2;
    let mut sorted = matches.to_vec();
    let mut scratch = vec![0u32; sorted.len()];
    let discordant = inversions(&mut sorted, &mut scratch);
    // `sorted` is now ascending: count the pairs tied in `matches`.
    let mut tied = 0u64;
    let mut run = 1u64;
    for w in sorted.windows(2) {
        if w[0] == w[1] {
            run += 1;
        } else {
            tied += run * (run - 1) / 2;
            run = 1;
        }
    }
    tied += run * (run - 1) / 2;
    if tied == total {
        return None;
    }
    let concordant = total - tied - discordant;
    let numerator = concordant as f64 - discordant as f64;
    Some(numerator / ((total as f64) * ((total - tied) as f64)).sqrt())
}

/// Sorts `values` ascending and returns the number of pairs `i < j` with `values[i] >
/// values[j]` (equal values are not counted).
fn inversions(values: &mut [u32], scratch: &mut [u32]) -> u64 {
    let n = values.len();
    if n < 2 {
        return 0;
    }
    let mid = n / 2;
    let mut count = {
        let (left, right) = values.split_at_mut(mid);
        let (s_left, s_right) = scratch.split_at_mut(mid);
        inversions(left, s_left) + inversions(right, s_right)
    };
    let (mut i, mut j, mut k) = (0, mid, 0);
    while i < mid && j < n {
        if values[i] <= values[j] {
            scratch[k] = values[i];
            i += 1;
        } else {
            scratch[k] = values[j];
            count += (mid - i) as u64; // every remaining left value is strictly greater
            j += 1;
        }
        k += 1;
    }
    scratch[k..k + mid - i].copy_from_slice(&values[i..mid]);
    k += mid - i;
    scratch[k..k + n - j].copy_from_slice(&values[j..n]);
    values.copy_from_slice(&scratch[..n]);
    count
}

/// Kendall's tau of the nearest-neighbour alignment of `query` to `reference` (see the
/// module); the two may differ in length.
pub fn alignment_kendall_tau(
    query: &Embeddings<'_>,
    reference: &Embeddings<'_>,
) -> Result<Option<f64>, MetricsError> {
    Ok(kendall_tau(&nearest_neighbours(query, reference)?.index))
}

/// [`alignment_kendall_tau`] of every `(query, reference)` pair of `pairs`, indices into
/// `sequences`, in parallel, each reference packed once. TCC's figure is the mean over the
/// defined values of every ordered pair of distinct sequences.
pub fn alignment_kendall_tau_pairs(
    sequences: &[Embeddings<'_>],
    pairs: &[(usize, usize)],
) -> Result<Vec<Option<f64>>, MetricsError> {
    for (p, &(q, r)) in pairs.iter().enumerate() {
        for s in [q, r] {
            if s >= sequences.len() {
                return Err(MetricsError::PairOutOfRange {
                    pair: p,
                    sequence: s,
                    sequences: sequences.len(),
                });
            }
        }
        sequences[q].check_same_dim(&sequences[r])?;
    }
    let isa = Isa::selected()?;
    let mut used = vec![false; sequences.len()];
    pairs.iter().for_each(|&(_, r)| used[r] = true);
    let packed: Vec<Option<PackedReference>> = sequences
        .par_iter()
        .zip(&used)
        .map(|(s, &u)| {
            u.then(|| PackedReference::new(s.data(), s.len(), s.dim(), Centre::OnReferenceMean))
        })
        .collect();
    Ok(pairs
        .par_iter()
        .map(|&(q, r)| {
            let reference = packed[r]
                .as_ref()
                .expect("packed above for every reference");
            let found = nearest_with_packed(isa, &sequences[q], &sequences[r], reference);
            kendall_tau(&found.index)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, pair by pair (O(n^2)).
    fn brute_force(matches: &[u32]) -> Option<f64> {
        let n = matches.len();
        let (mut c, mut d, mut t) = (0i64, 0i64, 0i64);
        for i in 0..n {
            for j in i + 1..n {
                match matches[i].cmp(&matches[j]) {
                    std::cmp::Ordering::Less => c += 1,
                    std::cmp::Ordering::Greater => d += 1,
                    std::cmp::Ordering::Equal => t += 1,
                }
            }
        }
        let n0 = (n * n.saturating_sub(1) / 2) as f64;
        if n < 2 || t as f64 == n0 {
            return None;
        }
        Some((c - d) as f64 / (n0 * (n0 - t as f64)).sqrt())
    }

    #[test]
    fn hand_computed_cases() {
        assert_eq!(kendall_tau(&[0, 1, 2, 3, 4]), Some(1.0));
        assert_eq!(kendall_tau(&[4, 3, 2, 1, 0]), Some(-1.0));
        // [0, 2, 1]: pairs (0,1) C, (0,2) C, (1,2) D -> (2 - 1) / 3.
        assert!((kendall_tau(&[0, 2, 1]).unwrap() - 1.0 / 3.0).abs() < 1e-12);
        // [0, 0, 1]: (0,1) tie, (0,2) C, (1,2) C -> 2 / sqrt(3 * 2).
        assert!((kendall_tau(&[0, 0, 1]).unwrap() - 2.0 / 6f64.sqrt()).abs() < 1e-12);
        assert_eq!(kendall_tau(&[3, 3, 3]), None);
        assert_eq!(kendall_tau(&[7]), None);
        assert_eq!(kendall_tau(&[]), None);
    }

    #[test]
    fn matches_the_pairwise_definition() {
        let mut state = 12345u64;
        for n in [2usize, 3, 10, 57, 200] {
            for range in [2u32, 5, 1000] {
                let matches: Vec<u32> = (0..n)
                    .map(|_| {
                        state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                        ((state >> 33) % range as u64) as u32
                    })
                    .collect();
                let (got, want) = (kendall_tau(&matches), brute_force(&matches));
                match (got, want) {
                    (Some(g), Some(w)) => assert!((g - w).abs() < 1e-12, "n={n}: {g} vs {w}"),
                    _ => assert_eq!(got, want, "n={n} range={range}"),
                }
            }
        }
    }

    #[test]
    fn a_sequence_against_itself_and_its_reverse() {
        let dim = 3;
        let forward: Vec<f32> = (0..20)
            .flat_map(|i| [i as f32, (i as f32 * 0.3).sin(), 1.0])
            .collect();
        let reverse: Vec<f32> = forward.chunks(dim).rev().flatten().copied().collect();
        let a = Embeddings::new("a", &forward, 20, dim).unwrap();
        let r = Embeddings::new("r", &reverse, 20, dim).unwrap();
        assert_eq!(alignment_kendall_tau(&a, &a).unwrap(), Some(1.0));
        assert_eq!(alignment_kendall_tau(&a, &r).unwrap(), Some(-1.0));
        let got = alignment_kendall_tau_pairs(&[a, r], &[(0, 0), (0, 1), (1, 0), (1, 1)]).unwrap();
        assert_eq!(got, vec![Some(1.0), Some(-1.0), Some(-1.0), Some(1.0)]);
        let err = alignment_kendall_tau_pairs(&[a], &[(0, 1)]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "pairs[0] names sequence 1, but there are 1"
        );
    }
}
