//! The register-tiled inner-product kernel shared by nearest neighbours and cosine similarity.
//!
//! The reference set is packed once into panels of [`PANEL`] columns stored dimension-major, so
//! that one vector load gives one dimension of 16 reference frames. A tile of `R` query rows is
//! multiplied against a strip of `C` reference columns with `R x C` accumulators held in
//! registers; the tile loops run over column blocks that stay in L1 while every query tile of
//! a row chunk passes over them. The generic code is compiled once per instruction set through
//! `#[target_feature]` wrappers and the best one is picked at run time.

use std::sync::OnceLock;

/// Reference columns per packed panel (one AVX-512 vector, two AVX2 vectors).
pub(crate) const PANEL: usize = 16;
/// Reference columns are padded to a multiple of this (the widest strip).
const MAX_STRIP: usize = 32;
/// Query rows per parallel task; a multiple of every tile height below.
pub(crate) const CHUNK_ROWS: usize = 48;
/// Strips per cache block: 256 columns x D = 32 is 32 KiB of packed reference.
const BLOCK_COLUMNS: usize = 256;

/// A reference set packed for the kernel, with padding columns that can never win.
pub(crate) struct PackedReference {
    panels: Vec<f32>,
    /// Squared norms, `+inf` for padding columns.
    sq_norms: Vec<f32>,
    cols: usize,
    dim: usize,
}

impl PackedReference {
    /// Packs `cols x dim` row-major values.
    pub(crate) fn new(data: &[f32], cols: usize, dim: usize) -> Self {
        let padded = cols.div_ceil(MAX_STRIP) * MAX_STRIP;
        let mut panels = vec![0.0f32; padded * dim];
        let mut sq_norms = vec![f32::INFINITY; padded];
        for (j, row) in data.chunks_exact(dim).enumerate() {
            let (panel, lane) = (j / PANEL, j % PANEL);
            for (k, &v) in row.iter().enumerate() {
                panels[panel * dim * PANEL + k * PANEL + lane] = v;
            }
            sq_norms[j] = row.iter().map(|v| v * v).sum();
        }
        Self {
            panels,
            sq_norms,
            cols,
            dim,
        }
    }

    fn padded_cols(&self) -> usize {
        self.sq_norms.len()
    }

    fn strip(&self, s: usize, width: usize) -> &[f32] {
        &self.panels[s * width * self.dim..(s + 1) * width * self.dim]
    }
}

/// The instruction set the kernels run with on this machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Isa {
    Avx512,
    Avx2Fma,
    Baseline,
}

fn detected_isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Isa::Avx2Fma;
            }
        }
        Isa::Baseline
    })
}

/// The name of the instruction set the kernels use here: `avx512f`, `avx2+fma` or `baseline`.
pub fn instruction_set() -> &'static str {
    match detected_isa() {
        Isa::Avx512 => "avx512f",
        Isa::Avx2Fma => "avx2+fma",
        Isa::Baseline => "baseline",
    }
}

/// `R x C` dot products of `R` query rows (row-major, stride `dim`) with one packed strip.
#[inline(always)]
fn dot_tile<const R: usize, const C: usize, const FMA: bool>(
    a: &[f32],
    dim: usize,
    strip: &[f32],
) -> [[f32; C]; R] {
    assert!(a.len() >= R * dim && strip.len() >= C * dim);
    let mut acc = [[0.0f32; C]; R];
    for k in 0..dim {
        for h in 0..C / PANEL {
            let offset = h * dim * PANEL + k * PANEL;
            let b = &strip[offset..offset + PANEL];
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av = a[r * dim + k];
                for (x, &bv) in acc_r[h * PANEL..(h + 1) * PANEL].iter_mut().zip(b) {
                    *x = if FMA {
                        av.mul_add(bv, *x)
                    } else {
                        av * bv + *x
                    };
                }
            }
        }
    }
    acc
}

/// Copies `rows` into a buffer whose row count is a multiple of `R`, zero-padded.
fn padded_tiles<const R: usize>(rows: &[f32], dim: usize) -> (Vec<f32>, usize) {
    let tiles = (rows.len() / dim).div_ceil(R);
    let mut padded = vec![0.0f32; tiles * R * dim];
    padded[..rows.len()].copy_from_slice(rows);
    (padded, tiles)
}

/// For each query row, the index of the reference column with the smallest
/// `|b|^2 - 2 a.b` (equivalently the smallest Euclidean distance); ties go to the lower index.
#[inline(always)]
fn nearest_chunk<const R: usize, const C: usize, const FMA: bool>(
    rows: &[f32],
    reference: &PackedReference,
    out: &mut [u32],
) {
    let dim = reference.dim;
    let (padded, tiles) = padded_tiles::<R>(rows, dim);
    let mut best_val = vec![[f32::INFINITY; C]; tiles * R];
    let mut best_idx = vec![[0u32; C]; tiles * R];
    let strips = reference.padded_cols() / C;
    let strips_per_block = (BLOCK_COLUMNS / C).max(1);
    for block in (0..strips).step_by(strips_per_block) {
        let block_end = (block + strips_per_block).min(strips);
        for t in 0..tiles {
            let a = &padded[t * R * dim..(t + 1) * R * dim];
            for s in block..block_end {
                let acc = dot_tile::<R, C, FMA>(a, dim, reference.strip(s, C));
                let norms = &reference.sq_norms[s * C..(s + 1) * C];
                for (r, acc_r) in acc.iter().enumerate() {
                    let values = &mut best_val[t * R + r];
                    let indices = &mut best_idx[t * R + r];
                    for c in 0..C {
                        let score = norms[c] - 2.0 * acc_r[c];
                        let better = score < values[c];
                        values[c] = if better { score } else { values[c] };
                        indices[c] = if better {
                            (s * C + c) as u32
                        } else {
                            indices[c]
                        };
                    }
                }
            }
        }
    }
    for (i, slot) in out.iter_mut().enumerate() {
        let (mut value, mut index) = (f32::INFINITY, u32::MAX);
        for (&v, &j) in best_val[i].iter().zip(&best_idx[i]) {
            if v < value || (v == value && j < index) {
                value = v;
                index = j;
            }
        }
        // Only reachable when every score overflowed to +inf: fall back to the first frame.
        *slot = if index == u32::MAX { 0 } else { index };
    }
}

/// Dot products of each query row with every reference column, written row-major into `out`.
#[inline(always)]
fn dot_chunk<const R: usize, const C: usize, const FMA: bool>(
    rows: &[f32],
    reference: &PackedReference,
    out: &mut [f32],
) {
    let dim = reference.dim;
    let cols = reference.cols;
    let n = rows.len() / dim;
    let (padded, tiles) = padded_tiles::<R>(rows, dim);
    let strips = reference.padded_cols() / C;
    let strips_per_block = (BLOCK_COLUMNS / C).max(1);
    for block in (0..strips).step_by(strips_per_block) {
        let block_end = (block + strips_per_block).min(strips);
        for t in 0..tiles {
            let a = &padded[t * R * dim..(t + 1) * R * dim];
            for s in block..block_end {
                let (c0, c1) = (s * C, ((s + 1) * C).min(cols));
                if c0 >= cols {
                    break;
                }
                let acc = dot_tile::<R, C, FMA>(a, dim, reference.strip(s, C));
                for (r, acc_r) in acc.iter().enumerate().take(n.saturating_sub(t * R)) {
                    let row = t * R + r;
                    out[row * cols + c0..row * cols + c1].copy_from_slice(&acc_r[..c1 - c0]);
                }
            }
        }
    }
}

macro_rules! dispatch {
    ($generic:ident, $avx512:ident, $avx2:ident, $out:ty) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        fn $avx512(rows: &[f32], reference: &PackedReference, out: &mut [$out]) {
            $generic::<8, 32, true>(rows, reference, out)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        fn $avx2(rows: &[f32], reference: &PackedReference, out: &mut [$out]) {
            $generic::<6, 16, true>(rows, reference, out)
        }

        impl PackedReference {
            /// Runs the kernel on one chunk of query rows with the best instruction set.
            pub(crate) fn $generic(&self, rows: &[f32], out: &mut [$out]) {
                match detected_isa() {
                    // SAFETY: the features were detected on this CPU.
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx512 => unsafe { $avx512(rows, self, out) },
                    // SAFETY: the features were detected on this CPU.
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx2Fma => unsafe { $avx2(rows, self, out) },
                    _ => $generic::<4, 16, false>(rows, self, out),
                }
            }
        }
    };
}

dispatch!(nearest_chunk, nearest_chunk_avx512, nearest_chunk_avx2, u32);
dispatch!(dot_chunk, dot_chunk_avx512, dot_chunk_avx2, f32);
