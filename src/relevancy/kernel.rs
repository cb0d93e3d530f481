//! Shared machinery of the relevancy core: validated, contiguous attention stacks, head fusion
//! of one row at a time, layer indices, and the small vector kernels the rules are built from.
//!
//! Everything here works on contiguous `f64` slices and reuses caller-provided buffers, so the
//! per-layer and per-head work allocates nothing.

use std::borrow::Cow;

use ndarray::{linalg::general_mat_mul, Array1, Array2, ArrayView2, ArrayView3, ArrayView4};

use super::{Method, RelevancyError};

/// An input value type of the core: `f64`, or `f32` as episode files store attention.
/// Every operation widens it to `f64` first (exactly) and accumulates in `f64`, so an `f32`
/// input gives the same bits as the same values widened to `f64` beforehand: half the bytes
/// read, nothing changed.
pub trait Value: Copy + Send + Sync + std::fmt::Debug + 'static {
    /// The NumPy name of the type (`float16`, `float32`, `float64`).
    const NAME: &'static str;
    /// The value as `f64` (exact).
    fn f(self) -> f64;
}

impl Value for f64 {
    const NAME: &'static str = "float64";
    #[inline(always)]
    fn f(self) -> f64 {
        self
    }
}

impl Value for f32 {
    const NAME: &'static str = "float32";
    #[inline(always)]
    fn f(self) -> f64 {
        self as f64
    }
}

/// float16, as π0-size episodes store attention: widened exactly as it is loaded, so a step
/// stays float16 in memory (a quarter of its f64 bytes) and gives the bits of the same values
/// widened beforehand.
impl Value for half::f16 {
    const NAME: &'static str = "float16";
    #[inline(always)]
    fn f(self) -> f64 {
        f16_bits_to_f32(self.to_bits()) as f64
    }
}

/// The float16 with bits `h` as an f32, exactly (every float16 is an f32): branch-free integer
/// and float operations that vectorise inside the kernels' loops (`half`'s own conversion asks
/// the CPU for F16C at every call, which keeps a loop scalar). The magnitude's bits shifted
/// into an f32's place are the value times 2^-112, normal or subnormal; one exact
/// multiplication by 2^112 rescales it. Infinities and NaNs (exponent 31) take the f32
/// exponent 255 with their payload.
#[inline(always)]
pub fn f16_bits_to_f32(h: u16) -> f32 {
    let h = h as u32;
    let sign = (h & 0x8000) << 16;
    let mag = (h & 0x7fff) << 13;
    let scaled = (f32::from_bits(mag) * f32::from_bits(0x7780_0000)).to_bits();
    let bits = if h & 0x7c00 == 0x7c00 {
        mag | 0x7f80_0000
    } else {
        scaled
    };
    f32::from_bits(bits | sign)
}

/// The vector extensions a multiversioned kernel is compiled for. The crate is built for the
/// baseline of its target (x86-64: SSE2, two `f64` lanes), so that one binary runs on any
/// machine; the hot loops are compiled again for AVX2 + FMA and for AVX-512 and chosen at run
/// time ([`Level::best`], or the caller's [`super::Exec`]). The versions compute bit-identical
/// results: no reduction is reordered and nothing is contracted into an FMA, so the choice
/// changes the speed only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// The target's baseline.
    Baseline,
    /// x86-64-v3: AVX2, FMA, BMI.
    V3,
    /// x86-64-v4: AVX-512 F/VL/DQ/BW/CD on top of v3.
    V4,
}

impl Level {
    /// Whether this CPU can run the level.
    #[inline]
    pub fn supported(self) -> bool {
        match self {
            Level::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            Level::V3 => v3_detected(),
            #[cfg(target_arch = "x86_64")]
            Level::V4 => v3_detected() && v4_detected(),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The best level this CPU runs (a property of the machine: no setting, no state).
    #[inline]
    pub fn best() -> Level {
        if Level::V4.supported() {
            Level::V4
        } else if Level::V3.supported() {
            Level::V3
        } else {
            Level::Baseline
        }
    }

    /// A level by [`Level::name`].
    pub fn parse(s: &str) -> Option<Level> {
        [Level::Baseline, Level::V3, Level::V4]
            .into_iter()
            .find(|l| l.name() == s)
    }

    /// Every level this CPU can run, baseline first.
    pub fn available() -> Vec<Level> {
        [Level::Baseline, Level::V3, Level::V4]
            .into_iter()
            .filter(|l| l.supported())
            .collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            Level::Baseline => "baseline",
            Level::V3 => "avx2",
            Level::V4 => "avx512",
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline]
fn v3_detected() -> bool {
    is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("fma")
        && is_x86_feature_detected!("bmi1")
        && is_x86_feature_detected!("bmi2")
}

#[cfg(target_arch = "x86_64")]
#[inline]
fn v4_detected() -> bool {
    is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512vl")
        && is_x86_feature_detected!("avx512dq")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512cd")
}

/// Defines `fn $at(level, args) -> R`, which runs `$body(args)` compiled for `level` (the
/// caller's [`super::Exec`], or [`Level::best`]), generic over the input [`Value`] `T` (the
/// arguments' types may name it). `$body` and everything hot it calls must be
/// `#[inline(always)]`, so that it is compiled again inside each versioned wrapper; a level
/// this CPU lacks falls back to the baseline.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $at:ident ($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty = $body:path;) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $at<T: $crate::relevancy::kernel::Value>(level: $crate::relevancy::kernel::Level, $($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx512cd,avx2,fma,bmi1,bmi2")]
                fn v4<T: $crate::relevancy::kernel::Value>($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx2,fma,bmi1,bmi2")]
                fn v3<T: $crate::relevancy::kernel::Value>($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                if level == $crate::relevancy::kernel::Level::V4 && level.supported() {
                    // SAFETY: the CPU has every feature v4 is compiled for (checked above).
                    return unsafe { v4($($arg),*) };
                }
                if level == $crate::relevancy::kernel::Level::V3 && level.supported() {
                    // SAFETY: the CPU has every feature v3 is compiled for (checked above).
                    return unsafe { v3($($arg),*) };
                }
            }
            let _ = level;
            $body($($arg),*)
        }
    };
}
pub(crate) use multiversion;

/// One attention (or gradient) stack `[L, H, Nq, Nk]`, contiguous in standard order.
#[derive(Debug, Clone)]
pub(crate) struct Stack<'a, T: Value = f64> {
    data: Cow<'a, [T]>,
    pub layers: usize,
    pub heads: usize,
    /// Query count (rows of each map).
    pub nq: usize,
    /// Key count (columns of each map).
    pub nk: usize,
}

impl<'a, T: Value> Stack<'a, T> {
    /// Borrows a standard-layout view; copies anything else (once) into standard order.
    pub fn new(v: ArrayView4<'a, T>) -> Stack<'a, T> {
        let (layers, heads, nq, nk) = v.dim();
        let data = match v.to_slice() {
            Some(s) => Cow::Borrowed(s),
            None => Cow::Owned(v.iter().copied().collect()),
        };
        Stack {
            data,
            layers,
            heads,
            nq,
            nk,
        }
    }

    /// A one-layer stack from a `[H, Nq, Nk]` view.
    pub fn from3(v: ArrayView3<'a, T>) -> Stack<'a, T> {
        let (heads, nq, nk) = v.dim();
        let data = match v.to_slice() {
            Some(s) => Cow::Borrowed(s),
            None => Cow::Owned(v.iter().copied().collect()),
        };
        Stack {
            data,
            layers: 1,
            heads,
            nq,
            nk,
        }
    }

    /// Every value, in standard order.
    #[cfg(test)]
    pub fn data(&self) -> &[T] {
        &self.data
    }

    pub fn shape(&self) -> [usize; 4] {
        [self.layers, self.heads, self.nq, self.nk]
    }

    /// The `[Nq, Nk]` map of head `h` of layer `l`.
    #[inline(always)]
    pub fn head(&self, l: usize, h: usize) -> &[T] {
        let m = self.nq * self.nk;
        let off = (l * self.heads + h) * m;
        &self.data[off..off + m]
    }

    /// Row `j` of head `h` of layer `l`.
    #[inline(always)]
    pub fn row(&self, l: usize, h: usize, j: usize) -> &[T] {
        let off = ((l * self.heads + h) * self.nq + j) * self.nk;
        &self.data[off..off + self.nk]
    }

    /// The first NaN or Inf, in (layer, head, row, column) order.
    pub fn check_finite(&self, tensor: &str) -> Result<(), RelevancyError> {
        let m = self.nq * self.nk;
        if m == 0 {
            return Ok(());
        }
        let Some(i) = first_non_finite_map_at(Level::best(), &self.data, m) else {
            return Ok(());
        };
        let map = &self.data[i * m..(i + 1) * m];
        let value = map
            .iter()
            .map(|x| x.f())
            .find(|x| !x.is_finite())
            .unwrap_or(0.0);
        Err(RelevancyError::NonFinite {
            tensor: tensor.to_string(),
            layer: i / self.heads.max(1),
            head: i % self.heads.max(1),
            value,
        })
    }
}

multiversion! {
    /// The index of the first `m`-long map of `data` that holds a NaN or Inf.
    pub(crate) fn first_non_finite_map_at (data: &[T], m: usize) -> Option<usize>
        = first_non_finite_map_body;
}

// Plain loops, not iterator adaptors: `Iterator::all` and friends are generic functions
// outside the versioned wrapper, compiled (and not always inlined) for the baseline.
#[inline(always)]
fn first_non_finite_map_body<T: Value>(data: &[T], m: usize) -> Option<usize> {
    // One sweep over everything (the common case, and one long loop even for tiny maps), then,
    // only when something is wrong, the map that holds it.
    if all_finite(data) {
        return None;
    }
    for (i, map) in data.chunks(m.max(1)).enumerate() {
        if !all_finite(map) {
            return Some(i);
        }
    }
    None
}

/// Whether every value is finite: `x − x` is 0 for finite `x` and NaN otherwise. An OR of
/// comparisons, not a floating-point sum, so the loop vectorises without reordering anything.
#[inline(always)]
#[allow(clippy::eq_op)] // `x - x` is the point: it is NaN for NaN and ±Inf.
pub(crate) fn all_finite<T: Value>(x: &[T]) -> bool {
    let mut bad = false;
    for &v in x {
        let v = v.f();
        bad |= v - v != 0.0;
    }
    !bad
}

/// Whether the layers `range` are finite in `attn` (and `grad`).
#[inline(always)]
pub(crate) fn layers_finite<T: Value>(
    attn: &Stack<T>,
    grad: Option<&Stack<T>>,
    range: std::ops::Range<usize>,
) -> bool {
    for l in range {
        for h in 0..attn.heads {
            if !all_finite(attn.head(l, h)) {
                return false;
            }
            if let Some(g) = grad {
                if !all_finite(g.head(l, h)) {
                    return false;
                }
            }
        }
    }
    true
}

pub(crate) fn shape_err(what: &str, detail: String) -> RelevancyError {
    RelevancyError::Shape {
        what: what.to_string(),
        detail,
    }
}

/// Checks that `grad` has exactly the shape of `attn`.
pub(crate) fn same_shape<T: Value>(
    what: &str,
    attn: &Stack<T>,
    grad: &Stack<T>,
) -> Result<(), RelevancyError> {
    if attn.shape() != grad.shape() {
        return Err(shape_err(
            what,
            format!(
                "gradient has shape {:?}, attention has {:?}",
                grad.shape(),
                attn.shape()
            ),
        ));
    }
    Ok(())
}

/// Heads must exist wherever layers do.
pub(crate) fn need_heads<T: Value>(what: &str, s: &Stack<T>) -> Result<(), RelevancyError> {
    if s.layers > 0 && s.heads == 0 {
        return Err(shape_err(what, format!("{} layers with 0 heads", s.layers)));
    }
    Ok(())
}

/// The gradient stack a gradient method needs, or [`RelevancyError::NoGradient`].
pub(crate) fn need_grad<T>(method: Method, grad: Option<&T>) -> Result<&T, RelevancyError> {
    grad.ok_or(RelevancyError::NoGradient { method })
}

/// First layer of `K..L`: `K` in `0..L`, or `-L..=-1` counting from the end. `K = 0` is valid
/// for any `L`, including `L = 0` (no layers: the empty product).
pub(crate) fn start_layer(what: &str, k: i64, layers: usize) -> Result<usize, RelevancyError> {
    if k == 0 {
        return Ok(0);
    }
    one_layer(what, k, layers)
}

/// One layer index: `0..L`, or `-L..=-1` counting from the end.
pub(crate) fn one_layer(what: &str, k: i64, layers: usize) -> Result<usize, RelevancyError> {
    let l = layers as i64;
    let idx = if k < 0 { l + k } else { k };
    if idx < 0 || idx >= l {
        return Err(RelevancyError::Layer {
            what: what.to_string(),
            index: k,
            layers,
        });
    }
    Ok(idx as usize)
}

/// How the heads of one layer become one map.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Fuse<'w> {
    /// Chefer rule 5: `mean_h max(0, ∇A_h ⊙ A_h)`.
    CheferMean,
    /// `Σ_h w_h max(0, ∇A_h ⊙ A_h)` with weights that sum to 1 (gradnorm).
    CheferWeighted(&'w [f64]),
    /// `max_h max(0, ∇A_h ⊙ A_h)`.
    CheferMax,
    /// `mean_h A_h` (raw attention, rollout with mean fusion).
    Mean,
    /// `max_h A_h`.
    Max,
    /// `min_h A_h`.
    Min,
    /// Gradient rollout: `max(0, mean_h(A_h ⊙ ∇A_h))`, the clamp after the mean.
    GradMean,
    /// Attention Grad-CAM with per-head weights `w_h`: `max(0, mean_h(w_h A_h))`.
    GradCam(&'w [f64]),
}

/// `max(0, x)` as one `maxsd` (NaN gives 0: inputs are checked finite, before or as they are
/// fused, and a result from a non-finite input is never returned).
#[inline(always)]
fn pos(x: f64) -> f64 {
    if x > 0.0 {
        x
    } else {
        0.0
    }
}

/// Row `j` of layer `l`, heads fused by `f`, written to `out` (length `Nk`).
/// `grad` must be given for the gradient fusions; the callers guarantee it.
#[inline(always)]
pub(crate) fn fuse_row<T: Value>(
    f: Fuse,
    attn: &Stack<T>,
    grad: Option<&Stack<T>>,
    l: usize,
    j: usize,
    out: &mut [f64],
) {
    let hn = attn.heads;
    let inv_h = 1.0 / hn as f64;
    let g = |h: usize| grad.expect("fusion needs the gradient").row(l, h, j);
    match f {
        Fuse::CheferMean => {
            for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, 0, j)).zip(g(0)) {
                *o = pos(a.f() * d.f());
            }
            for h in 1..hn {
                for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, h, j)).zip(g(h)) {
                    *o += pos(a.f() * d.f());
                }
            }
            if hn > 1 {
                out.iter_mut().for_each(|o| *o *= inv_h);
            }
        }
        Fuse::CheferWeighted(w) => {
            out.fill(0.0);
            for (h, &wh) in w.iter().enumerate().take(hn) {
                if wh == 0.0 {
                    continue;
                }
                for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, h, j)).zip(g(h)) {
                    *o += wh * pos(a.f() * d.f());
                }
            }
        }
        Fuse::CheferMax => {
            out.fill(0.0);
            for h in 0..hn {
                for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, h, j)).zip(g(h)) {
                    let x = a.f() * d.f();
                    *o = if x > *o { x } else { *o };
                }
            }
        }
        Fuse::Mean => {
            widen_into(out, attn.row(l, 0, j));
            for h in 1..hn {
                for (o, &a) in out.iter_mut().zip(attn.row(l, h, j)) {
                    *o += a.f();
                }
            }
            out.iter_mut().for_each(|o| *o *= inv_h);
        }
        Fuse::Max => {
            widen_into(out, attn.row(l, 0, j));
            for h in 1..hn {
                for (o, &a) in out.iter_mut().zip(attn.row(l, h, j)) {
                    let a = a.f();
                    *o = if a > *o { a } else { *o };
                }
            }
        }
        Fuse::Min => {
            widen_into(out, attn.row(l, 0, j));
            for h in 1..hn {
                for (o, &a) in out.iter_mut().zip(attn.row(l, h, j)) {
                    let a = a.f();
                    *o = if a < *o { a } else { *o };
                }
            }
        }
        Fuse::GradMean => {
            out.fill(0.0);
            for h in 0..hn {
                for ((o, &a), &d) in out.iter_mut().zip(attn.row(l, h, j)).zip(g(h)) {
                    *o += a.f() * d.f();
                }
            }
            out.iter_mut().for_each(|o| *o = pos(*o * inv_h));
        }
        Fuse::GradCam(w) => {
            out.fill(0.0);
            for (h, &wh) in w.iter().enumerate().take(hn) {
                for (o, &a) in out.iter_mut().zip(attn.row(l, h, j)) {
                    *o += wh * a.f();
                }
            }
            out.iter_mut().for_each(|o| *o = pos(*o * inv_h));
        }
    }
}

/// `out[i] = x[i]` widened (exact), the lengths cut to one.
#[inline(always)]
fn widen_into<T: Value>(out: &mut [f64], x: &[T]) {
    let n = out.len().min(x.len());
    let (out, x) = (&mut out[..n], &x[..n]);
    for k in 0..n {
        out[k] = x[k].f();
    }
}

/// `out[k] = step(out[k], a[k] * d[k])` over a head's map; `false` when a product is not
/// finite (NaN or infinite `a` or `d`, or an overflow), found as `p − p ≠ 0` in an OR that
/// rides along: one plain indexed loop over slices cut to one length, which vectorises.
#[inline(always)]
#[allow(clippy::eq_op)] // `p - p`: NaN for a NaN or infinite product, 0 otherwise.
fn fused_pass<T: Value>(out: &mut [f64], a: &[T], d: &[T], step: impl Fn(f64, f64) -> f64) -> bool {
    let n = out.len().min(a.len()).min(d.len());
    let (out, a, d) = (&mut out[..n], &a[..n], &d[..n]);
    let mut bad = false;
    for k in 0..n {
        let p = a[k].f() * d[k].f();
        out[k] = step(out[k], p);
        bad |= p - p != 0.0;
    }
    !bad
}

/// The chefer map `Ā` of layer `l` into `out` (`Nq * Nk`), head by head: each head's map is
/// one contiguous stream, so this is the memory-friendly order for whole layers. With `check`,
/// returns `false` when a product `∇A ⊙ A` is not finite (a NaN or Inf in either, or an
/// overflow), leaving `out` unspecified.
/// For the chefer fusions only (anything else is taken as `CheferMean`).
#[inline(always)]
pub(crate) fn chefer_layer<T: Value>(
    f: Fuse,
    attn: &Stack<T>,
    grad: &Stack<T>,
    l: usize,
    out: &mut [f64],
    check: bool,
) -> bool {
    chefer_layer_rows(f, attn, grad, l, 0..attn.nq, out, check)
}

/// Rows `rows` of [`chefer_layer`] into `out` (`rows.len() * Nk`), fused in bands of rows
/// ([`BAND_BYTES`] of the map at a time), every head over one band before the next: the band
/// stays in cache while the heads stream past it, where a whole map (6 MiB at N = 868) would go
/// to memory and back once per head. Every value gets the same operations in the same order
/// whatever the banding, so maps put together from row blocks have the same bits.
#[inline(always)]
pub(crate) fn chefer_layer_rows<T: Value>(
    f: Fuse,
    attn: &Stack<T>,
    grad: &Stack<T>,
    l: usize,
    rows: std::ops::Range<usize>,
    out: &mut [f64],
    check: bool,
) -> bool {
    let nk = attn.nk.max(1);
    let band = (BAND_BYTES / (8 * nk)).max(1);
    let mut start = rows.start;
    for part in out[..rows.len() * attn.nk].chunks_mut(band * nk) {
        let n = part.len() / nk;
        if !chefer_band(f, attn, grad, l, start..start + n, part, check) {
            return false;
        }
        start += n;
    }
    true
}

/// Rows `rows` of [`chefer_layer`], head by head over the whole range: each head's block of rows
/// is one contiguous stream.
#[inline(always)]
fn chefer_band<T: Value>(
    f: Fuse,
    attn: &Stack<T>,
    grad: &Stack<T>,
    l: usize,
    rows: std::ops::Range<usize>,
    out: &mut [f64],
    check: bool,
) -> bool {
    debug_assert!(matches!(
        f,
        Fuse::CheferMean | Fuse::CheferWeighted(_) | Fuse::CheferMax
    ));
    let hn = attn.heads;
    let span = rows.start * attn.nk..rows.end * attn.nk;
    out.fill(0.0);
    let max = matches!(f, Fuse::CheferMax);
    for h in 0..hn {
        let (a, d) = (
            &attn.head(l, h)[span.clone()],
            &grad.head(l, h)[span.clone()],
        );
        let w = match f {
            Fuse::CheferWeighted(w) => w[h],
            _ => 1.0 / hn as f64,
        };
        if !max && w == 0.0 {
            if check && !(all_finite(a) && all_finite(d)) {
                return false;
            }
            continue;
        }
        // One read of each map: the check rides along as `p − p` (0 for a finite product,
        // NaN when `a` or `d` is NaN or infinite, or the product overflows).
        let finite = if max {
            fused_pass(out, a, d, |o, p| if p > o { p } else { o })
        } else {
            fused_pass(out, a, d, |o, p| o + w * pos(p))
        };
        if check && !finite {
            return false;
        }
    }
    true
}

/// The bytes of a fused map [`chefer_layer`] fills at a time: about half of a core's L2.
pub(crate) const BAND_BYTES: usize = 256 << 10;

multiversion! {
    /// [`chefer_layer_rows`] for callers outside a versioned function.
    pub(crate) fn chefer_layer_rows_at (
        f: Fuse, attn: &Stack<T>, grad: &Stack<T>, l: usize, rows: std::ops::Range<usize>,
        out: &mut [f64], check: bool,
    ) -> bool = chefer_layer_rows;
}

multiversion! {
    /// [`layers_finite`] for callers outside a versioned function.
    pub(crate) fn layers_finite_at (
        attn: &Stack<T>, grad: Option<&Stack<T>>, range: std::ops::Range<usize>,
    ) -> bool = layers_finite;
}

/// The whole fused map of layer `l` into `out` (`Nq * Nk`, row-major).
#[inline(always)]
pub(crate) fn fuse_map<T: Value>(
    f: Fuse,
    attn: &Stack<T>,
    grad: Option<&Stack<T>>,
    l: usize,
    out: &mut [f64],
) {
    let nk = attn.nk;
    if nk == 0 {
        return;
    }
    for (j, row) in out.chunks_mut(nk).enumerate() {
        fuse_row(f, attn, grad, l, j, row);
    }
}

/// `Σ g(x_i)` in eight running sums (lanes `i mod 8`), added pairwise at the end, then the
/// remainder in order: a fixed order, so the same bits on every path and level, and a loop that
/// vectorises (one running sum is a chain of dependent additions that cannot).
#[inline(always)]
pub(crate) fn lane_sum<T: Value>(x: &[T], g: impl Fn(f64) -> f64) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..8 {
            acc[k] += g(c[k].f());
        }
    }
    let mut s = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
    for &v in rest {
        s += g(v.f());
    }
    s
}

/// Frobenius norm of a slice, without overflow for large finite values.
#[inline(always)]
fn frobenius<T: Value>(x: &[T]) -> f64 {
    let s = lane_sum(x, |v| v * v);
    if s.is_finite() {
        return s.sqrt();
    }
    let m = x.iter().fold(0.0f64, |m, v| m.max(v.f().abs()));
    if m == 0.0 {
        return 0.0;
    }
    let s = lane_sum(x, |v| (v / m) * (v / m));
    m * s.sqrt()
}

/// Gradnorm head weights of layer `l`: `‖∇A_h‖_F / Σ_h' ‖∇A_h'‖_F`, uniform when every
/// gradient of the layer is zero. Written to `w` (length H).
#[inline(always)]
pub(crate) fn gradnorm_weights<T: Value>(grad: &Stack<T>, l: usize, w: &mut [f64]) {
    for (h, wh) in w.iter_mut().enumerate() {
        *wh = frobenius(grad.head(l, h));
    }
    let m = w.iter().fold(0.0f64, |m, &v| m.max(v));
    if m == 0.0 || !m.is_finite() {
        let u = 1.0 / w.len() as f64;
        w.iter_mut().for_each(|v| *v = u);
        return;
    }
    w.iter_mut().for_each(|v| *v /= m);
    let s: f64 = w.iter().sum();
    w.iter_mut().for_each(|v| *v /= s);
}

/// Grad-CAM head weights of layer `l`: the mean of `∇A_h` over the whole map.
#[inline(always)]
pub(crate) fn gradcam_weights<T: Value>(grad: &Stack<T>, l: usize, w: &mut [f64]) {
    let m = (grad.nq * grad.nk).max(1) as f64;
    for (h, wh) in w.iter_mut().enumerate() {
        *wh = lane_sum(grad.head(l, h), |v| v) / m;
    }
}

multiversion! {
    /// [`gradcam_weights`] for callers outside a versioned function.
    pub(crate) fn gradcam_weights_at (grad: &Stack<T>, l: usize, w: &mut [f64]) -> ()
        = gradcam_weights;
}

multiversion! {
    /// [`gradnorm_weights`] for callers outside a versioned function.
    pub(crate) fn gradnorm_weights_at (grad: &Stack<T>, l: usize, w: &mut [f64]) -> ()
        = gradnorm_weights;
}

/// `acc += c * x`.
#[inline(always)]
pub(crate) fn axpy(acc: &mut [f64], c: f64, x: &[f64]) {
    for (a, &v) in acc.iter_mut().zip(x) {
        *a += c * v;
    }
}

/// `out = m · x` for a row-major `rows x cols` matrix `m` and a column vector `x`.
#[inline(always)]
pub(crate) fn matvec(m: &[f64], cols: usize, x: &[f64], out: &mut [f64]) {
    if cols == 0 {
        out.fill(0.0);
        return;
    }
    for (o, row) in out.iter_mut().zip(m.chunks(cols)) {
        *o = row.iter().zip(x).map(|(a, b)| a * b).sum();
    }
}

/// `out = xᵀ · m` for a row-major `rows x cols` matrix `m` and a row vector `x`.
#[inline(always)]
pub(crate) fn vecmat(x: &[f64], m: &[f64], cols: usize, out: &mut [f64]) {
    out.fill(0.0);
    if cols == 0 {
        return;
    }
    for (&c, row) in x.iter().zip(m.chunks(cols)) {
        if c != 0.0 {
            axpy(out, c, row);
        }
    }
}

/// `c = alpha · a · b + beta · c` on row-major slices (`a`: m x k, `b`: k x n, `c`: m x n).
#[allow(clippy::too_many_arguments)] // BLAS's shape: alpha, a, b, beta, c, m, k, n.
pub(crate) fn gemm(
    alpha: f64,
    a: &[f64],
    b: &[f64],
    beta: f64,
    c: &mut [f64],
    m: usize,
    k: usize,
    n: usize,
) {
    let av = ArrayView2::from_shape((m, k), a).expect("gemm a");
    let bv = ArrayView2::from_shape((k, n), b).expect("gemm b");
    let mut cv = ndarray::ArrayViewMut2::from_shape((m, n), c).expect("gemm c");
    general_mat_mul(alpha, &av, &bv, beta, &mut cv);
}

/// Rollout's per-layer matrix, in place: `(F + I)` with each row divided by its sum; a row
/// summing to zero (possible only with negative inputs) becomes an identity row, never NaN.
pub(crate) fn rollout_normalise(f: &mut [f64], n: usize) {
    if n == 0 {
        return;
    }
    for (j, row) in f.chunks_mut(n).enumerate() {
        row[j] += 1.0;
        let s: f64 = row.iter().sum();
        if s == 0.0 {
            row.fill(0.0);
            row[j] = 1.0;
        } else {
            let inv = 1.0 / s;
            row.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

/// One row of rollout's per-layer matrix, in place (see [`rollout_normalise`]).
#[inline(always)]
pub(crate) fn rollout_normalise_row(row: &mut [f64], j: usize) {
    row[j] += 1.0;
    let s: f64 = row.iter().sum();
    if s == 0.0 {
        row.fill(0.0);
        row[j] = 1.0;
    } else {
        let inv = 1.0 / s;
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

/// Row-major identity.
pub(crate) fn identity(n: usize) -> Vec<f64> {
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    v
}

/// The final guard: finite inputs so large that the products overflow are refused, so no NaN
/// or Inf ever leaves the core.
pub(crate) fn finite_out(v: &[f64]) -> Result<(), RelevancyError> {
    match v.iter().copied().find(|x| !x.is_finite()) {
        None => Ok(()),
        Some(value) => Err(RelevancyError::NonFinite {
            tensor: "result (overflow of finite inputs)".to_string(),
            layer: 0,
            head: 0,
            value,
        }),
    }
}

pub(crate) fn to_array2(
    v: Vec<f64>,
    rows: usize,
    cols: usize,
) -> Result<Array2<f64>, RelevancyError> {
    finite_out(&v)?;
    Ok(Array2::from_shape_vec((rows, cols), v).expect("shape of a result"))
}

pub(crate) fn to_array1(v: Vec<f64>) -> Result<Array1<f64>, RelevancyError> {
    finite_out(&v)?;
    Ok(Array1::from(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_float16_widens_exactly() {
        for h in 0..=u16::MAX {
            let want = half::f16::from_bits(h).to_f64();
            let got = half::f16::from_bits(h).f();
            if want.is_nan() {
                // NaN stays NaN with its sign (the checks refuse it whatever its payload).
                assert!(got.is_nan(), "{h:#06x}");
                assert_eq!(got.is_sign_negative(), h & 0x8000 != 0, "{h:#06x}");
            } else {
                assert_eq!(got.to_bits(), want.to_bits(), "{h:#06x}");
            }
        }
    }
}
