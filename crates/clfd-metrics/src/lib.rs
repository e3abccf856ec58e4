//! Alignment error, nearest neighbours (and the k nearest, for retrieval), Kendall's tau of
//! nearest-neighbour alignment and cosine similarity over sequences of embeddings.
//!
//! Every function takes [`Embeddings`]: a borrowed, row-major `L x D` block of finite `f32`
//! values. The work is split over rows and over view pairs with rayon, and the inner loops are
//! written once per instruction set (AVX-512, AVX2+FMA, portable baseline) and chosen at run
//! time ([`Isa::selected`]; `CLFD_ISA=avx512|avx2|baseline` forces one).

mod alignment;
mod embeddings;
mod error;
mod kendall;
mod kernel;
mod neighbours;
mod similarity;

pub use alignment::{alignment_error, alignment_error_set, AlignmentSet, PairError};
pub use embeddings::Embeddings;
pub use error::MetricsError;
pub use kendall::{alignment_kendall_tau, alignment_kendall_tau_pairs, kendall_tau};
pub use kernel::{instruction_set, Isa, ISA_VARIABLE};
pub use neighbours::{
    k_nearest_neighbours, k_nearest_neighbours_with, nearest_neighbours, nearest_neighbours_with,
    KNeighbours, Neighbours,
};
pub use similarity::{cosine_similarity, cosine_similarity_into, cosine_similarity_with};
