//! Alignment error, nearest neighbours and cosine similarity over sequences of embeddings.
//!
//! Every function takes [`Embeddings`]: a borrowed, row-major `L x D` block of finite `f32`
//! values. The work is split over rows and over view pairs with rayon, and the inner loops are
//! written once per instruction set (AVX-512, AVX2+FMA, portable baseline) and chosen at run
//! time ([`Isa::selected`]; `CLFD_ISA=avx512|avx2|baseline` forces one).

mod alignment;
mod embeddings;
mod error;
mod kernel;
mod neighbours;
mod similarity;

pub use alignment::{alignment_error, alignment_error_set, AlignmentSet, PairError};
pub use embeddings::Embeddings;
pub use error::MetricsError;
pub use kernel::{instruction_set, Isa, ISA_VARIABLE};
pub use neighbours::{nearest_neighbours, nearest_neighbours_with, Neighbours};
pub use similarity::{cosine_similarity, cosine_similarity_into, cosine_similarity_with};
