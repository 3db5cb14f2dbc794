//! The cached sampler's kernels (issue L item 2): matrix products without gemm's packing, and
//! the softmax, GELU and RMS scale of a step 8 lanes at a time.
//!
//! A denoising step multiplies ~11 action tokens by the action expert's weights and 44 query
//! rows (4 heads x 11 tokens) by the cached keys and values. For products that small `gemm`
//! spends about as long packing its operands as multiplying (`perf` of the plan's steps:
//! `gemm_common::..::vectorize` 31%, its microkernels 33%). [`rows_by_vectors`] reads both
//! operands where they lie: 6 rows of A broadcast, scalar by scalar, against 2 AVX2 vectors of
//! B's row, 12 accumulators. B must be row-major, so [`crate::denoise_plan`] packs the
//! weights as `W^T` in panels of 16 columns ([`pack_panels`]: once per load in the
//! flow-denoiser, `ExpertLayout`) and keeps the cached keys transposed (`K^T`).
//!
//! Every output is one sequential FMA sum over `k` (then times `alpha`): its rounding differs
//! from gemm's by a few ulps.

/// `c[i * ldc + j] (+)= alpha * sum_kk a[i * lda + kk] * b[kk * ldb + j]` for `i < m`, `j < n`.
/// Each of B's `k` rows must be readable to column `n` rounded up to 8 (pad it).
///
/// # Panics
/// When a slice is shorter than those indices need (a caller's layout bug).
pub(crate) fn rows_by_vectors(
    (m, n, k): (usize, usize, usize),
    (a, lda): (&[f32], usize),
    (b, ldb): (&[f32], usize),
    (c, ldc): (&mut [f32], usize),
    alpha: f32,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let n8 = n.div_ceil(8) * 8;
    assert!(
        lda >= k
            && ldc >= n
            && ldb >= n
            && a.len() >= (m - 1) * lda + k
            && c.len() >= (m - 1) * ldc + n
            && (k == 0 || b.len() >= (k - 1) * ldb + n8),
        "rows_by_vectors: a {m}x{k} by {k}x{n} product does not fit its buffers"
    );
    crate::fused::count_macs(m * n * k);
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 + FMA present; the assert above bounds every index the kernel reads
        // (A's rows over k, B's rows over n8 columns) and writes (C's rows over n columns).
        unsafe { avx2::product((m, n, k), (a.as_ptr(), lda), (b.as_ptr(), ldb), (c, ldc), alpha, accumulate) };
        return;
    }
    for i in 0..m {
        for j in 0..n {
            let s = (0..k).fold(0f32, |s, kk| a[i * lda + kk].mul_add(b[kk * ldb + j], s)) * alpha;
            let d = &mut c[i * ldc + j];
            *d = if accumulate { *d + s } else { s };
        }
    }
}

/// `row = softmax(row + mask)` over one attention row of the cached sampler, the max, the
/// exponentials ([`crate::fused::exp_f32`]'s steps, the same value for every finite input) and
/// the sum 8 lanes at a time: as `fused::softmax_in_place` wrote them, a running max and a
/// running sum over a 55-key row are chains of dependent operations, 22% of a step's time. The
/// sum rounds differently from that running sum.
pub(crate) fn masked_softmax(row: &mut [f32], mask: &[f32]) {
    assert!(mask.len() >= row.len(), "masked_softmax: a mask of {} for a row of {}", mask.len(), row.len());
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 + FMA present; the kernel reads and writes row[..n], reads mask[..n].
        unsafe { avx2::masked_softmax(row, mask) };
        return;
    }
    row.iter_mut().zip(mask).for_each(|(x, m)| *x += m);
    crate::fused::softmax_in_place(row);
}

/// `g = gelu(g) * u` (the tanh GELU of `fused::gelu_and_grad`, the same operations 8 lanes at a
/// time: the same values), the gated MLP's activation in a step. As a scalar loop its division
/// per element was 4% of a step.
pub(crate) fn gelu_times(g: &mut [f32], u: &[f32]) {
    assert!(u.len() >= g.len(), "gelu_times: {} gates for {} values", u.len(), g.len());
    let n8 = g.len() / 8 * 8;
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 present; reads and writes g[..n8], reads u[..n8].
        unsafe { avx2::gelu_times(&mut g[..n8], &u[..n8]) };
        g[n8..].iter_mut().zip(&u[n8..]).for_each(|(a, u)| *a = crate::fused::gelu_and_grad(*a).0 * u);
        return;
    }
    g.iter_mut().zip(u).for_each(|(a, u)| *a = crate::fused::gelu_and_grad(*a).0 * u);
}

/// `1 / sqrt(mean(row^2) + eps)` with the squares summed in 8 lanes (`fused::rms_scale`'s
/// running sum over a 64-wide row is a chain of dependent adds; this rounds differently).
pub(crate) fn rms_scale8(row: &[f32], eps: f32) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = row.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().map(|v| v * v).sum();
    for c in chunks {
        for l in 0..8 {
            acc[l] += c[l] * c[l];
        }
    }
    let ms = (acc.iter().sum::<f32>() + tail) / row.len() as f32;
    1.0 / (ms + eps).sqrt()
}

/// Columns per panel of [`pack_panels`].
pub(crate) const PANEL: usize = 16;

/// `B [k, n]` (element `(kk, j)` at `b[kk * ldb + j * cs]`) packed for
/// [`rows_by_panels`]: panels of 16 columns, each `k` rows of 16 values, contiguous, the last
/// panel padded with zeros. A step then streams each panel from memory in order (a weight
/// read row by row with a 512-byte stride came from L2/L3 a line per row, the FMAs waiting).
pub(crate) fn pack_panels(b: &[f32], (k, n): (usize, usize), (ldb, cs): (usize, usize)) -> Vec<f32> {
    let panels = n.div_ceil(PANEL);
    let mut out = vec![0f32; panels * k * PANEL];
    if k == 0 || n == 0 {
        return out;
    }
    #[cfg(target_arch = "x86_64")]
    if ldb == 1 && k % 8 == 0 && n % 8 == 0 && has_avx2_fma() && b.len() >= (n - 1) * cs + k && cs >= k {
        // SAFETY: AVX2 present; rows j < n of W (at j * cs, k values each) are inside `b`
        // (checked), and `out` holds ceil(n / 16) panels of k x 16.
        unsafe { avx2::pack_transposed(b, (k, n), cs, &mut out) };
        return out;
    }
    for (p, panel) in out.chunks_exact_mut(k * PANEL).enumerate() {
        for c in 0..(n - p * PANEL).min(PANEL) {
            let j = p * PANEL + c;
            if ldb == 1 {
                // Column j of B is contiguous (B = W^T: row j of W): read it in order.
                for (dst, v) in panel.chunks_exact_mut(PANEL).zip(&b[j * cs..j * cs + k]) {
                    dst[c] = *v;
                }
            } else {
                for (kk, dst) in panel.chunks_exact_mut(PANEL).enumerate() {
                    dst[c] = b[kk * ldb + j * cs];
                }
            }
        }
    }
    out
}

/// [`rows_by_vectors`] with B packed by [`pack_panels`].
pub(crate) fn rows_by_panels(
    (m, n, k): (usize, usize, usize),
    (a, lda): (&[f32], usize),
    panels: &[f32],
    (c, ldc): (&mut [f32], usize),
    alpha: f32,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        lda >= k
            && ldc >= n
            && a.len() >= (m - 1) * lda + k
            && c.len() >= (m - 1) * ldc + n
            && panels.len() >= n.div_ceil(PANEL) * k * PANEL,
        "rows_by_panels: a {m}x{k} by {k}x{n} product does not fit its buffers"
    );
    crate::fused::count_macs(m * n * k);
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        for p in 0..n.div_ceil(PANEL) {
            let j0 = p * PANEL;
            let cols = (n - j0).min(PANEL);
            // SAFETY: AVX2 + FMA present; panel p holds k rows of 16 readable values, and C's
            // columns j0..j0 + cols of every row are inside `c` (the assert above).
            unsafe {
                avx2::product(
                    (m, cols, k),
                    (a.as_ptr(), lda),
                    (panels.as_ptr().add(p * k * PANEL), PANEL),
                    (&mut c[j0..], ldc),
                    alpha,
                    accumulate,
                )
            };
        }
        return;
    }
    for i in 0..m {
        for j in 0..n {
            let (p, cc) = (j / PANEL, j % PANEL);
            let s = (0..k).fold(0f32, |s, kk| a[i * lda + kk].mul_add(panels[(p * k + kk) * PANEL + cc], s)) * alpha;
            let d = &mut c[i * ldc + j];
            *d = if accumulate { *d + s } else { s };
        }
    }
}

fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// Rows per tile: 6 rows x 2 vectors = 12 accumulators, 2 for B's row and 1 broadcast
    /// (AVX2 has 16 registers).
    const MR: usize = 6;

    /// Where a tile's sums go: straight into C (`dst` with row stride `ld`, all `8 V` columns
    /// inside it), or into a scratch tile (row stride 16) for a ragged last column block.
    #[derive(Clone, Copy)]
    pub(super) struct Dst {
        ptr: *mut f32,
        ld: usize,
        accumulate: bool,
    }

    /// One tile: `acc[r][v] = sum_kk A[r][kk] * B[kk][8v..8v+8]` for `R` rows and `V` vectors,
    /// written times `alpha` to `dst` (added to what it holds when `accumulate`).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile<const R: usize, const V: usize>(
        k: usize,
        (a, lda): (*const f32, usize),
        (b, ldb): (*const f32, usize),
        alpha: f32,
        dst: Dst,
    ) {
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for kk in 0..k {
            let row = b.add(kk * ldb);
            let mut bv = [_mm256_setzero_ps(); V];
            for (v, x) in bv.iter_mut().enumerate() {
                *x = _mm256_loadu_ps(row.add(8 * v));
            }
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let s = _mm256_set1_ps(*a.add(r * lda + kk));
                for v in 0..V {
                    acc_r[v] = _mm256_fmadd_ps(s, bv[v], acc_r[v]);
                }
            }
        }
        let al = _mm256_set1_ps(alpha);
        for (r, acc_r) in acc.iter().enumerate() {
            for (v, x) in acc_r.iter().enumerate() {
                let p = dst.ptr.add(r * dst.ld + 8 * v);
                let y = _mm256_mul_ps(*x, al);
                _mm256_storeu_ps(p, if dst.accumulate { _mm256_add_ps(_mm256_loadu_ps(p), y) } else { y });
            }
        }
    }

    /// See [`super::gelu_times`]; `g.len()` a multiple of 8, `u` at least as long.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gelu_times(g: &mut [f32], u: &[f32]) {
        let set = _mm256_set1_ps;
        let (gp, up) = (g.as_mut_ptr(), u.as_ptr());
        let mut j = 0;
        while j + 8 <= g.len() {
            let x = _mm256_loadu_ps(gp.add(j));
            // fused::gelu_and_grad: t = tanh(C x (1 + A x^2)), y = 0.5 x (1 + t); tanh_via_exp:
            // 1 - 2 / (e^{2z} + 1).
            let x2 = _mm256_mul_ps(x, x);
            let inner = _mm256_mul_ps(
                _mm256_mul_ps(set(crate::fused::GELU_C), x),
                _mm256_add_ps(set(1.0), _mm256_mul_ps(set(crate::fused::GELU_A), x2)),
            );
            let e = exp8(_mm256_mul_ps(set(2.0), inner));
            let t = _mm256_sub_ps(set(1.0), _mm256_div_ps(set(2.0), _mm256_add_ps(e, set(1.0))));
            let y = _mm256_mul_ps(_mm256_mul_ps(set(0.5), x), _mm256_add_ps(set(1.0), t));
            _mm256_storeu_ps(gp.add(j), _mm256_mul_ps(y, _mm256_loadu_ps(up.add(j))));
            j += 8;
        }
    }

    /// [`exp8`], and 0 below `EXP_FLOOR` as the softmax takes it.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn exp8_floored(z: __m256) -> __m256 {
        let e = exp8(z);
        // z < floor (false for NaN) -> 0.
        let below = _mm256_cmp_ps::<_CMP_LT_OQ>(z, _mm256_set1_ps(crate::fused::EXP_FLOOR));
        _mm256_blendv_ps(e, _mm256_setzero_ps(), below)
    }

    /// `crate::fused::exp_f32` on 8 lanes, operation for operation (no fused multiply-adds, as
    /// the scalar form has none): the same value for every input.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn exp8(z: __m256) -> __m256 {
        use crate::fused::{EXP_CLAMP, EXP_LN2_HI, EXP_LN2_LO, EXP_LOG2E, EXP_POLY, EXP_ROUND};
        let set = _mm256_set1_ps;
        // max/min return their second operand when one is NaN: NaN stays NaN, as `clamp` keeps it.
        let x = _mm256_min_ps(set(EXP_CLAMP.1), _mm256_max_ps(set(EXP_CLAMP.0), z));
        let t = _mm256_add_ps(_mm256_mul_ps(x, set(EXP_LOG2E)), set(EXP_ROUND));
        let n = _mm256_sub_ps(t, set(EXP_ROUND));
        let r = _mm256_sub_ps(_mm256_sub_ps(x, _mm256_mul_ps(n, set(EXP_LN2_HI))), _mm256_mul_ps(n, set(EXP_LN2_LO)));
        let mut p = set(EXP_POLY[0]);
        for c in &EXP_POLY[1..] {
            p = _mm256_add_ps(_mm256_mul_ps(p, r), set(*c));
        }
        let er = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(p, _mm256_mul_ps(r, r)), r), set(1.0));
        let ni = _mm256_sub_epi32(_mm256_castps_si256(t), _mm256_set1_epi32(EXP_ROUND.to_bits() as i32));
        let scale = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(ni, _mm256_set1_epi32(127))));
        _mm256_mul_ps(er, scale)
    }

    /// See [`super::masked_softmax`].
    ///
    /// # Safety
    /// AVX2 and FMA present; `mask.len() >= row.len()`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn masked_softmax(row: &mut [f32], mask: &[f32]) {
        let n = row.len();
        let n8 = n / 8 * 8;
        let (rp, mp) = (row.as_mut_ptr(), mask.as_ptr());
        let mut mx = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut j = 0;
        while j < n8 {
            let x = _mm256_add_ps(_mm256_loadu_ps(rp.add(j)), _mm256_loadu_ps(mp.add(j)));
            _mm256_storeu_ps(rp.add(j), x);
            mx = _mm256_max_ps(mx, x);
            j += 8;
        }
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), mx);
        let mut max = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for j in n8..n {
            *rp.add(j) += *mp.add(j);
            max = max.max(*rp.add(j));
        }
        let mv = _mm256_set1_ps(max);
        let mut sum = _mm256_setzero_ps();
        let mut j = 0;
        while j < n8 {
            let e = exp8_floored(_mm256_sub_ps(_mm256_loadu_ps(rp.add(j)), mv));
            _mm256_storeu_ps(rp.add(j), e);
            sum = _mm256_add_ps(sum, e);
            j += 8;
        }
        _mm256_storeu_ps(lanes.as_mut_ptr(), sum);
        let mut total = lanes.iter().sum::<f32>();
        if n8 < n {
            // The tail through the same vector code, on a padded copy.
            let mut tail = [f32::NEG_INFINITY; 8];
            tail[..n - n8].copy_from_slice(std::slice::from_raw_parts(rp.add(n8), n - n8));
            let e = exp8_floored(_mm256_sub_ps(_mm256_loadu_ps(tail.as_ptr()), mv));
            _mm256_storeu_ps(tail.as_mut_ptr(), e);
            for (i, v) in tail[..n - n8].iter().enumerate() {
                *rp.add(n8 + i) = *v;
                total += v;
            }
        }
        let inv = _mm256_set1_ps(1.0 / total);
        let mut j = 0;
        while j < n8 {
            _mm256_storeu_ps(rp.add(j), _mm256_mul_ps(_mm256_loadu_ps(rp.add(j)), inv));
            j += 8;
        }
        let inv = 1.0 / total;
        for j in n8..n {
            *rp.add(j) *= inv;
        }
    }

    /// [`super::pack_panels`] of `B = W^T` for `W [n, k]` (row stride `cs`), `k` and `n`
    /// multiples of 8: 8 x 8 blocks of W transposed in registers.
    ///
    /// # Safety
    /// AVX2 present; `w` holds rows `j < n` of `k` values at `j * cs`; `out` holds
    /// `ceil(n / 16) * k * 16` values.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pack_transposed(w: &[f32], (k, n): (usize, usize), cs: usize, out: &mut [f32]) {
        let (wp, op) = (w.as_ptr(), out.as_mut_ptr());
        for j0 in (0..n).step_by(8) {
            let (p, c0) = (j0 / super::PANEL, j0 % super::PANEL);
            let panel = op.add(p * k * super::PANEL);
            for k0 in (0..k).step_by(8) {
                let r: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(wp.add((j0 + i) * cs + k0)));
                // 8 x 8 transpose: pairs, quads, then 128-bit halves.
                let t0 = _mm256_unpacklo_ps(r[0], r[1]);
                let t1 = _mm256_unpackhi_ps(r[0], r[1]);
                let t2 = _mm256_unpacklo_ps(r[2], r[3]);
                let t3 = _mm256_unpackhi_ps(r[2], r[3]);
                let t4 = _mm256_unpacklo_ps(r[4], r[5]);
                let t5 = _mm256_unpackhi_ps(r[4], r[5]);
                let t6 = _mm256_unpacklo_ps(r[6], r[7]);
                let t7 = _mm256_unpackhi_ps(r[6], r[7]);
                let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
                let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
                let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
                let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
                let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
                let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
                let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
                let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
                let cols = [
                    _mm256_permute2f128_ps::<0x20>(u0, u4),
                    _mm256_permute2f128_ps::<0x20>(u1, u5),
                    _mm256_permute2f128_ps::<0x20>(u2, u6),
                    _mm256_permute2f128_ps::<0x20>(u3, u7),
                    _mm256_permute2f128_ps::<0x31>(u0, u4),
                    _mm256_permute2f128_ps::<0x31>(u1, u5),
                    _mm256_permute2f128_ps::<0x31>(u2, u6),
                    _mm256_permute2f128_ps::<0x31>(u3, u7),
                ];
                for (i, c) in cols.iter().enumerate() {
                    _mm256_storeu_ps(panel.add((k0 + i) * super::PANEL + c0), *c);
                }
            }
        }
    }

    /// See [`super::rows_by_vectors`].
    ///
    /// # Safety
    /// AVX2 and FMA present; `a + i * lda + kk` (i < m, kk < k) and `b + kk * ldb + j`
    /// (j < ceil(n / 8) * 8) inside their allocations; `c` holds `(m - 1) * ldc + n`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn product(
        (m, n, k): (usize, usize, usize),
        (a, lda): (*const f32, usize),
        (b, ldb): (*const f32, usize),
        (c, ldc): (&mut [f32], usize),
        alpha: f32,
        accumulate: bool,
    ) {
        let mut t = [0f32; MR * 16];
        let cp = c.as_mut_ptr();
        let mut j0 = 0;
        while j0 < n {
            let v = if n - j0 > 8 { 2 } else { 1 };
            let cols = (n - j0).min(8 * v);
            let bj = b.add(j0);
            let mut i0 = 0;
            while i0 < m {
                let rows = (m - i0).min(MR);
                let ai = (a.add(i0 * lda), lda);
                // A whole block of columns goes straight to C; a ragged one through `t`.
                let whole = cols == 8 * v;
                let dst = if whole {
                    Dst { ptr: cp.add(i0 * ldc + j0), ld: ldc, accumulate }
                } else {
                    Dst { ptr: t.as_mut_ptr(), ld: 16, accumulate: false }
                };
                match (rows, v) {
                    (6, 2) => tile::<6, 2>(k, ai, (bj, ldb), alpha, dst),
                    (5, 2) => tile::<5, 2>(k, ai, (bj, ldb), alpha, dst),
                    (4, 2) => tile::<4, 2>(k, ai, (bj, ldb), alpha, dst),
                    (3, 2) => tile::<3, 2>(k, ai, (bj, ldb), alpha, dst),
                    (2, 2) => tile::<2, 2>(k, ai, (bj, ldb), alpha, dst),
                    (1, 2) => tile::<1, 2>(k, ai, (bj, ldb), alpha, dst),
                    (6, _) => tile::<6, 1>(k, ai, (bj, ldb), alpha, dst),
                    (5, _) => tile::<5, 1>(k, ai, (bj, ldb), alpha, dst),
                    (4, _) => tile::<4, 1>(k, ai, (bj, ldb), alpha, dst),
                    (3, _) => tile::<3, 1>(k, ai, (bj, ldb), alpha, dst),
                    (2, _) => tile::<2, 1>(k, ai, (bj, ldb), alpha, dst),
                    _ => tile::<1, 1>(k, ai, (bj, ldb), alpha, dst),
                }
                if !whole {
                    for r in 0..rows {
                        let src = &t[r * 16..r * 16 + cols];
                        let d = std::slice::from_raw_parts_mut(cp.add((i0 + r) * ldc + j0), cols);
                        if accumulate {
                            d.iter_mut().zip(src).for_each(|(d, s)| *d += s);
                        } else {
                            d.copy_from_slice(src);
                        }
                    }
                }
                i0 += rows;
            }
            j0 += cols;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    /// Every tile edge (rows 1..=13 over tiles of 6; columns over vectors of 16 and 8 and a
    /// ragged last one), padded strides, alpha and accumulation, against an f64 reference; the
    /// columns of C past `n` are left as they were.
    #[test]
    fn products_match_an_f64_reference() {
        let shapes = [
            (1usize, 8usize, 5usize),
            (11, 128, 64),
            (11, 4, 64),
            (10, 64, 4),
            (13, 24, 7),
            (44, 55, 32),
            (44, 32, 55),
            (7, 5, 3),
            (6, 17, 9),
        ];
        for &(m, n, k) in &shapes {
            let (lda, ldb, ldc) = (k + 1, n.div_ceil(8) * 8 + 8, n + 2);
            let a = values(m * lda, (m * 31 + k) as u64);
            let b = values(k * ldb, (n * 17 + k) as u64);
            for (alpha, accumulate) in [(1.0f32, false), (0.25, true)] {
                let init = values(m * ldc, 7);
                let mut c = init.clone();
                rows_by_vectors((m, n, k), (&a, lda), (&b, ldb), (&mut c, ldc), alpha, accumulate);
                for i in 0..m {
                    for j in 0..ldc {
                        let got = c[i * ldc + j];
                        if j >= n {
                            assert_eq!(got.to_bits(), init[i * ldc + j].to_bits(), "{m}x{n}x{k}: padding [{i}][{j}] written");
                            continue;
                        }
                        let dot: f64 = (0..k).map(|kk| a[i * lda + kk] as f64 * b[kk * ldb + j] as f64).sum();
                        let want = alpha as f64 * dot + if accumulate { init[i * ldc + j] as f64 } else { 0.0 };
                        let tol = 1e-6 * (k as f64).sqrt().max(1.0) * (1.0 + want.abs());
                        assert!((got as f64 - want).abs() <= tol, "{m}x{n}x{k} [{i}][{j}]: {got} vs {want}");
                    }
                }
            }
        }
    }

    /// Packed panels give the same values as the row-major operand they were packed from, bit
    /// for bit (the same sums in the same order), for W read transposed (`x W^T`).
    #[test]
    fn panels_equal_the_row_major_product() {
        for &(m, n, k) in
            &[(11usize, 128usize, 64usize), (11, 4, 64), (10, 64, 4), (3, 40, 9), (1, 17, 3), (5, 24, 16), (2, 8, 8)]
        {
            let a = values(m * k, (m + k) as u64);
            let w = values(n * k, (n * 3 + k) as u64); // W [n, k]
            let mut wt = vec![0f32; k * (n.div_ceil(8) * 8)];
            let ldt = n.div_ceil(8) * 8;
            for j in 0..n {
                for kk in 0..k {
                    wt[kk * ldt + j] = w[j * k + kk];
                }
            }
            let panels = pack_panels(&w, (k, n), (1, k));
            // The packing itself, against the definition (the 8 x 8 register path included).
            for (idx, v) in panels.iter().enumerate() {
                let (p, kk, c) = (idx / (k * PANEL), idx / PANEL % k, idx % PANEL);
                let j = p * PANEL + c;
                let want = if j < n { w[j * k + kk] } else { 0.0 };
                assert_eq!(v.to_bits(), want.to_bits(), "{n}x{k} panel {p} row {kk} column {c}");
            }
            for accumulate in [false, true] {
                let init = values(m * n, 9);
                let (mut c1, mut c2) = (init.clone(), init.clone());
                rows_by_vectors((m, n, k), (&a, k), (&wt, ldt), (&mut c1, n), 0.5, accumulate);
                rows_by_panels((m, n, k), (&a, k), &panels, (&mut c2, n), 0.5, accumulate);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&c1), bits(&c2), "{m}x{n}x{k}");
            }
        }
    }

    /// The vector GELU and softmax against their scalar forms: the GELU bit for bit (the same
    /// operations), the softmax to rounding (its sum is taken in 8 lanes), masked keys at 0.
    #[test]
    fn vector_gelu_and_softmax_match_the_scalar_ones() {
        let x: Vec<f32> = values(203, 5).iter().map(|v| v * 6.0).chain([0.0, -0.0, 30.0, -30.0, 1e-20]).collect();
        let u = values(x.len(), 6);
        let mut g = x.clone();
        gelu_times(&mut g, &u);
        for ((g, x), u) in g.iter().zip(&x).zip(&u) {
            assert_eq!(g.to_bits(), (crate::fused::gelu_and_grad(*x).0 * u).to_bits(), "gelu({x}) * {u}");
        }
        for n in [1, 7, 8, 55, 64] {
            let row: Vec<f32> = values(n, n as u64).iter().map(|v| v * 9.0).collect();
            let mask: Vec<f32> = (0..n).map(|j| if j % 5 == 3 { -1e30 } else { 0.0 }).collect();
            let mut fast = row.clone();
            masked_softmax(&mut fast, &mask);
            let mut want: Vec<f32> = row.iter().zip(&mask).map(|(x, m)| x + m).collect();
            crate::fused::softmax_in_place(&mut want);
            for (j, (f, w)) in fast.iter().zip(&want).enumerate() {
                assert!((f - w).abs() <= 1e-6 * w.abs().max(1e-3), "n {n} [{j}]: {f} vs {w}");
                if mask[j] < 0.0 {
                    assert_eq!(*f, 0.0, "a masked key got weight");
                }
            }
            assert!((fast.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    #[should_panic(expected = "does not fit")]
    fn a_short_right_operand_is_refused() {
        // B must be readable to column 8 (n = 5 rounded up), and it holds 5.
        rows_by_vectors((1, 5, 1), (&[1.0], 1), (&[1.0; 5], 5), (&mut [0.0; 5], 5), 1.0, false);
    }
}
