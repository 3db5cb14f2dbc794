//! Memory-bank retrieval (paper Eqs. key_similarity, soft_retrieval,
//! coarse_episode_retrieval, fine_episode_retrieval).
//!
//! Keys are l2-normalised and stored row-major in fixed-size blocks ([`Rows`]),
//! grouped by episode (entries of an episode are contiguous, in time order).
//! Similarities of a query against the whole bank are one matrix-vector
//! product ([`KeyIndex::similarities`]); the coarse stage takes the episode
//! holding the best entry (Eq. coarse_episode_retrieval: `argmax_e max_s
//! sim`); the fine stage is a softmax over that episode's entries at
//! temperature `tau` (Eq. fine_episode_retrieval), optionally limited to a
//! window:
//!
//! - [`Window::Causal`]`(n)`: the `n` entries of the episode ending at the
//!   best-matching entry — its causal history (paper: at most 32);
//! - [`Window::Local`]`(n)`: the entries within `n` steps of the best match.
//!
//! Variants for the ablations: [`Mode::Global`] (soft retrieval over the
//! whole bank, "w/o temporal indexing") and [`Mode::Nearest`] (copy the best
//! entry). Similarities within [`TIE`] of each other count as ties, and ties
//! go to the lowest entry index, so results are deterministic (and do not
//! hinge on the last bit of a float).

/// Similarities closer than this are ties.
pub const TIE: f32 = 1e-6;

/// Which entries the fine stage weighs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Window {
    /// Every entry of the selected episode.
    Episode,
    /// Up to `n` entries of the episode ending at the best match.
    Causal(usize),
    /// Entries within `n` time steps of the best match.
    Local(usize),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// Coarse episode selection, then soft retrieval in the window.
    CoarseToFine { tau: f32, window: Window },
    /// Soft retrieval over the whole bank.
    Global { tau: f32 },
    /// The single most similar entry.
    Nearest,
}

/// l2-normalised keys with their episode ranges.
#[derive(Debug, Clone, Default)]
pub struct KeyIndex {
    dim: usize,
    keys: Rows,
    /// `(episode id, first entry, end entry)` in insertion order.
    episodes: Vec<(u64, usize, usize)>,
    /// Entry -> position in `episodes`.
    episode_of: Vec<u32>,
}

/// Threads a pass over the bank is split across: the available cores, at most 8.
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).min(8)
}

/// Dot product with 8 independent partial sums (so the compiler can use SIMD lanes): the
/// product [`KeyIndex::similarities`] takes per key.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// `out[q * ldo + r] = keys[r] . qs[q]` for `rows` key rows and `nq` queries of
/// `d` values (`ldo >= rows`: the output's row stride, `rows` for a dense block): the
/// AVX2 + FMA kernel when the CPU has them (checked at run time), the portable [`dot`]
/// otherwise.
pub fn sims_block(keys: &[f32], rows: usize, qs: &[f32], nq: usize, d: usize, out: &mut [f32], ldo: usize) {
    check_block(keys, rows, qs, nq, d, out, ldo);
    // SAFETY: the lengths were checked; `out` is exclusively borrowed.
    unsafe { sims_block_raw(keys, rows, qs, nq, d, out.as_mut_ptr(), ldo) }
}

/// [`sims_block`] without SIMD intrinsics (CPUs without AVX2 + FMA; tests).
pub fn sims_block_portable(keys: &[f32], rows: usize, qs: &[f32], nq: usize, d: usize, out: &mut [f32], ldo: usize) {
    check_block(keys, rows, qs, nq, d, out, ldo);
    // SAFETY: as above.
    unsafe { sims_block_portable_raw(keys, rows, qs, nq, d, out.as_mut_ptr(), ldo) }
}

fn check_block(keys: &[f32], rows: usize, qs: &[f32], nq: usize, d: usize, out: &[f32], ldo: usize) {
    let need = if nq == 0 || rows == 0 { 0 } else { (nq - 1) * ldo + rows };
    assert!(ldo >= rows && keys.len() >= rows * d && qs.len() >= nq * d && out.len() >= need, "sims_block: buffers too short");
}

/// A similarity kernel writing through a raw output pointer (several threads fill disjoint
/// column ranges of one `[nq, len]` buffer).
type BlockKernel = unsafe fn(&[f32], usize, &[f32], usize, usize, *mut f32, usize);

/// # Safety
/// `keys` holds `rows * d` values, `qs` `nq * d`, and `op + q * ldo + r` (q < nq, r < rows) is
/// writable and written by no one else meanwhile.
unsafe fn sims_block_raw(keys: &[f32], rows: usize, qs: &[f32], nq: usize, d: usize, op: *mut f32, ldo: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA (checked above); the rest is the caller's contract.
        unsafe { avx2::sims_block(keys, rows, qs, nq, d, op, ldo) };
        return;
    }
    // SAFETY: the caller's contract.
    unsafe { sims_block_portable_raw(keys, rows, qs, nq, d, op, ldo) }
}

/// # Safety
/// As [`sims_block_raw`].
unsafe fn sims_block_portable_raw(keys: &[f32], rows: usize, qs: &[f32], nq: usize, d: usize, op: *mut f32, ldo: usize) {
    for r in 0..rows {
        for q in 0..nq {
            // SAFETY: the caller's contract.
            unsafe { *op.add(q * ldo + r) = dot(&keys[r * d..(r + 1) * d], &qs[q * d..(q + 1) * d]) };
        }
    }
}

/// The output pointer shared by the threads of one batched pass (each writes its own columns).
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);
// SAFETY: the threads holding it write disjoint elements (their own key rows' columns) and the
// buffer outlives the scope they run in.
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// The pointer (a method, so that a closure captures the whole `Send` wrapper).
    fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// Key rows per block and queries per block: 12 accumulators, plus 4 key
    /// and 3 query registers for the loads (AVX2 has 16).
    const KR: usize = 4;
    const QB: usize = 3;

    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let lo = _mm256_castps256_ps128(v);
        let hi = _mm256_extractf128_ps(v, 1);
        let s = _mm_add_ps(lo, hi);
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// One dot product of `d` values.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn dot(a: *const f32, b: *const f32, d: usize) -> f32 {
        let d8 = d / 8 * 8;
        let (mut s0, mut s1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        let mut j = 0;
        while j + 16 <= d8 {
            s0 = _mm256_fmadd_ps(_mm256_loadu_ps(a.add(j)), _mm256_loadu_ps(b.add(j)), s0);
            s1 = _mm256_fmadd_ps(_mm256_loadu_ps(a.add(j + 8)), _mm256_loadu_ps(b.add(j + 8)), s1);
            j += 16;
        }
        if j < d8 {
            s0 = _mm256_fmadd_ps(_mm256_loadu_ps(a.add(j)), _mm256_loadu_ps(b.add(j)), s0);
        }
        let mut s = hsum(_mm256_add_ps(s0, s1));
        for t in d8..d {
            s += *a.add(t) * *b.add(t);
        }
        s
    }

    /// See [`super::sims_block`]; the caller checked the CPU features and the lengths, and
    /// owns `op + q * ldo + r` for q < nq, r < rows.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn sims_block(keys: &[f32], rows: usize, qs: &[f32], nq: usize, d: usize, op: *mut f32, ldo: usize) {
        let (kp, qp) = (keys.as_ptr(), qs.as_ptr());
        let d8 = d / 8 * 8;
        let mut r = 0;
        while r < rows {
            let rb = (rows - r).min(KR);
            let mut q = 0;
            while q < nq {
                let qb = (nq - q).min(QB);
                // Fetch the key rows two blocks ahead into cache, a share of their lines per
                // query block, so that the stream from memory runs ahead of the products:
                // without it a pass waited on memory (one thread over 50,000 keys streamed from
                // memory, 20 queries, in one run: 18-19 GMAC/s without, 27-28 with).
                if r + 3 * KR <= rows {
                    let base = kp.add((r + 2 * KR) * d);
                    let (lines, nqb) = (KR * d / 16, nq.div_ceil(QB));
                    let per = lines.div_ceil(nqb);
                    let qi = q / QB;
                    for line in qi * per..((qi + 1) * per).min(lines) {
                        _mm_prefetch::<_MM_HINT_T0>(base.add(line * 16) as *const i8);
                    }
                }
                if rb == KR && qb == QB {
                    let k = [kp.add(r * d), kp.add((r + 1) * d), kp.add((r + 2) * d), kp.add((r + 3) * d)];
                    let x = [qp.add(q * d), qp.add((q + 1) * d), qp.add((q + 2) * d)];
                    let mut acc = [_mm256_setzero_ps(); KR * QB];
                    let mut j = 0;
                    while j < d8 {
                        let xv = [_mm256_loadu_ps(x[0].add(j)), _mm256_loadu_ps(x[1].add(j)), _mm256_loadu_ps(x[2].add(j))];
                        // One key vector live at a time: 12 sums + 3 queries + 1 key fit the 16
                        // AVX2 registers.
                        for a in 0..KR {
                            let kv = _mm256_loadu_ps(k[a].add(j));
                            for b in 0..QB {
                                acc[a * QB + b] = _mm256_fmadd_ps(kv, xv[b], acc[a * QB + b]);
                            }
                        }
                        j += 8;
                    }
                    for a in 0..KR {
                        for b in 0..QB {
                            let mut s = hsum(acc[a * QB + b]);
                            for t in d8..d {
                                s += *k[a].add(t) * *x[b].add(t);
                            }
                            *op.add((q + b) * ldo + r + a) = s;
                        }
                    }
                } else {
                    for a in 0..rb {
                        for b in 0..qb {
                            *op.add((q + b) * ldo + r + a) = dot(kp.add((r + a) * d), qp.add((q + b) * d), d);
                        }
                    }
                }
                q += qb;
            }
            r += rb;
        }
    }
}

/// Values per block of a [`Rows`] store: 4 MiB of `f32`.
pub const BLOCK_FLOATS: usize = 1 << 20;

/// Rows of `dim` values, appended in order and stored in blocks of at most
/// [`BLOCK_FLOATS`] values. A full block is never moved or freed; only the last one
/// grows (by doubling, up to its fixed size). A bank that grows online for hours
/// therefore holds its rows plus at most one block of spare capacity, and never
/// copies what it already holds. A single `Vec` would double instead: each step
/// copies everything into a buffer twice the size, and the allocator may keep the
/// old buffer resident. The soak's action prior rose 54 MB above its entries' share
/// that way (docs/reliability.md).
#[derive(Debug, Clone)]
pub struct Rows {
    dim: usize,
    len: usize,
    per_block: usize,
    blocks: Vec<Vec<f32>>,
}

impl Default for Rows {
    /// Rows of no values (a store for [`KeyIndex::default`]; blocks of the default size).
    fn default() -> Self {
        Self::new(0)
    }
}

impl Rows {
    pub fn new(dim: usize) -> Self {
        Self::with_block_floats(dim, BLOCK_FLOATS)
    }

    /// A store whose blocks hold `block_floats` values (at least one row): for tests
    /// that need several blocks without megabytes of rows.
    pub fn with_block_floats(dim: usize, block_floats: usize) -> Self {
        Self { dim, len: 0, per_block: (block_floats / dim.max(1)).max(1), blocks: Vec::new() }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Rows per block.
    pub fn rows_per_block(&self) -> usize {
        self.per_block
    }

    /// Appends one row; `row.len()` must be `dim` (callers check their input first).
    pub fn push(&mut self, row: &[f32]) {
        assert_eq!(row.len(), self.dim, "Rows::push: a row of {} values into rows of {}", row.len(), self.dim);
        if self.len % self.per_block == 0 {
            self.blocks.push(Vec::new());
        }
        let full = self.per_block * self.dim;
        if let Some(b) = self.blocks.last_mut() {
            if b.capacity() - b.len() < self.dim {
                let want = (2 * b.capacity()).max(16 * self.dim).min(full).max(b.len() + self.dim);
                b.reserve_exact(want - b.len());
            }
            b.extend_from_slice(row);
        }
        self.len += 1;
    }

    /// Row `i` (panics past the end, as slice indexing does).
    pub fn row(&self, i: usize) -> &[f32] {
        assert!(i < self.len, "row {i} of {}", self.len);
        let (b, r) = (i / self.per_block, i % self.per_block);
        &self.blocks[b][r * self.dim..(r + 1) * self.dim]
    }

    /// The rows split into at most `parts` runs of consecutive rows (each at least
    /// `min_rows` rows, but the last), for a pass split across threads. A run is a list of
    /// contiguous slices `(first row, values)`, in row order, each inside one block.
    pub fn runs(&self, parts: usize, min_rows: usize) -> Vec<Vec<(usize, &[f32])>> {
        let per = self.len.div_ceil(parts.max(1)).max(min_rows).max(1);
        let mut out = Vec::new();
        let mut row = 0;
        while row < self.len {
            let end = (row + per).min(self.len);
            let mut run = Vec::new();
            let mut r = row;
            while r < end {
                let (b, o) = (r / self.per_block, r % self.per_block);
                let n = (self.per_block - o).min(end - r);
                run.push((r, &self.blocks[b][o * self.dim..(o + n) * self.dim]));
                r += n;
            }
            out.push(run);
            row = end;
        }
        out
    }

    /// Bytes held (the blocks' capacities).
    pub fn held_bytes(&self) -> usize {
        4 * self.blocks.iter().map(Vec::capacity).sum::<usize>() + std::mem::size_of::<Vec<f32>>() * self.blocks.capacity()
    }

    /// `sum_j w_j u_j` over rows `j` (as [`KeyIndex::pool_values`] on a flat buffer).
    pub fn pool(&self, weights: &[(usize, f32)]) -> Vec<f32> {
        let mut out = vec![0f32; self.dim];
        for &(j, w) in weights {
            for (o, v) in out.iter_mut().zip(self.row(j)) {
                *o += w * v;
            }
        }
        out
    }
}

impl KeyIndex {
    pub fn new(dim: usize) -> Self {
        Self { dim, keys: Rows::new(dim), ..Default::default() }
    }

    /// An index whose key store has blocks of `block_floats` values
    /// ([`Rows::with_block_floats`]): for tests of the passes that cross blocks.
    pub fn with_block_floats(dim: usize, block_floats: usize) -> Self {
        Self { dim, keys: Rows::with_block_floats(dim, block_floats), ..Default::default() }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn len(&self) -> usize {
        self.episode_of.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episode_of.is_empty()
    }

    pub fn episodes(&self) -> &[(u64, usize, usize)] {
        &self.episodes
    }

    /// Bytes this index holds (its vectors' capacities).
    pub fn held_bytes(&self) -> usize {
        self.keys.held_bytes()
            + std::mem::size_of::<(u64, usize, usize)>() * self.episodes.capacity()
            + 4 * self.episode_of.capacity()
    }

    /// The normalised keys, `[len, dim]`.
    pub fn keys(&self) -> &Rows {
        &self.keys
    }

    /// Appends one episode's keys (`n x dim`, time order); they are l2-normalised.
    pub fn push_episode(&mut self, episode: u64, keys: &[f32]) -> Result<(), String> {
        if self.dim == 0 || keys.is_empty() || keys.len() % self.dim != 0 {
            return Err(format!("episode {episode}: {} key values are not a non-empty multiple of dim {}", keys.len(), self.dim));
        }
        if let Some(bad) = keys.iter().find(|v| !v.is_finite()) {
            return Err(format!("episode {episode}: non-finite key value {bad}"));
        }
        let start = self.len();
        let n = keys.len() / self.dim;
        let pos = self.episodes.len() as u32;
        for row in keys.chunks_exact(self.dim) {
            let mut r = row.to_vec();
            normalise(&mut r);
            self.keys.push(&r);
        }
        self.episode_of.extend(std::iter::repeat_n(pos, n));
        self.episodes.push((episode, start, start + n));
        Ok(())
    }

    /// Appends entries of `episode`: they extend the last episode when it has
    /// the same id (within-rollout insertion), else start a new one.
    pub fn push_entries(&mut self, episode: u64, keys: &[f32]) -> Result<(), String> {
        match self.episodes.last() {
            Some(&(id, _, _)) if id == episode => {}
            _ => return self.push_episode(episode, keys),
        }
        if keys.is_empty() || keys.len() % self.dim != 0 || keys.iter().any(|v| !v.is_finite()) {
            return Err(format!("episode {episode}: keys must be a non-empty, finite multiple of dim {}", self.dim));
        }
        let pos = (self.episodes.len() - 1) as u32;
        for row in keys.chunks_exact(self.dim) {
            let mut r = row.to_vec();
            normalise(&mut r);
            self.keys.push(&r);
            self.episode_of.push(pos);
        }
        if let Some(last) = self.episodes.last_mut() {
            last.2 = self.episode_of.len();
        }
        Ok(())
    }

    /// `k_j . q / |q|` for every entry (cosine similarity): one mat-vec over
    /// the key blocks, split across the available cores.
    pub fn similarities(&self, q: &[f32]) -> Vec<f32> {
        let mut qn = q.to_vec();
        normalise(&mut qn);
        let mut out = vec![0f32; self.len()];
        let mut rest = &mut out[..];
        std::thread::scope(|sc| {
            for run in self.keys.runs(cores(), 4096) {
                let rows: usize = run.iter().map(|(_, k)| k.len() / self.dim).sum();
                let (mine, tail) = std::mem::take(&mut rest).split_at_mut(rows);
                rest = tail;
                let qn = &qn;
                sc.spawn(move || {
                    let keys = run.iter().flat_map(|(_, k)| k.chunks_exact(self.dim));
                    for (o, k) in mine.iter_mut().zip(keys) {
                        *o = dot(k, qn);
                    }
                });
            }
        });
        out
    }

    /// The best entry (lowest index among ties).
    fn best(sims: &[f32]) -> Option<usize> {
        let mut best: Option<(usize, f32)> = None;
        for (i, &s) in sims.iter().enumerate() {
            if best.is_none_or(|(_, b)| s > b + TIE) {
                best = Some((i, s));
            }
        }
        best.map(|(i, _)| i)
    }

    /// Retrieval weights `(entry, weight)` (summing to 1) for query `q`.
    pub fn retrieve(&self, q: &[f32], mode: Mode) -> Result<Vec<(usize, f32)>, String> {
        if q.len() != self.dim {
            return Err(format!("query has {} values, keys have {}", q.len(), self.dim));
        }
        if self.is_empty() {
            return Err("retrieval from an empty bank".into());
        }
        self.weights_from(&self.similarities(q), mode)
    }

    /// [`KeyIndex::retrieve`] with every entry of episode `exclude` left out
    /// (training-time retrieval for a frame whose own episode is in the bank).
    pub fn retrieve_excluding(&self, q: &[f32], mode: Mode, exclude: u64) -> Result<Vec<(usize, f32)>, String> {
        if q.len() != self.dim {
            return Err(format!("query has {} values, keys have {}", q.len(), self.dim));
        }
        let mut sims = self.similarities(q);
        let mut left = sims.len();
        for &(id, start, end) in &self.episodes {
            if id == exclude {
                sims[start..end].iter_mut().for_each(|s| *s = f32::NEG_INFINITY);
                left -= end - start;
            }
        }
        if left == 0 {
            return Err(format!("retrieval excluding episode {exclude}: no other entries in the bank"));
        }
        self.weights_from(&sims, mode)
    }

    /// Similarities of `n` queries (`qs`: `n x dim`) in one pass over the keys,
    /// the bank split across the cores. Each core runs a register-blocked
    /// kernel ([`sims_block`]): 4 key rows x 3 queries per step, 12 running
    /// sums in AVX2 registers with fused multiply-adds, so every key row is
    /// read from memory once and each load feeds several products (the
    /// one-dot-at-a-time loop this replaced was bound by its loads). Row `i` of
    /// the result is query `i`'s similarities, equal to
    /// [`KeyIndex::similarities`] up to the summation order (~1e-7).
    pub fn similarities_batch(&self, qs: &[f32]) -> Vec<Vec<f32>> {
        let nq = qs.len() / self.dim.max(1);
        let flat = self.similarities_flat(qs, sims_block_raw);
        (0..nq).map(|q| flat[q * self.len()..(q + 1) * self.len()].to_vec()).collect()
    }

    /// [`KeyIndex::similarities_batch`] with the portable kernel (one dot
    /// product at a time, no SIMD intrinsics): the baseline of `unimpa bench retrieval`.
    pub fn similarities_batch_portable(&self, qs: &[f32]) -> Vec<Vec<f32>> {
        let nq = qs.len() / self.dim.max(1);
        let flat = self.similarities_flat(qs, sims_block_portable_raw);
        (0..nq).map(|q| flat[q * self.len()..(q + 1) * self.len()].to_vec()).collect()
    }

    /// One pass over the key matrix that only reads it (the sum of every value,
    /// split across the cores as the retrieval is): the memory-read floor of a
    /// single query, for `unimpa bench retrieval`.
    pub fn read_pass(&self) -> f32 {
        std::thread::scope(|sc| {
            let hs: Vec<_> = self
                .keys
                .runs(cores(), 1)
                .into_iter()
                .map(|run| {
                    sc.spawn(move || {
                        let mut acc = [0f32; 16];
                        let mut tail = 0f32;
                        for (_, c) in run {
                            let it = c.chunks_exact(16);
                            tail += it.remainder().iter().sum::<f32>();
                            for x in it {
                                for l in 0..16 {
                                    acc[l] += x[l];
                                }
                            }
                        }
                        acc.iter().sum::<f32>() + tail
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap_or(0.0)).sum()
        })
    }

    /// The similarities of `n` queries as one `[n, len]` buffer (query q's at `q * len`), each
    /// thread's kernel writing its key rows' columns in place: no per-block buffers to fill
    /// and then copy into per-query vectors (that copy was a fifth of a batch at 1e5 entries).
    fn similarities_flat(&self, qs: &[f32], kernel: BlockKernel) -> Vec<f32> {
        let d = self.dim.max(1);
        let nq = qs.len() / d;
        let len = self.len();
        let qn: Vec<f32> = qs
            .chunks_exact(d)
            .flat_map(|q| {
                let mut v = q.to_vec();
                normalise(&mut v);
                v
            })
            .collect();
        let mut out = vec![0f32; nq * len];
        let shared = SharedOut(out.as_mut_ptr());
        std::thread::scope(|sc| {
            for run in self.keys.runs(cores(), 4096) {
                let qn = &qn;
                sc.spawn(move || {
                    for (row, chunk_keys) in run {
                        let rows = chunk_keys.len() / d;
                        // SAFETY: rows `row..row + rows` of the bank are this run's alone (the
                        // runs partition the rows), so the columns written here, at
                        // `q * len + row + r`, are written by this thread only and lie inside
                        // `out` (nq x len); `out` outlives the scope.
                        unsafe { kernel(chunk_keys, rows, qn, nq, d, shared.at(row), len) };
                    }
                });
            }
        });
        out
    }

    /// [`KeyIndex::retrieve`] for a batch of queries (`n x dim`), one pass over the bank.
    pub fn retrieve_batch(&self, qs: &[f32], mode: Mode) -> Result<Vec<Vec<(usize, f32)>>, String> {
        if self.dim == 0 || qs.len() % self.dim != 0 {
            return Err(format!("queries have {} values, not a multiple of dim {}", qs.len(), self.dim));
        }
        if self.is_empty() {
            return Err("retrieval from an empty bank".into());
        }
        let len = self.len();
        let sims = self.similarities_flat(qs, sims_block_raw);
        let nq = qs.len() / self.dim;
        // The coarse and fine stages scan each query's similarities once (~2 ms per query at
        // 1e6 entries): the queries are independent, so they are split across the cores too.
        let threads = cores().min(nq).max(1);
        let per = nq.div_ceil(threads).max(1);
        std::thread::scope(|sc| {
            let hs: Vec<_> = sims
                .chunks(per * len)
                .map(|part| sc.spawn(move || part.chunks(len).map(|s| self.weights_from(s, mode)).collect::<Vec<_>>()))
                .collect();
            let mut out = Vec::with_capacity(nq);
            for h in hs {
                out.extend(h.join().map_err(|_| "retrieval worker panicked".to_string())?);
            }
            out.into_iter().collect()
        })
    }

    /// The weights of [`KeyIndex::retrieve`] from similarities already computed
    /// with [`KeyIndex::similarities`] (callers that also report them pay for one pass).
    pub fn weights_from(&self, sims: &[f32], mode: Mode) -> Result<Vec<(usize, f32)>, String> {
        if sims.len() != self.len() || sims.is_empty() {
            return Err(format!("{} similarities for a bank of {} entries", sims.len(), self.len()));
        }
        let best = Self::best(sims).ok_or("no entries")?;
        let range = match mode {
            Mode::Nearest => return Ok(vec![(best, 1.0)]),
            Mode::Global { tau } => return Ok(softmax_over(sims, 0..sims.len(), tau)),
            Mode::CoarseToFine { tau, window } => {
                // Coarse: the episode holding the best entry is argmax_e max_s sim.
                let (_, start, end) = self.episodes[self.episode_of[best] as usize];
                let r = match window {
                    Window::Episode => start..end,
                    Window::Causal(n) => (best + 1).saturating_sub(n.max(1)).max(start)..best + 1,
                    Window::Local(n) => best.saturating_sub(n).max(start)..(best + n + 1).min(end),
                };
                (r, tau)
            }
        };
        Ok(softmax_over(sims, range.0, range.1))
    }

    /// `sum_j w_j u_j` for values `u` (`len x vdim`, entry order).
    pub fn pool_values(weights: &[(usize, f32)], values: &[f32], vdim: usize) -> Vec<f32> {
        let mut out = vec![0f32; vdim];
        for &(j, w) in weights {
            for (o, v) in out.iter_mut().zip(&values[j * vdim..(j + 1) * vdim]) {
                *o += w * v;
            }
        }
        out
    }
}

/// Softmax of `sims[range] / tau` (max-subtracted), as `(entry, weight)`.
fn softmax_over(sims: &[f32], range: std::ops::Range<usize>, tau: f32) -> Vec<(usize, f32)> {
    let m = sims[range.clone()].iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<(usize, f32)> = range.map(|j| (j, ((sims[j] - m) / tau).exp())).collect();
    let z: f32 = e.iter().map(|(_, v)| v).sum();
    e.into_iter().map(|(j, v)| (j, v / z)).collect()
}
