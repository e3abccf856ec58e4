//! Alignment error, the TCN definition that the paper's Table 1 reports.
//!
//! For two synchronized views `a`, `b` of one demo with `L` frames, each frame `i` of `a` is
//! matched to `j*(i) = argmin_j ||a[i] - b[j]||_2`, and `AE(a, b) = mean_i |i - j*(i)| / L`.
//! Values here are in percent (100 x that), as the paper prints them.

use rayon::prelude::*;

use crate::kernel::{Centre, PackedReference};
use crate::neighbours::{nearest_neighbours, nearest_with_packed};
use crate::{Embeddings, Isa, MetricsError};

/// The alignment error of one ordered view pair of one demo.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairError {
    pub demo: usize,
    /// The view whose frames are matched.
    pub query_view: usize,
    /// The view searched for the matches.
    pub reference_view: usize,
    /// In percent.
    pub error: f64,
}

/// Alignment error over an evaluation set.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentSet {
    /// Mean over every ordered pair of distinct views of every demo, in percent.
    pub mean: f64,
    /// Every ordered pair, demo-major then query view then reference view.
    pub pairs: Vec<PairError>,
}

fn check_synchronized(a: &Embeddings<'_>, b: &Embeddings<'_>) -> Result<(), MetricsError> {
    a.check_same_dim(b)?;
    if a.len() != b.len() {
        return Err(MetricsError::Unsynchronized {
            a_name: a.name().into(),
            a_len: a.len(),
            b_name: b.name().into(),
            b_len: b.len(),
        });
    }
    Ok(())
}

fn percent_from_indices(index: &[u32]) -> f64 {
    let len = index.len() as f64;
    let total: f64 = index
        .iter()
        .enumerate()
        .map(|(i, &j)| (i as f64 - j as f64).abs())
        .sum();
    100.0 * total / (len * len)
}

/// `AE(a, b)` in percent: how far, as a fraction of the demo, each frame of `a` lands from
/// its own time step when matched to its nearest neighbour in `b`. Not symmetric.
pub fn alignment_error(a: &Embeddings<'_>, b: &Embeddings<'_>) -> Result<f64, MetricsError> {
    check_synchronized(a, b)?;
    Ok(percent_from_indices(&nearest_neighbours(a, b)?.index))
}

/// Alignment error of a whole evaluation set in one call: `demos[d][v]` is view `v` of demo
/// `d`. Demos may differ in length and in view count (at least 2 each); the views of one demo
/// must have the same length and every view the same dimension.
pub fn alignment_error_set(demos: &[Vec<Embeddings<'_>>]) -> Result<AlignmentSet, MetricsError> {
    if demos.is_empty() {
        return Err(MetricsError::NoDemos);
    }
    let first = &demos[0];
    for (d, views) in demos.iter().enumerate() {
        if views.len() < 2 {
            return Err(MetricsError::TooFewViews {
                demo: d,
                views: views.len(),
            });
        }
        for view in views {
            first[0].check_same_dim(view)?;
            check_synchronized(&views[0], view)?;
        }
    }
    let isa = Isa::selected()?;
    let packed: Vec<Vec<PackedReference>> = demos
        .par_iter()
        .map(|views| {
            views
                .iter()
                .map(|v| PackedReference::new(v.data(), v.len(), v.dim(), Centre::OnReferenceMean))
                .collect()
        })
        .collect();
    let jobs: Vec<(usize, usize, usize)> = demos
        .iter()
        .enumerate()
        .flat_map(|(d, views)| {
            let n = views.len();
            (0..n).flat_map(move |q| (0..n).filter(move |&r| r != q).map(move |r| (d, q, r)))
        })
        .collect();
    let pairs: Vec<PairError> = jobs
        .par_iter()
        .map(|&(d, q, r)| {
            let found = nearest_with_packed(isa, &demos[d][q], &demos[d][r], &packed[d][r]);
            PairError {
                demo: d,
                query_view: q,
                reference_view: r,
                error: percent_from_indices(&found.index),
            }
        })
        .collect();
    let mean = pairs.iter().map(|p| p.error).sum::<f64>() / pairs.len() as f64;
    Ok(AlignmentSet { mean, pairs })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A strictly increasing 1-d path, lifted to 3-d so no two frames coincide.
    fn path(len: usize) -> Vec<f32> {
        (0..len)
            .flat_map(|i| {
                let t = i as f32;
                [t, (t * 0.3).sin(), 0.5 * t]
            })
            .collect()
    }

    #[test]
    fn identical_views_have_zero_error() {
        let x = path(40);
        let e = Embeddings::new("a", &x, 40, 3).unwrap();
        assert_eq!(alignment_error(&e, &e).unwrap(), 0.0);
    }

    #[test]
    fn reversed_view_gives_the_closed_form() {
        for len in [10usize, 11, 64] {
            let x = path(len);
            let reversed: Vec<f32> = x.chunks(3).rev().flatten().copied().collect();
            let a = Embeddings::new("a", &x, len, 3).unwrap();
            let b = Embeddings::new("b", &reversed, len, 3).unwrap();
            let l = len as f64;
            let want = if len % 2 == 0 {
                50.0
            } else {
                100.0 * (l * l - 1.0) / (2.0 * l * l)
            };
            let got = alignment_error(&a, &b).unwrap();
            assert!((got - want).abs() < 1e-9, "L={len}: {got} vs {want}");
        }
    }

    /// A smooth 32-d path `a` and a slightly noisy copy `b`, both shifted by `offset`: each
    /// frame of `a` is nearest its own frame of `b` (checked in f64), so the error is 0.
    fn shifted_views(offset: f32) -> (Vec<f32>, Vec<f32>) {
        let (len, dim) = (300usize, 32usize);
        let mut state = 12345u64;
        let mut noise = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f64 / (1u64 << 24) as f64) * 2.0 - 1.0
        };
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for i in 0..len {
            for k in 0..dim {
                let x = (0.005 * i as f64 * (k + 1) as f64 + k as f64).sin();
                a.push((x + offset as f64) as f32);
                b.push((x + 0.003 * noise() + offset as f64) as f32);
            }
        }
        (a, b)
    }

    fn f64_alignment_error(a: &[f32], b: &[f32], dim: usize) -> f64 {
        let index: Vec<u32> = a
            .chunks(dim)
            .map(|q| {
                let d = |r: &[f32]| -> f64 {
                    q.iter()
                        .zip(r)
                        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
                        .sum()
                };
                let (mut best, mut at) = (f64::INFINITY, 0u32);
                for (j, r) in b.chunks(dim).enumerate() {
                    if d(r) < best {
                        (best, at) = (d(r), j as u32);
                    }
                }
                at
            })
            .collect();
        percent_from_indices(&index)
    }

    #[test]
    fn a_common_offset_of_1000_leaves_zero_error_at_zero() {
        for offset in [0.0f32, 100.0, 1000.0, -1000.0] {
            let (a, b) = shifted_views(offset);
            assert_eq!(
                f64_alignment_error(&a, &b, 32),
                0.0,
                "offset {offset}: data"
            );
            let ea = Embeddings::new("a", &a, 300, 32).unwrap();
            let eb = Embeddings::new("b", &b, 300, 32).unwrap();
            for isa in Isa::supported() {
                let found = crate::nearest_neighbours_with(isa, &ea, &eb).unwrap();
                let got = percent_from_indices(&found.index);
                assert_eq!(got, 0.0, "offset {offset}, {isa:?}: {got} points");
            }
            let set = alignment_error_set(&[vec![ea, eb]]).unwrap();
            assert_eq!(set.mean, 0.0, "offset {offset}: set");
        }
    }

    #[test]
    fn set_averages_every_ordered_pair() {
        let x = path(10);
        let reversed: Vec<f32> = x.chunks(3).rev().flatten().copied().collect();
        let y = path(7);
        let demos = vec![
            vec![
                Embeddings::new("d0v0", &x, 10, 3).unwrap(),
                Embeddings::new("d0v1", &reversed, 10, 3).unwrap(),
            ],
            vec![
                Embeddings::new("d1v0", &y, 7, 3).unwrap(),
                Embeddings::new("d1v1", &y, 7, 3).unwrap(),
                Embeddings::new("d1v2", &y, 7, 3).unwrap(),
            ],
        ];
        let set = alignment_error_set(&demos).unwrap();
        assert_eq!(set.pairs.len(), 2 + 6);
        assert!((set.mean - 2.0 * 50.0 / 8.0).abs() < 1e-9, "{}", set.mean);
        assert_eq!(
            (set.pairs[1].query_view, set.pairs[1].reference_view),
            (1, 0)
        );
    }

    #[test]
    fn unsynchronized_views_are_an_error() {
        let x = path(10);
        let demos = vec![vec![
            Embeddings::new("demos[0][0]", &x, 10, 3).unwrap(),
            Embeddings::new("demos[0][1]", &x[..27], 9, 3).unwrap(),
        ]];
        let err = alignment_error_set(&demos).unwrap_err();
        assert!(err.to_string().contains("demos[0][1] has 9"), "{err}");
    }

    #[test]
    fn bad_input_is_rejected_on_construction() {
        let nan = [0.0f32, f32::NAN];
        assert!(matches!(
            Embeddings::new("a", &nan, 1, 2),
            Err(MetricsError::NonFinite {
                frame: 0,
                component: 1,
                ..
            })
        ));
        assert!(matches!(
            Embeddings::new("a", &[], 0, 2),
            Err(MetricsError::EmptySequence { .. })
        ));
        assert!(matches!(
            Embeddings::new("a", &nan, 3, 2),
            Err(MetricsError::ShapeMismatch { .. })
        ));
        assert!(matches!(
            alignment_error_set(&[]),
            Err(MetricsError::NoDemos)
        ));
        let one = vec![vec![Embeddings::new("a", &nan[..1], 1, 1).unwrap()]];
        assert!(matches!(
            alignment_error_set(&one),
            Err(MetricsError::TooFewViews { .. })
        ));
    }
}
