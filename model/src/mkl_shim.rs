//! `hgemm_` for the optional `mkl` feature. candle 0.11's MKL backend declares the half-precision
//! GEMM `hgemm_`, which Debian's MKL 2020.4 (`libmkl-dev`) does not export, so the link fails
//! without it. This one converts to f32 and calls MKL's `sgemm_` (the project runs f32; f16
//! matmuls are never on its hot path). Column-major BLAS semantics:
//! `C = alpha op(A) op(B) + beta C`, `op(X)` = X or X^T by the `trans` flags.

use half::f16;
use std::os::raw::{c_char, c_int};

extern "C" {
    fn sgemm_(
        transa: *const c_char,
        transb: *const c_char,
        m: *const c_int,
        n: *const c_int,
        k: *const c_int,
        alpha: *const f32,
        a: *const f32,
        lda: *const c_int,
        b: *const f32,
        ldb: *const c_int,
        beta: *const f32,
        c: *mut f32,
        ldc: *const c_int,
    );
}

/// Columns a stored operand spans: `k` (or `m`/`n`) depending on the transpose flag.
fn stored_cols(trans: c_char, no_trans: c_int, trans_cols: c_int) -> usize {
    let t = trans as u8;
    (if t == b'N' || t == b'n' { no_trans } else { trans_cols }).max(0) as usize
}

fn to_f32(p: *const f16, len: usize) -> Vec<f32> {
    if len == 0 || p.is_null() {
        return Vec::new();
    }
    // SAFETY: BLAS contract: the operand holds `ld * cols` elements.
    unsafe { std::slice::from_raw_parts(p, len) }.iter().map(|v| v.to_f32()).collect()
}

/// # Safety
/// The BLAS `hgemm_` contract: valid pointers, `lda/ldb/ldc` and the operand sizes they imply.
#[no_mangle]
pub unsafe extern "C" fn hgemm_(
    transa: *const c_char,
    transb: *const c_char,
    m: *const c_int,
    n: *const c_int,
    k: *const c_int,
    alpha: *const f16,
    a: *const f16,
    lda: *const c_int,
    b: *const f16,
    ldb: *const c_int,
    beta: *const f16,
    c: *mut f16,
    ldc: *const c_int,
) {
    let (ta, tb, mm, nn, kk) = (*transa, *transb, *m, *n, *k);
    let a32 = to_f32(a, (*lda).max(0) as usize * stored_cols(ta, kk, mm));
    let b32 = to_f32(b, (*ldb).max(0) as usize * stored_cols(tb, nn, kk));
    let c_len = (*ldc).max(0) as usize * nn.max(0) as usize;
    let mut c32 = to_f32(c, c_len);
    let (al, be) = ((*alpha).to_f32(), (*beta).to_f32());
    sgemm_(transa, transb, m, n, k, &al, a32.as_ptr(), lda, b32.as_ptr(), ldb, &be, c32.as_mut_ptr(), ldc);
    if c_len > 0 {
        let out = std::slice::from_raw_parts_mut(c, c_len);
        for (o, v) in out.iter_mut().zip(&c32) {
            *o = f16::from_f32(*v);
        }
    }
}
