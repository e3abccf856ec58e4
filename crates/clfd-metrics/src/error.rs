//! The one error type of this crate: every variant is bad input, named after the argument
//! (or after `CLFD_ISA`, for a kernel path this CPU cannot run).

/// Why a metric could not be computed. Each message names the offending argument.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    #[error("{name}: sequence is empty (0 frames)")]
    EmptySequence { name: String },
    #[error("{name}: embedding dimension is 0")]
    ZeroDimension { name: String },
    #[error("{name}: holds {values} values, which is not {rows} x {dim}")]
    ShapeMismatch {
        name: String,
        values: usize,
        rows: usize,
        dim: usize,
    },
    #[error("{name}: value {value} at frame {frame}, dimension {component} is not finite")]
    NonFinite {
        name: String,
        value: f32,
        frame: usize,
        component: usize,
    },
    #[error("embedding dimensions differ: {a_name} has D = {a_dim}, {b_name} has D = {b_dim}")]
    DimensionMismatch {
        a_name: String,
        a_dim: usize,
        b_name: String,
        b_dim: usize,
    },
    #[error(
        "views must be synchronized (same number of frames): {a_name} has {a_len}, {b_name} has {b_len}"
    )]
    Unsynchronized {
        a_name: String,
        a_len: usize,
        b_name: String,
        b_len: usize,
    },
    #[error("demos[{demo}] has {views} view(s); alignment needs at least 2")]
    TooFewViews { demo: usize, views: usize },
    #[error("no demos given")]
    NoDemos,
    #[error("k: must be at least 1 neighbour")]
    ZeroNeighbours,
    #[error("pairs[{pair}] names sequence {sequence}, but there are {sequences}")]
    PairOutOfRange {
        pair: usize,
        sequence: usize,
        sequences: usize,
    },
    #[error("out: holds {values} values, which is not {rows} x {cols}")]
    OutputSize {
        values: usize,
        rows: usize,
        cols: usize,
    },
    #[error("{origin}: unknown instruction set {name:?} (expected avx512, avx2 or baseline)")]
    UnknownIsa { origin: String, name: String },
    #[error("{origin}: this CPU cannot run the {name} kernels (it can run: {available})")]
    UnsupportedIsa {
        origin: String,
        name: String,
        available: String,
    },
}
