//! Chefer, Gur & Wolf (2021), rules 5-6, for single-stream self-attention, and head fusion.
//!
//! Per layer `Ā = fuse_h max(0, ∇A_h ⊙ A_h)`; `R = I`; after each layer, first to last,
//! `R ← R + Ā·R`, so `R = (I + Ā_{L-1}) ⋯ (I + Ā_K)`. No normalisation at the end.
//!
//! Head fusion ([`Heads`]): `mean` is rule 5 (the clamp per head, before the mean);
//! `gradnorm` weights head `h` by `‖∇A_h‖_F / Σ_h' ‖∇A_h'‖_F` (uniform when every gradient of
//! the layer is zero); `max` takes the elementwise maximum over heads of `max(0, ∇A_h ⊙ A_h)`.
//!
//! The row path uses `e_iᵀ R = e_iᵀ (I + Ā_{L-1}) ⋯ (I + Ā_K)`: a row vector multiplied from
//! the left, last layer first, `r ← r + r·Ā`: `O(L·H·N²)`, no matrix product. Where `r` is
//! sparse (the last layer: `r = e_i`) only the rows `j` of `Ā` with `r_j ≠ 0` are fused;
//! elsewhere the whole layer is fused head by head (contiguous streams) and `r·Ā` follows.
//! The loops are compiled for AVX2 and AVX-512 too (`kernel::multiversion!`), and a big step's
//! maps are fused in bands of rows on several threads (2^19 attention values and up); neither
//! changes a bit of the result.

use super::kernel::{
    axpy, chefer_layer, chefer_layer_rows_at, fuse_map, fuse_row, gemm, gradnorm_weights,
    gradnorm_weights_at, identity, layers_finite, layers_finite_at, multiversion, vecmat, Fuse,
    Level, Stack, Value,
};
use super::Heads;

/// The fusion of one layer for a head weighting; `w` holds the gradnorm weights of that layer
/// (filled here when needed, length H).
pub(crate) fn chefer_fuse<'w, T: Value>(
    heads: Heads,
    grad: &Stack<T>,
    l: usize,
    w: &'w mut [f64],
) -> Fuse<'w> {
    match heads {
        Heads::Mean => Fuse::CheferMean,
        Heads::Max => Fuse::CheferMax,
        Heads::GradNorm => {
            gradnorm_weights(grad, l, w);
            Fuse::CheferWeighted(w)
        }
    }
}

/// The fused map `Ā` of layer `l` (`Nq x Nk`, row-major) for a head weighting.
pub(crate) fn chefer_map<T: Value>(
    heads: Heads,
    attn: &Stack<T>,
    grad: &Stack<T>,
    l: usize,
    out: &mut [f64],
) {
    let mut w = vec![0.0; attn.heads];
    let f = chefer_fuse(heads, grad, l, &mut w);
    fuse_map(f, attn, Some(grad), l, out);
}

multiversion! {
    /// `R = (I + Ā_{L-1}) ⋯ (I + Ā_K)`, N x N row-major.
    ///
    /// With `check`, tests its inputs as it goes (each head's maps just before they are fused,
    /// while they are in cache, and the layers before `K`): `None` when any attention or
    /// gradient value is not finite. The caller then reports the first one in order, exactly as
    /// a check before computing would.
    pub(crate) fn chefer_full_at (
        attn: &Stack<T>, grad: &Stack<T>, heads: Heads, k0: usize, check: bool,
    ) -> Option<Vec<f64>> = chefer_full_body;
}

#[inline(always)]
fn chefer_full_body<T: Value>(
    attn: &Stack<T>,
    grad: &Stack<T>,
    heads: Heads,
    k0: usize,
    check: bool,
) -> Option<Vec<f64>> {
    if check && !layers_finite(attn, Some(grad), 0..k0) {
        return None;
    }
    let n = attn.nq;
    let mut r = identity(n);
    let mut tmp = vec![0.0; n * n];
    let mut f = vec![0.0; n * n];
    let mut w = vec![0.0; attn.heads];
    for l in k0..attn.layers {
        let fu = chefer_fuse(heads, grad, l, &mut w);
        if !chefer_layer(fu, attn, grad, l, &mut f, check) {
            return None;
        }
        // tmp = R + Ā·R
        tmp.copy_from_slice(&r);
        gemm(1.0, &f, &r, 1.0, &mut tmp, n, n, n);
        std::mem::swap(&mut r, &mut tmp);
    }
    Some(r)
}

#[cfg(test)]
multiversion! {
    /// `vᵀ (I + Ā_{L-1}) ⋯ (I + Ā_K)` for a start row vector `v` (length N). Checks its
    /// inputs as [`chefer_full_at`] does, rows it does not need included.
    pub(crate) fn chefer_vec_at (
        attn: &Stack<T>, grad: &Stack<T>, heads: Heads, k0: usize, check: bool, r: Vec<f64>,
    ) -> Option<Vec<f64>> = chefer_vec_serial;
}

/// The row path on this thread alone.
#[cfg(test)]
#[inline(always)]
fn chefer_vec_serial<T: Value>(
    attn: &Stack<T>,
    grad: &Stack<T>,
    heads: Heads,
    k0: usize,
    check: bool,
    r: Vec<f64>,
) -> Option<Vec<f64>> {
    let mut states = [RowState::new(attn, r)];
    if !chefer_states_serial(attn, grad, heads, k0, check, &mut states, &mut |_, _| {}) {
        return None;
    }
    let [row] = states;
    Some(row.r)
}

multiversion! {
    /// [`chefer_states_serial`] compiled for `level`.
    fn chefer_states_at (
        attn: &Stack<T>, grad: &Stack<T>, heads: Heads, k0: usize, check: bool,
        states: &mut [RowState], after: &mut dyn FnMut(usize, &[RowState]),
    ) -> bool = chefer_states_serial;
}

/// The row path of several start vectors at once, on this thread alone: `r ← r + r·Ā_l` for
/// each, last layer first, down to layer `k0`; `after(l, states)` sees the vectors after layer
/// `l` (each the row of start layer `l`). Where more than one vector needs a layer's whole map
/// it is fused once for them all, by the same function a vector alone fuses it with (the same
/// bits). `false` when `check` meets a value that is not finite.
#[inline(always)]
fn chefer_states_serial<T: Value>(
    attn: &Stack<T>,
    grad: &Stack<T>,
    heads: Heads,
    k0: usize,
    check: bool,
    states: &mut [RowState],
    after: &mut dyn FnMut(usize, &[RowState]),
) -> bool {
    if check && !layers_finite(attn, Some(grad), 0..k0) {
        return false;
    }
    let n = attn.nk;
    let mut w = vec![0.0; attn.heads];
    let mut map: Vec<f64> = Vec::new();
    for l in (k0..attn.layers).rev() {
        let mut dense = 0;
        for s in states.iter() {
            dense += s.dense() as usize;
        }
        let shared = if dense > 1 {
            let fu = chefer_fuse(heads, grad, l, &mut w);
            map.resize(n * n, 0.0);
            if !chefer_layer(fu, attn, grad, l, &mut map, check) {
                return false;
            }
            true
        } else {
            false
        };
        for s in states.iter_mut() {
            let fused = (shared && s.dense()).then_some(map.as_slice());
            if !s.layer(heads, attn, grad, l, check, fused) {
                return false;
            }
        }
        after(l, states);
    }
    true
}

/// Steps at least this big (attention values, `L·H·N²`; as many again of gradient) have their
/// layers' maps fused on several threads: the row path is bound by memory bandwidth there, and
/// one core alone does not draw all of it.
pub(crate) const PAR_MIN_VALUES: usize = 1 << 19;

/// The most memory the parallel row path holds in fused maps at once.
const PAR_MAX_BYTES: usize = 16 << 20;

/// How many of the caller's `threads` the row path of this step uses: 1 below
/// [`PAR_MIN_VALUES`] or with fewer than two layers to fuse.
fn par_threads<T: Value>(attn: &Stack<T>, k0: usize, threads: usize) -> usize {
    let values = attn.layers * attn.heads * attn.nq * attn.nk;
    let layers = attn.layers.saturating_sub(k0);
    if values < PAR_MIN_VALUES || layers < 2 {
        return 1;
    }
    threads.clamp(1, layers)
}

/// One thread's share of a layer in [`chefer_states_par`]: the layer, its head weights
/// (gradnorm) and the band of rows of its fused map.
type Band<'m> = (usize, &'m [f64], &'m mut [f64]);

/// The row vector of the row path, with its buffers.
pub(crate) struct RowState {
    pub(crate) r: Vec<f64>,
    acc: Vec<f64>,
    buf: Vec<f64>,
    w: Vec<f64>,
    f: Vec<f64>,
}

impl RowState {
    pub(crate) fn new<T: Value>(attn: &Stack<T>, r: Vec<f64>) -> RowState {
        RowState::of(attn.nk, attn.heads, r)
    }

    /// The state of a step of `n` tokens and `heads` heads, starting at `r`.
    pub(crate) fn of(n: usize, heads: usize, r: Vec<f64>) -> RowState {
        RowState {
            r,
            acc: vec![0.0; n],
            buf: vec![0.0; n],
            w: vec![0.0; heads],
            f: Vec::new(),
        }
    }

    /// Whether the next layer needs its whole map (most of `r` non-zero) rather than the rows
    /// of `r`'s non-zero entries.
    #[inline(always)]
    fn dense(&self) -> bool {
        let mut nnz = 0;
        for &x in &self.r {
            nnz += (x != 0.0) as usize;
        }
        4 * nnz >= self.r.len()
    }

    /// `r ← r + r·Ā_l`. `fused`: `Ā_l` computed (and, with `check`, checked) already; else it
    /// is computed here. `false` when `check` meets a value that is not finite.
    #[inline(always)]
    fn layer<T: Value>(
        &mut self,
        heads: Heads,
        attn: &Stack<T>,
        grad: &Stack<T>,
        l: usize,
        check: bool,
        fused: Option<&[f64]>,
    ) -> bool {
        let n = attn.nk;
        if self.dense() {
            // Most rows needed: the whole layer, head by head (contiguous streams), then r·Ā.
            let f = match fused {
                Some(f) => f,
                None => {
                    let fu = chefer_fuse(heads, grad, l, &mut self.w);
                    self.f.resize(n * n, 0.0);
                    if !chefer_layer(fu, attn, grad, l, &mut self.f, check) {
                        return false;
                    }
                    &self.f
                }
            };
            vecmat(&self.r, f, n, &mut self.acc);
            axpy(&mut self.acc, 1.0, &self.r);
        } else {
            // A few rows (the last layer: one): the layer is checked in one sweep per head map
            // (unless it was fused, and so checked, already), then only those rows are fused.
            if check && fused.is_none() && !layers_finite(attn, Some(grad), l..l + 1) {
                return false;
            }
            let fu = chefer_fuse(heads, grad, l, &mut self.w);
            self.acc.copy_from_slice(&self.r);
            for (j, &rj) in self.r.iter().enumerate() {
                if rj != 0.0 {
                    fuse_row(fu, attn, Some(grad), l, j, &mut self.buf);
                    axpy(&mut self.acc, rj, &self.buf);
                }
            }
        }
        std::mem::swap(&mut self.r, &mut self.acc);
        true
    }
}

/// The row path of several start vectors on `threads` threads: each fuses one band of rows of
/// every layer's map `Ā_l` (a wave of layers at a time, at most [`PAR_MAX_BYTES`] of maps),
/// this thread among them; then every vector goes through the maps in order here, and
/// `after(l, states)` sees them after each layer `l`. Every value gets the same operations in
/// the same order as on the serial path, so the same bits, whatever the thread count.
/// `Ok(false)` when `check` meets a value that is not finite.
#[allow(clippy::too_many_arguments)]
fn chefer_states_par<T: Value>(
    attn: &Stack<T>,
    grad: &Stack<T>,
    heads: Heads,
    k0: usize,
    check: bool,
    states: &mut [RowState],
    after: &mut dyn FnMut(usize, &[RowState]),
    threads: usize,
    level: Level,
) -> Result<bool, NoThread> {
    if check && !layers_finite_at(level, attn, Some(grad), 0..k0) {
        return Ok(false);
    }
    let (n, hn) = (attn.nk, attn.heads);
    let layers: Vec<usize> = (k0..attn.layers).rev().collect();
    // Up to `PAR_MAX_BYTES` of maps at once: every layer at N = 256 (12 layers: 6 MiB), in
    // waves beyond (π0, N = 868: two 6 MiB maps a wave; fresh memory is faulted in page by
    // page, and more maps cost more than the waves' thread starts).
    let per_wave = (PAR_MAX_BYTES / (8 * n * n).max(1)).clamp(1, layers.len());
    // Each thread fuses one band of rows of every layer of a wave: the same work for each, no
    // barrier until the wave is done.
    let band = n.div_ceil(threads).max(1);
    let mut maps = vec![vec![0.0; n * n]; per_wave];
    let mut weights = vec![vec![0.0; hn]; per_wave];
    for wave in layers.chunks(per_wave) {
        if heads == Heads::GradNorm {
            for (&l, w) in wave.iter().zip(weights.iter_mut()) {
                gradnorm_weights_at(level, grad, l, w);
            }
        }
        // jobs[t]: thread t's (layer, its weights, its band of that layer's map).
        let mut jobs: Vec<Vec<Band>> = (0..threads).map(|_| Vec::new()).collect();
        for ((&l, map), w) in wave.iter().zip(maps.iter_mut()).zip(&weights) {
            for (t, part) in map.chunks_mut(band * n).enumerate() {
                jobs[t].push((l, w.as_slice(), part));
            }
        }
        let work = |t: usize, mine: Vec<Band>| {
            let mut ok = true;
            for (l, w, part) in mine {
                let fu = match heads {
                    Heads::Mean => Fuse::CheferMean,
                    Heads::Max => Fuse::CheferMax,
                    Heads::GradNorm => Fuse::CheferWeighted(w),
                };
                let rows = t * band..(t * band + part.len() / n);
                ok &= chefer_layer_rows_at(level, fu, attn, grad, l, rows, part, check);
            }
            ok
        };
        let mut jobs = jobs.into_iter().enumerate();
        let first = jobs.next();
        let ok = std::thread::scope(|s| {
            let mut others = Vec::new();
            for (t, mine) in jobs {
                match std::thread::Builder::new().spawn_scoped(s, move || work(t, mine)) {
                    Ok(h) => others.push(h),
                    // The system gives no thread: the caller goes serial.
                    Err(_) => return Err(NoThread),
                }
            }
            let here = first.is_none_or(|(t, mine)| work(t, mine));
            Ok(others
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .fold(here, |a, b| a & b))
        })?;
        if !ok {
            return Ok(false);
        }
        for (&l, map) in wave.iter().zip(&maps) {
            // The map is checked (with `check`) and complete: no failure is left to meet.
            for row in states.iter_mut() {
                row_layer_at(level, row, heads, attn, grad, l, check, map);
            }
            after(l, states);
        }
    }
    Ok(true)
}

/// The system would not start a thread for [`chefer_states_par`].
#[derive(Debug)]
struct NoThread;

multiversion! {
    fn row_layer_at (
        row: &mut RowState, heads: Heads, attn: &Stack<T>, grad: &Stack<T>, l: usize,
        check: bool, map: &[f64],
    ) -> bool = row_layer_body;
}

#[inline(always)]
fn row_layer_body<T: Value>(
    row: &mut RowState,
    heads: Heads,
    attn: &Stack<T>,
    grad: &Stack<T>,
    l: usize,
    check: bool,
    map: &[f64],
) -> bool {
    row.layer(heads, attn, grad, l, check, Some(map))
}

multiversion! {
    /// One layer of the streamed row path ([`super::stream`]): `r ← r + r·Ā` for the layer of
    /// the one-layer stacks `attn` and `grad`, checked as it is fused; `false` on a value that
    /// is not finite. The operations [`chefer_states_at`] makes on that layer: the same bits.
    pub(crate) fn row_layer_streamed_at (
        row: &mut RowState, heads: Heads, attn: &Stack<T>, grad: &Stack<T>,
    ) -> bool = row_layer_streamed_body;
}

#[inline(always)]
fn row_layer_streamed_body<T: Value>(
    row: &mut RowState,
    heads: Heads,
    attn: &Stack<T>,
    grad: &Stack<T>,
) -> bool {
    row.layer(heads, attn, grad, 0, true, None)
}

/// Row `i` of [`chefer_full_at`], compiled for `level`, on up to `threads` threads.
#[allow(clippy::too_many_arguments)]
pub(crate) fn chefer_row<T: Value>(
    attn: &Stack<T>,
    grad: &Stack<T>,
    heads: Heads,
    k0: usize,
    check: bool,
    i: usize,
    level: Level,
    threads: usize,
) -> Option<Vec<f64>> {
    let mut e = vec![0.0; attn.nq];
    e[i] = 1.0;
    let mut states = [RowState::new(attn, e)];
    chefer_states(
        attn,
        grad,
        heads,
        k0,
        check,
        &mut states,
        &mut |_, _| {},
        level,
        threads,
    )
    .then(|| {
        let [row] = states;
        row.r
    })
}

/// The row path of several start vectors (each a [`RowState`]), compiled for `level`, on up to
/// `threads` threads: `after(l, states)` sees the vectors after each layer `l`, last first (a
/// layer may be seen twice: where the system gives no thread, the serial path starts over
/// from the start vectors, so `after` must write by layer, not append). `false` when `check`
/// meets a value that is not finite.
#[allow(clippy::too_many_arguments)]
pub(crate) fn chefer_states<T: Value>(
    attn: &Stack<T>,
    grad: &Stack<T>,
    heads: Heads,
    k0: usize,
    check: bool,
    states: &mut [RowState],
    after: &mut dyn FnMut(usize, &[RowState]),
    level: Level,
    threads: usize,
) -> bool {
    let t = par_threads(attn, k0, threads);
    if t > 1 {
        let start: Vec<Vec<f64>> = states.iter().map(|s| s.r.clone()).collect();
        match chefer_states_par(attn, grad, heads, k0, check, states, after, t, level) {
            Ok(ok) => return ok,
            Err(NoThread) => {
                for (s, r) in states.iter_mut().zip(start) {
                    s.r = r;
                }
            }
        }
    }
    chefer_states_at(level, attn, grad, heads, k0, check, states, after)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::relevancy::kernel::first_non_finite_map_at;
    use ndarray::Array4;

    /// Softmax-like rows and signed gradients from a xorshift stream.
    fn step(l: usize, h: usize, n: usize, seed: u64) -> (Array4<f64>, Array4<f64>) {
        let mut x = seed | 1;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut a = Array4::from_shape_simple_fn((l, h, n, n), || (3.0 * next()).exp());
        for mut row in a.rows_mut() {
            let s = row.sum();
            row /= s;
        }
        let g = Array4::from_shape_simple_fn((l, h, n, n), || 2.0 * next() - 1.0);
        (a, g)
    }

    fn e(n: usize, i: usize) -> Vec<f64> {
        let mut v = vec![0.0; n];
        v[i] = 1.0;
        v
    }

    const HEADS: [Heads; 3] = [Heads::Mean, Heads::GradNorm, Heads::Max];

    #[test]
    fn every_simd_level_gives_the_same_bits() {
        let levels = Level::available();
        assert_eq!(levels[0], Level::Baseline);
        for (n, l, h) in [(1, 1, 1), (5, 8, 4), (7, 3, 3), (41, 4, 2), (67, 2, 5)] {
            let (a, g) = step(l, h, n, 7 + n as u64);
            let (sa, sg) = (Stack::new(a.view()), Stack::new(g.view()));
            for heads in HEADS {
                for k0 in 0..l {
                    for check in [false, true] {
                        let base =
                            chefer_vec_at(Level::Baseline, &sa, &sg, heads, k0, check, e(n, n - 1));
                        let full = chefer_full_at(Level::Baseline, &sa, &sg, heads, k0, check);
                        for &lv in &levels[1..] {
                            let v = chefer_vec_at(lv, &sa, &sg, heads, k0, check, e(n, n - 1));
                            assert_eq!(v, base, "row, {lv:?} N={n} {heads:?} K={k0}");
                            let f = chefer_full_at(lv, &sa, &sg, heads, k0, check);
                            assert_eq!(f, full, "full, {lv:?} N={n} {heads:?} K={k0}");
                        }
                    }
                }
            }
            // A NaN is found at every level, in the same map.
            let mut bad = a.clone();
            bad[[l - 1, h - 1, n / 2, n - 1]] = f64::NAN;
            let sb = Stack::new(bad.view());
            let m = n * n;
            for &lv in &levels {
                assert_eq!(first_non_finite_map_at(lv, sa_data(&sa), m), None);
                assert_eq!(
                    first_non_finite_map_at(lv, sa_data(&sb), m),
                    Some(l * h - 1),
                    "{lv:?}"
                );
                assert_eq!(
                    chefer_vec_at(lv, &sb, &sg, Heads::Mean, 0, true, e(n, 0)),
                    None
                );
            }
        }
    }

    /// The parallel row path of one start vector.
    #[allow(clippy::too_many_arguments)]
    fn chefer_vec_par(
        attn: &Stack,
        grad: &Stack,
        heads: Heads,
        k0: usize,
        check: bool,
        r: Vec<f64>,
        threads: usize,
        level: Level,
    ) -> Result<Option<Vec<f64>>, NoThread> {
        let mut states = [RowState::new(attn, r)];
        let ok = chefer_states_par(
            attn,
            grad,
            heads,
            k0,
            check,
            &mut states,
            &mut |_, _| {},
            threads,
            level,
        )?;
        Ok(ok.then(|| {
            let [s] = states;
            s.r
        }))
    }

    fn sa_data<'s>(s: &'s Stack) -> &'s [f64] {
        s.data()
    }

    #[test]
    fn the_parallel_row_path_gives_the_serial_bits() {
        // Just at the size where the row path goes parallel.
        let (n, l, h) = (128, 4, 8);
        assert!(l * h * n * n >= PAR_MIN_VALUES);
        let (a, g) = step(l, h, n, 99);
        let (sa, sg) = (Stack::new(a.view()), Stack::new(g.view()));
        for heads in HEADS {
            for k0 in [0, 1, 2] {
                for check in [false, true] {
                    let serial = chefer_vec_serial(&sa, &sg, heads, k0, check, e(n, 3));
                    assert!(serial.is_some());
                    for threads in [2, 3, 5] {
                        for lv in Level::available() {
                            let p =
                                chefer_vec_par(&sa, &sg, heads, k0, check, e(n, 3), threads, lv)
                                    .expect("threads");
                            assert_eq!(p, serial, "{threads} threads, {lv:?}, {heads:?} K={k0}");
                        }
                    }
                }
            }
        }
        // A NaN in any layer, fused on any thread, stops it as it stops the serial path.
        for (li, row) in [(0, 0), (2, 70), (3, 127)] {
            let mut bad = g.clone();
            bad[[li, 5, row, 9]] = f64::INFINITY;
            let sb = Stack::new(bad.view());
            assert_eq!(
                chefer_vec_serial(&sa, &sb, Heads::Mean, 0, true, e(n, 3)),
                None
            );
            for threads in [2, 3] {
                assert_eq!(
                    chefer_vec_par(
                        &sa,
                        &sb,
                        Heads::Mean,
                        0,
                        true,
                        e(n, 3),
                        threads,
                        Level::best()
                    )
                    .expect("threads"),
                    None,
                    "layer {li} row {row}, {threads} threads"
                );
            }
        }
    }
}
