//! The register-tiled inner-product kernels shared by nearest neighbours and cosine similarity.
//!
//! The reference set is packed once into panels of [`PANEL`] columns stored dimension-major, so
//! that one vector load gives one dimension of 16 reference frames; a chunk of query rows is
//! packed into tiles of `R` rows, also dimension-major (for nearest neighbours both are first
//! centred on the reference set's mean, see [`Centre`]), so that the `R` values of one dimension
//! are adjacent and each is broadcast straight from memory. A tile of `R` query rows is
//! multiplied against a strip of `C` reference columns with `R x C` accumulators held in
//! registers, then the strip's scores are folded into the tile's running best (nearest
//! neighbours) or stored (cosine similarity).
//!
//! There is one hand-written kernel per instruction set: AVX-512F (12 x 32 tiles, 24 zmm
//! accumulators), AVX2 + FMA (6 x 16 tiles, 12 ymm accumulators) and a portable baseline
//! (2 x 16 tiles left to the compiler, no FMA). [`Isa::selected`] picks the best one the CPU
//! has, or the one named by the `CLFD_ISA` environment variable.

use std::mem::MaybeUninit;
use std::sync::OnceLock;

use crate::MetricsError;

/// Reference columns per packed panel (one AVX-512 vector, two AVX2 vectors).
pub(crate) const PANEL: usize = 16;
/// Reference columns are padded to a multiple of this (the widest strip).
const MAX_STRIP: usize = 32;
/// Query rows per parallel task; a multiple of every tile height below.
pub(crate) const CHUNK_ROWS: usize = 48;

/// An instruction set the metric kernels can run with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// AVX-512F: 12 x 32 tiles in zmm registers.
    Avx512,
    /// AVX2 and FMA: 6 x 16 tiles in ymm registers.
    Avx2,
    /// Portable Rust without FMA, whatever the compiler makes of it.
    Baseline,
}

/// The environment variable that forces a kernel path.
pub const ISA_VARIABLE: &str = "CLFD_ISA";

impl Isa {
    /// Every path, best first.
    pub const ALL: [Isa; 3] = [Isa::Avx512, Isa::Avx2, Isa::Baseline];

    /// The name used by `CLFD_ISA`: `avx512`, `avx2` or `baseline`.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Baseline => "baseline",
        }
    }

    /// The path called `name` (as [`Isa::name`] spells it, any case), if there is one.
    pub fn from_name(name: &str) -> Option<Isa> {
        Isa::ALL
            .into_iter()
            .find(|isa| isa.name().eq_ignore_ascii_case(name.trim()))
    }

    /// Whether this CPU can run the path.
    pub fn is_supported(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
            Isa::Baseline => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The paths this CPU can run, best first (always ends with [`Isa::Baseline`]).
    pub fn supported() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
    }

    /// The best path this CPU can run.
    pub fn detected() -> Isa {
        Isa::supported()[0]
    }

    /// The path the metric functions use: the one `CLFD_ISA` names, or else the detected one.
    ///
    /// Read once per process. An unknown name, or a path this CPU lacks, is an error (returned
    /// by every metric function) rather than a silent fall-back.
    pub fn selected() -> Result<Isa, MetricsError> {
        static SELECTED: OnceLock<Result<Isa, MetricsError>> = OnceLock::new();
        SELECTED
            .get_or_init(|| match std::env::var(ISA_VARIABLE) {
                Err(std::env::VarError::NotPresent) => Ok(Isa::detected()),
                Err(std::env::VarError::NotUnicode(value)) => Err(MetricsError::UnknownIsa {
                    origin: ISA_VARIABLE.into(),
                    name: value.to_string_lossy().into_owned(),
                }),
                Ok(value) if value.trim().is_empty() || value.trim() == "auto" => {
                    Ok(Isa::detected())
                }
                Ok(value) => parse_isa(ISA_VARIABLE, &value, &Isa::supported()),
            })
            .clone()
    }

    /// The path called `name` if this CPU can run it, else an error that says why and names
    /// the paths it can run.
    pub fn parse(name: &str) -> Result<Isa, MetricsError> {
        parse_isa("isa", name, &Isa::supported())
    }

    /// `Ok(self)` when this CPU can run the path, else an error naming `origin` and what it has.
    pub(crate) fn require(self, origin: &str) -> Result<Isa, MetricsError> {
        parse_isa(origin, self.name(), &Isa::supported())
    }
}

/// The path called `value`, checked against `supported`; `origin` names where `value` came from.
fn parse_isa(origin: &str, value: &str, supported: &[Isa]) -> Result<Isa, MetricsError> {
    let isa = Isa::from_name(value).ok_or_else(|| MetricsError::UnknownIsa {
        origin: origin.into(),
        name: value.into(),
    })?;
    if supported.contains(&isa) {
        Ok(isa)
    } else {
        Err(MetricsError::UnsupportedIsa {
            origin: origin.into(),
            name: isa.name().into(),
            available: supported
                .iter()
                .map(|i| i.name())
                .collect::<Vec<_>>()
                .join(", "),
        })
    }
}

/// The name of the path the kernels use here: `avx512`, `avx2` or `baseline`.
pub fn instruction_set() -> Result<&'static str, MetricsError> {
    Isa::selected().map(Isa::name)
}

/// Whether the kernels subtract the reference set's mean from both sets before the products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Centre {
    /// Nearest neighbours: distances do not change under a common shift, and `|b|^2 - 2 a.b`
    /// in f32 loses the differences between candidates when the shift is large (at an offset
    /// of 1000 the terms are ~3e7, whose f32 spacing is 2), so rank in centred coordinates.
    OnReferenceMean,
    /// Cosine similarity: the products themselves are the result.
    No,
}

/// A reference set packed for the kernels, with padding columns that can never win.
pub(crate) struct PackedReference {
    /// The per-dimension mean subtracted from both sets, if centred.
    mean: Option<Vec<f64>>,
    panels: Vec<f32>,
    /// Half the squared norms, `+inf` for padding columns: the nearest-neighbour score of a
    /// column is `|b|^2 / 2 - a.b`, which ranks as the squared distance does.
    half_sq_norms: Vec<f32>,
    cols: usize,
    dim: usize,
}

impl PackedReference {
    /// Packs `cols x dim` row-major values, centred on their own mean if asked.
    pub(crate) fn new(data: &[f32], cols: usize, dim: usize, centre: Centre) -> Self {
        let mean = (centre == Centre::OnReferenceMean).then(|| {
            let mut sum = vec![0.0f64; dim];
            for row in data.chunks_exact(dim) {
                sum.iter_mut()
                    .zip(row)
                    .for_each(|(s, &v)| *s += f64::from(v));
            }
            sum.iter().map(|s| s / cols as f64).collect::<Vec<f64>>()
        });
        let padded = cols.div_ceil(MAX_STRIP) * MAX_STRIP;
        let mut panels = vec![0.0f32; padded * dim];
        let mut half_sq_norms = vec![f32::INFINITY; padded];
        let mut centred = vec![0.0f32; dim];
        for (j, row) in data.chunks_exact(dim).enumerate() {
            centre_row(row, mean.as_deref(), &mut centred);
            let (panel, lane) = (j / PANEL, j % PANEL);
            for (k, &v) in centred.iter().enumerate() {
                panels[panel * dim * PANEL + k * PANEL + lane] = v;
            }
            half_sq_norms[j] = 0.5 * centred.iter().map(|v| v * v).sum::<f32>();
        }
        Self {
            mean,
            panels,
            half_sq_norms,
            cols,
            dim,
        }
    }

    /// Packs a chunk of query rows in tiles of `height`, centred as the reference is.
    fn queries(&self, rows: &[f32], height: usize) -> PackedQueries {
        PackedQueries::new(rows, self.dim, height, self.mean.as_deref())
    }

    /// Half the squared norm of each real column (centred as the panels are): the score of
    /// column `j` for a query is `half_sq_norms()[j] - dot(query, column j)`.
    pub(crate) fn half_sq_norms(&self) -> &[f32] {
        &self.half_sq_norms[..self.cols]
    }

    fn padded_cols(&self) -> usize {
        self.half_sq_norms.len()
    }

    /// Runs the nearest-neighbour kernel on one chunk of query rows (row-major), writing the
    /// index of the lowest-scoring reference column of each row; ties go to the lower index.
    pub(crate) fn nearest_chunk(&self, isa: Isa, rows: &[f32], out: &mut [u32]) {
        match isa {
            // SAFETY: an `Isa` other than the baseline reaches here only through
            // `Isa::selected` or `Isa::require`, which checked that the CPU has it.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { x86::nearest_avx512(self, rows, out) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { x86::nearest_avx2(self, rows, out) },
            _ => nearest_baseline(self, rows, out),
        }
    }

    /// Dot products of each query row with every reference column, row-major into `out`,
    /// which holds `rows x cols` values when it returns (every element is written). With
    /// `streaming`, whole aligned cache lines are written around the caches (for a matrix
    /// too large to stay in them, which then costs one memory pass instead of two).
    pub(crate) fn dot_chunk(
        &self,
        isa: Isa,
        rows: &[f32],
        out: &mut [MaybeUninit<f32>],
        streaming: bool,
    ) {
        match isa {
            // SAFETY: as in `nearest_chunk`.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { x86::dot_avx512(self, rows, out, streaming) },
            // SAFETY: as in `nearest_chunk`.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { x86::dot_avx2(self, rows, out, streaming) },
            _ => dot_baseline(self, rows, out),
        }
    }
}

/// Query rows packed into tiles of `height` rows, each tile dimension-major
/// (`tile[k * height + r]`), zero-padded to whole tiles.
struct PackedQueries {
    values: Vec<f32>,
    tiles: usize,
    rows: usize,
}

/// `row - mean`, each difference taken in f64 and rounded once; `row` itself without a mean.
fn centre_row(row: &[f32], mean: Option<&[f64]>, out: &mut [f32]) {
    match mean {
        Some(mean) => {
            for ((o, &v), &m) in out.iter_mut().zip(row).zip(mean) {
                *o = (f64::from(v) - m) as f32;
            }
        }
        None => out.copy_from_slice(row),
    }
}

impl PackedQueries {
    fn new(rows: &[f32], dim: usize, height: usize, mean: Option<&[f64]>) -> Self {
        let n = rows.len() / dim;
        let tiles = n.div_ceil(height);
        let mut values = vec![0.0f32; tiles * height * dim];
        let mut centred = vec![0.0f32; dim];
        for (i, row) in rows.chunks_exact(dim).enumerate() {
            centre_row(row, mean, &mut centred);
            let tile = &mut values[(i / height) * height * dim..];
            for (k, &v) in centred.iter().enumerate() {
                tile[k * height + i % height] = v;
            }
        }
        Self {
            values,
            tiles,
            rows: n,
        }
    }

    /// Tile `t`: `height x dim` values, dimension-major.
    fn tile(&self, t: usize) -> &[f32] {
        let size = self.values.len() / self.tiles;
        &self.values[t * size..(t + 1) * size]
    }
}

/// The lowest `(value, index)` of a row's per-lane bests; ties go to the lower index.
fn reduce_lanes(values: &[f32], indices: &[u32]) -> u32 {
    let (mut value, mut index) = (f32::INFINITY, u32::MAX);
    for (&v, &j) in values.iter().zip(indices) {
        if v < value || (v == value && j < index) {
            value = v;
            index = j;
        }
    }
    // Only reachable when every score overflowed to +inf: fall back to the first frame.
    if index == u32::MAX {
        0
    } else {
        index
    }
}

/// Baseline tile: 2 x 16 accumulators are 8 SSE registers, leaving room for the 4 loads of a
/// panel row (a taller tile spills on x86-64's 16 registers).
const BASE_R: usize = 2;
const BASE_C: usize = 16;

/// `R x C` dot products of a packed query tile with one panel.
#[inline(always)]
fn base_tile(a: &[f32], dim: usize, strip: &[f32]) -> [[f32; BASE_C]; BASE_R] {
    let (a, strip) = (&a[..dim * BASE_R], &strip[..dim * PANEL]);
    let mut acc = [[0.0f32; BASE_C]; BASE_R];
    for k in 0..dim {
        let ak: &[f32; BASE_R] = a[k * BASE_R..(k + 1) * BASE_R].try_into().unwrap();
        let bk: &[f32; BASE_C] = strip[k * PANEL..(k + 1) * PANEL].try_into().unwrap();
        for r in 0..BASE_R {
            for c in 0..BASE_C {
                acc[r][c] += ak[r] * bk[c];
            }
        }
    }
    acc
}

fn nearest_baseline(reference: &PackedReference, rows: &[f32], out: &mut [u32]) {
    let dim = reference.dim;
    let queries = reference.queries(rows, BASE_R);
    let strips = reference.padded_cols() / BASE_C;
    let mut best_val = [f32::INFINITY; BASE_R * BASE_C];
    let mut best_idx = [0u32; BASE_R * BASE_C];
    for t in 0..queries.tiles {
        best_val.fill(f32::INFINITY);
        best_idx.fill(0);
        let a = queries.tile(t);
        for s in 0..strips {
            let strip = &reference.panels[s * BASE_C * dim..(s + 1) * BASE_C * dim];
            let acc = base_tile(a, dim, strip);
            let norms = &reference.half_sq_norms[s * BASE_C..(s + 1) * BASE_C];
            for (r, acc_r) in acc.iter().enumerate() {
                let values = &mut best_val[r * BASE_C..(r + 1) * BASE_C];
                let indices = &mut best_idx[r * BASE_C..(r + 1) * BASE_C];
                for c in 0..BASE_C {
                    let score = norms[c] - acc_r[c];
                    if score < values[c] {
                        values[c] = score;
                        indices[c] = (s * BASE_C + c) as u32;
                    }
                }
            }
        }
        for r in 0..BASE_R.min(queries.rows - t * BASE_R) {
            out[t * BASE_R + r] = reduce_lanes(
                &best_val[r * BASE_C..(r + 1) * BASE_C],
                &best_idx[r * BASE_C..(r + 1) * BASE_C],
            );
        }
    }
}

fn dot_baseline(reference: &PackedReference, rows: &[f32], out: &mut [MaybeUninit<f32>]) {
    let (dim, cols) = (reference.dim, reference.cols);
    let queries = reference.queries(rows, BASE_R);
    let strips = cols.div_ceil(BASE_C);
    for t in 0..queries.tiles {
        let a = queries.tile(t);
        for s in 0..strips {
            let strip = &reference.panels[s * BASE_C * dim..(s + 1) * BASE_C * dim];
            let acc = base_tile(a, dim, strip);
            let (c0, c1) = (s * BASE_C, ((s + 1) * BASE_C).min(cols));
            for (r, acc_r) in acc.iter().enumerate().take(queries.rows - t * BASE_R) {
                let row = t * BASE_R + r;
                let dst = &mut out[row * cols + c0..row * cols + c1];
                // SAFETY: `dst` holds `c1 - c0` values and `acc_r` at least as many; `f32` and
                // `MaybeUninit<f32>` have the same layout.
                unsafe {
                    std::ptr::copy_nonoverlapping(
                        acc_r.as_ptr(),
                        dst.as_mut_ptr().cast(),
                        dst.len(),
                    )
                };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! The AVX-512 and AVX2 kernels. Every function here is `unsafe` only because it must run
    //! on a CPU with its target features; the memory accesses stay inside the slices given.

    use std::arch::x86_64::*;
    use std::mem::MaybeUninit;

    use super::{reduce_lanes, PackedReference, PANEL};

    const R512: usize = 12;
    const C512: usize = 32;
    const R256: usize = 6;
    const C256: usize = 16;

    /// `acc[r][h] = sum_k a[k * R512 + r] * panel_h[k]` for the two panels of strip `s`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn tile_avx512(a: &[f32], reference: &PackedReference, s: usize) -> [[__m512; 2]; R512] {
        let dim = reference.dim;
        let strip = &reference.panels[s * C512 * dim..(s + 1) * C512 * dim];
        assert!(a.len() >= R512 * dim && strip.len() >= C512 * dim);
        let (a, b0) = (a.as_ptr(), strip.as_ptr());
        // SAFETY: `b0 + dim * PANEL` starts the strip's second panel, inside `strip`.
        let b1 = unsafe { b0.add(dim * PANEL) };
        let mut acc = [[_mm512_setzero_ps(); 2]; R512];
        for k in 0..dim {
            // SAFETY: `k < dim`, so both panels' row `k` and the tile's column `k` are in
            // bounds by the assertion above.
            unsafe {
                let x0 = _mm512_loadu_ps(b0.add(k * PANEL));
                let x1 = _mm512_loadu_ps(b1.add(k * PANEL));
                let ak = a.add(k * R512);
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_ps(*ak.add(r));
                    acc_r[0] = _mm512_fmadd_ps(av, x0, acc_r[0]);
                    acc_r[1] = _mm512_fmadd_ps(av, x1, acc_r[1]);
                }
            }
        }
        acc
    }

    /// `acc[r][h] = sum_k a[k * R256 + r] * strip_s[k][8h..8h + 8]` for the panel `s`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn tile_avx2(a: &[f32], reference: &PackedReference, s: usize) -> [[__m256; 2]; R256] {
        let dim = reference.dim;
        let strip = &reference.panels[s * C256 * dim..(s + 1) * C256 * dim];
        assert!(a.len() >= R256 * dim && strip.len() >= C256 * dim);
        let (a, b) = (a.as_ptr(), strip.as_ptr());
        let mut acc = [[_mm256_setzero_ps(); 2]; R256];
        for k in 0..dim {
            // SAFETY: `k < dim`: in bounds by the assertion above.
            unsafe {
                let x0 = _mm256_loadu_ps(b.add(k * PANEL));
                let x1 = _mm256_loadu_ps(b.add(k * PANEL + 8));
                let ak = a.add(k * R256);
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let av = _mm256_broadcast_ss(&*ak.add(r));
                    acc_r[0] = _mm256_fmadd_ps(av, x0, acc_r[0]);
                    acc_r[1] = _mm256_fmadd_ps(av, x1, acc_r[1]);
                }
            }
        }
        acc
    }

    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) fn nearest_avx512(reference: &PackedReference, rows: &[f32], out: &mut [u32]) {
        let queries = reference.queries(rows, R512);
        let strips = reference.padded_cols() / C512;
        let mut best_val = [f32::INFINITY; R512 * C512];
        let mut best_idx = [0u32; R512 * C512];
        let lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        for t in 0..queries.tiles {
            best_val.fill(f32::INFINITY);
            best_idx.fill(0);
            let a = queries.tile(t);
            for s in 0..strips {
                let acc = tile_avx512(a, reference, s);
                let norms = &reference.half_sq_norms[s * C512..(s + 1) * C512];
                // SAFETY: `norms` holds 32 values; `best_val` and `best_idx` hold 32 per row
                // and `r < R512`.
                unsafe {
                    let hn = [
                        _mm512_loadu_ps(norms.as_ptr()),
                        _mm512_loadu_ps(norms.as_ptr().add(PANEL)),
                    ];
                    let base = _mm512_add_epi32(_mm512_set1_epi32((s * C512) as i32), lane);
                    let col = [
                        base,
                        _mm512_add_epi32(base, _mm512_set1_epi32(PANEL as i32)),
                    ];
                    for (r, acc_r) in acc.iter().enumerate() {
                        for h in 0..2 {
                            let at = r * C512 + h * PANEL;
                            let score = _mm512_sub_ps(hn[h], acc_r[h]);
                            let vp = best_val.as_mut_ptr().add(at);
                            let better =
                                _mm512_cmp_ps_mask::<_CMP_LT_OQ>(score, _mm512_loadu_ps(vp));
                            _mm512_mask_storeu_ps(vp, better, score);
                            _mm512_mask_storeu_epi32(
                                best_idx.as_mut_ptr().add(at).cast(),
                                better,
                                col[h],
                            );
                        }
                    }
                }
            }
            for r in 0..R512.min(queries.rows - t * R512) {
                out[t * R512 + r] = reduce_lanes(
                    &best_val[r * C512..(r + 1) * C512],
                    &best_idx[r * C512..(r + 1) * C512],
                );
            }
        }
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn nearest_avx2(reference: &PackedReference, rows: &[f32], out: &mut [u32]) {
        let queries = reference.queries(rows, R256);
        let strips = reference.padded_cols() / C256;
        let mut best_val = [f32::INFINITY; R256 * C256];
        let mut best_idx = [0u32; R256 * C256];
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        for t in 0..queries.tiles {
            best_val.fill(f32::INFINITY);
            best_idx.fill(0);
            let a = queries.tile(t);
            for s in 0..strips {
                let acc = tile_avx2(a, reference, s);
                let norms = &reference.half_sq_norms[s * C256..(s + 1) * C256];
                // SAFETY: `norms` holds 16 values; `best_val` and `best_idx` 16 per row.
                unsafe {
                    let hn = [
                        _mm256_loadu_ps(norms.as_ptr()),
                        _mm256_loadu_ps(norms.as_ptr().add(8)),
                    ];
                    let base = _mm256_add_epi32(_mm256_set1_epi32((s * C256) as i32), lane);
                    let col = [
                        _mm256_castsi256_ps(base),
                        _mm256_castsi256_ps(_mm256_add_epi32(base, _mm256_set1_epi32(8))),
                    ];
                    for (r, acc_r) in acc.iter().enumerate() {
                        for h in 0..2 {
                            let at = r * C256 + h * 8;
                            let score = _mm256_sub_ps(hn[h], acc_r[h]);
                            let vp = best_val.as_mut_ptr().add(at);
                            let ip = best_idx.as_mut_ptr().add(at).cast::<f32>();
                            let old = _mm256_loadu_ps(vp);
                            let better = _mm256_cmp_ps::<_CMP_LT_OQ>(score, old);
                            _mm256_storeu_ps(vp, _mm256_blendv_ps(old, score, better));
                            let old_idx = _mm256_loadu_ps(ip);
                            _mm256_storeu_ps(ip, _mm256_blendv_ps(old_idx, col[h], better));
                        }
                    }
                }
            }
            for r in 0..R256.min(queries.rows - t * R256) {
                out[t * R256 + r] = reduce_lanes(
                    &best_val[r * C256..(r + 1) * C256],
                    &best_idx[r * C256..(r + 1) * C256],
                );
            }
        }
    }

    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) fn dot_avx512(
        reference: &PackedReference,
        rows: &[f32],
        out: &mut [MaybeUninit<f32>],
        streaming: bool,
    ) {
        let cols = reference.cols;
        let queries = reference.queries(rows, R512);
        assert!(out.len() >= queries.rows * cols);
        let strips = cols.div_ceil(C512);
        for t in 0..queries.tiles {
            let a = queries.tile(t);
            let valid_rows = R512.min(queries.rows - t * R512);
            for s in 0..strips {
                let acc = tile_avx512(a, reference, s);
                for (h, c0) in [(0, s * C512), (1, s * C512 + PANEL)] {
                    if c0 >= cols {
                        break;
                    }
                    let mask: __mmask16 = if c0 + PANEL <= cols {
                        0xffff
                    } else {
                        (1u16 << (cols - c0)) - 1
                    };
                    for (r, acc_r) in acc.iter().enumerate().take(valid_rows) {
                        let row = t * R512 + r;
                        // SAFETY: the masked lanes are columns `c0..min(c0 + 16, cols)` of a
                        // row below `queries.rows`, inside `out` by the assertion above.
                        unsafe {
                            let at = out.as_mut_ptr().add(row * cols + c0).cast::<f32>();
                            if streaming && mask == 0xffff && (at as usize) & 63 == 0 {
                                // A whole cache line that is not read again: a streaming
                                // store skips reading it in first.
                                _mm512_stream_ps(at, acc_r[h]);
                            } else {
                                _mm512_mask_storeu_ps(at, mask, acc_r[h]);
                            }
                        }
                    }
                }
            }
        }
        // Streaming stores are weakly ordered: make them visible before returning.
        _mm_sfence();
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn dot_avx2(
        reference: &PackedReference,
        rows: &[f32],
        out: &mut [MaybeUninit<f32>],
        streaming: bool,
    ) {
        let cols = reference.cols;
        let queries = reference.queries(rows, R256);
        assert!(out.len() >= queries.rows * cols);
        let strips = cols.div_ceil(C256);
        for t in 0..queries.tiles {
            let a = queries.tile(t);
            let valid_rows = R256.min(queries.rows - t * R256);
            for s in 0..strips {
                let acc = tile_avx2(a, reference, s);
                for (h, c0) in [(0, s * C256), (1, s * C256 + 8)] {
                    if c0 >= cols {
                        break;
                    }
                    let width = (cols - c0).min(8);
                    for (r, acc_r) in acc.iter().enumerate().take(valid_rows) {
                        let at = (t * R256 + r) * cols + c0;
                        let ptr = out[at..].as_mut_ptr().cast::<f32>();
                        if width == 8 && streaming && (ptr as usize) & 31 == 0 {
                            // SAFETY: columns `c0..c0 + 8` of a valid row, 32-byte aligned.
                            unsafe { _mm256_stream_ps(ptr, acc_r[h]) };
                        } else if width == 8 {
                            // SAFETY: columns `c0..c0 + 8` of a valid row, inside `out`.
                            unsafe { _mm256_storeu_ps(ptr, acc_r[h]) };
                        } else {
                            let mut lanes = [0.0f32; 8];
                            // SAFETY: `lanes` holds 8 values.
                            unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc_r[h]) };
                            for (o, &v) in out[at..at + width].iter_mut().zip(&lanes) {
                                o.write(v);
                            }
                        }
                    }
                }
            }
        }
        // Streaming stores are weakly ordered: make them visible before returning.
        _mm_sfence();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_refused() {
        for isa in Isa::ALL {
            assert_eq!(Isa::from_name(isa.name()), Some(isa));
        }
        assert_eq!(Isa::from_name(" AVX2 "), Some(Isa::Avx2));
        let err = parse_isa("CLFD_ISA", "sse9", &Isa::ALL).unwrap_err();
        assert_eq!(
            err.to_string(),
            "CLFD_ISA: unknown instruction set \"sse9\" (expected avx512, avx2 or baseline)"
        );
    }

    #[test]
    fn a_path_the_cpu_lacks_is_refused_naming_what_it_has() {
        let err = parse_isa("CLFD_ISA", "avx512", &[Isa::Avx2, Isa::Baseline]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "CLFD_ISA: this CPU cannot run the avx512 kernels (it can run: avx2, baseline)"
        );
        assert_eq!(
            parse_isa("CLFD_ISA", "avx2", &[Isa::Avx2, Isa::Baseline]),
            Ok(Isa::Avx2)
        );
    }

    #[test]
    fn baseline_is_always_supported_and_last() {
        let supported = Isa::supported();
        assert_eq!(supported.last(), Some(&Isa::Baseline));
        assert_eq!(Isa::detected(), supported[0]);
    }
}
