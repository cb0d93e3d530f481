//! One step's tensors and a block of steps, as the sources read them and the relevancy core
//! takes them.

use std::sync::Arc;

use ndarray::{Array4, ArrayView4};

use super::chunks::{Elem, Out};
use super::tree::Tree;
use super::EpisodeError;

/// The attention (or its gradient) of one step, in the layout of the episode, as f64.
#[derive(Debug, Clone, PartialEq)]
pub enum StepAttn {
    /// [L, H, N, N]
    SelfAttn(Array4<f64>),
    /// [Le, H, N, N], [Ld, H, Q, Q], [Ld, H, Q, N]
    EncDec {
        encoder: Array4<f64>,
        decoder: Array4<f64>,
        cross: Array4<f64>,
    },
}

/// One step's tensors: the attention, and the gradient of the requested target.
#[derive(Debug, Clone, PartialEq)]
pub struct StepTensors {
    pub step: usize,
    /// The number of valid tokens at this step (`n_tokens`; N where the file has none). The
    /// arrays are already cut to it: padding never leaves the reader.
    pub n_tokens: usize,
    /// The tokens this step has, where some are absent in between (`token_mask`): the arrays
    /// still hold every token (zeros at the absent ones), and relevancy is computed over these.
    pub present: Option<Vec<usize>>,
    pub attn: StepAttn,
    pub grad: Option<StepAttn>,
}

/// Floats in the width the file stores them (float16, float32, float64): the relevancy core
/// widens each value exactly as it loads it, so a float16 step stays a quarter of its f64 size
/// in memory.
#[derive(Debug, Clone, PartialEq)]
pub enum Floats {
    F16(Vec<half::f16>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Floats {
    pub fn len(&self) -> usize {
        match self {
            Floats::F16(v) => v.len(),
            Floats::F32(v) => v.len(),
            Floats::F64(v) => v.len(),
        }
    }
    /// Bytes per value.
    pub fn width(&self) -> usize {
        match self {
            Floats::F16(_) => 2,
            Floats::F32(_) => 4,
            Floats::F64(_) => 8,
        }
    }
    /// The values in at least `width` bytes each (exactly: every float16 is an f32, every f32
    /// an f64), to give the tensors of one step one type.
    pub fn widened(self, width: usize) -> Floats {
        match (self, width) {
            (Floats::F16(v), 4) => Floats::F32(v.into_iter().map(f32::from).collect()),
            (Floats::F16(v), 8) => Floats::F64(v.into_iter().map(f64::from).collect()),
            (Floats::F32(v), 8) => Floats::F64(v.into_iter().map(f64::from).collect()),
            (f, _) => f,
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Several consecutive steps read at once: `start..start + n_tokens.len()`.
#[derive(Debug, Clone, PartialEq)]
pub struct StepBlock {
    pub start: usize,
    /// The valid tokens of each step (N where the file has no `n_tokens`).
    pub n_tokens: Vec<usize>,
    /// The tokens each step has, where some are absent in between (`token_mask`): as
    /// [`StepTensors::present`].
    pub present: Vec<Option<Vec<usize>>>,
    pub data: BlockData,
}

/// The tensors of a [`StepBlock`].
#[derive(Debug, Clone, PartialEq)]
pub enum BlockData {
    /// A single-stream model: `attn` [B, L, H, N, N] and the gradient of each target asked
    /// for, in that order, of the same shape; `shape` is [L, H, N, N]. Not cut to
    /// `n_tokens`: [`StepBlock::step`] cuts.
    SelfAttn {
        shape: [usize; 4],
        attn: Floats,
        grads: Vec<Floats>,
        /// Whether the steps with absent tokens (`present`) are stored cut to their tokens
        /// ([`StepBlock::cut_present`]): `[L, H, m, m]` at the start of the step's place.
        cut: bool,
    },
    /// Any other layout, step by step as f64, already cut: `grads[target][step]`.
    Steps {
        attn: Vec<StepAttn>,
        grads: Vec<Vec<StepAttn>>,
    },
}

/// One step of a [`StepBlock`], with the gradient of one target (or none), cut to its valid
/// tokens.
#[derive(Debug, Clone)]
pub enum StepRef<'a> {
    F16(ArrayView4<'a, half::f16>, Option<ArrayView4<'a, half::f16>>),
    F32(ArrayView4<'a, f32>, Option<ArrayView4<'a, f32>>),
    F64(ArrayView4<'a, f64>, Option<ArrayView4<'a, f64>>),
    /// An encoder-decoder step (or a source that reads step by step).
    Tensors(&'a StepAttn, Option<&'a StepAttn>),
}

impl StepBlock {
    /// How many steps the block holds.
    pub fn len(&self) -> usize {
        self.n_tokens.len()
    }
    pub fn is_empty(&self) -> bool {
        self.n_tokens.is_empty()
    }

    /// Step `start + i`, with the gradient of the `target`-th target asked for.
    pub fn step(&self, i: usize, target: Option<usize>) -> StepRef<'_> {
        let nt = self.n_tokens[i];
        match &self.data {
            BlockData::SelfAttn {
                shape,
                attn,
                grads,
                cut,
            } => {
                let m = self.cut_tokens_of(*cut, i).map(<[usize]>::len);
                match attn {
                    Floats::F16(a) => StepRef::F16(
                        step_view(a, i, shape, nt, m),
                        target.and_then(|t| match grads.get(t) {
                            Some(Floats::F16(g)) => Some(step_view(g, i, shape, nt, m)),
                            _ => None,
                        }),
                    ),
                    Floats::F32(a) => StepRef::F32(
                        step_view(a, i, shape, nt, m),
                        target.and_then(|t| match grads.get(t) {
                            Some(Floats::F32(g)) => Some(step_view(g, i, shape, nt, m)),
                            _ => None,
                        }),
                    ),
                    Floats::F64(a) => StepRef::F64(
                        step_view(a, i, shape, nt, m),
                        target.and_then(|t| match grads.get(t) {
                            Some(Floats::F64(g)) => Some(step_view(g, i, shape, nt, m)),
                            _ => None,
                        }),
                    ),
                }
            }
            BlockData::Steps { attn, grads } => {
                StepRef::Tensors(&attn[i], target.and_then(|t| grads.get(t)).map(|g| &g[i]))
            }
        }
    }

    /// The tokens of step `start + i` where its views ([`StepBlock::step`]) are cut to them
    /// (`[L, H, m, m]`, token `idx[k]` at position `k`); `None` where they hold every token.
    pub fn cut_tokens(&self, i: usize) -> Option<&[usize]> {
        match &self.data {
            BlockData::SelfAttn { cut, .. } => self.cut_tokens_of(*cut, i),
            BlockData::Steps { .. } => None,
        }
    }

    fn cut_tokens_of(&self, cut: bool, i: usize) -> Option<&[usize]> {
        if cut {
            self.present[i].as_deref()
        } else {
            None
        }
    }

    /// Cuts, in place, each step with absent tokens (`present`) to the tokens it has: the rows
    /// and columns of its tokens packed at the start of the step's place, in the file's width,
    /// so that the core computes over them without a copy of the step (a π0 step with an empty
    /// camera and a padded prompt: 612 of its 868 tokens). Idempotent.
    pub fn cut_present(&mut self) {
        let BlockData::SelfAttn {
            shape,
            attn,
            grads,
            cut,
        } = &mut self.data
        else {
            return;
        };
        if *cut {
            return;
        }
        let m: usize = shape.iter().product();
        for (i, p) in self.present.iter_mut().enumerate() {
            let Some(idx) = p else { continue };
            // Tokens past `n_tokens` are padding too.
            idx.retain(|&t| t < self.n_tokens[i].min(shape[2]));
            let region = i * m..(i + 1) * m;
            for fl in std::iter::once(&mut *attn).chain(grads.iter_mut()) {
                match fl {
                    Floats::F16(v) => pack(&mut v[region.clone()], shape, idx),
                    Floats::F32(v) => pack(&mut v[region.clone()], shape, idx),
                    Floats::F64(v) => pack(&mut v[region.clone()], shape, idx),
                }
            }
        }
        *cut = true;
    }

    /// Step `start + i` as [`StepTensors`] (f64, every token: a cut step's absent tokens 0),
    /// with the `target`-th gradient.
    pub fn tensors(&self, i: usize, target: Option<usize>) -> StepTensors {
        if let Some(idx) = self.cut_tokens(i) {
            return self.uncut_tensors(i, target, idx);
        }
        let widen32 = |v: ArrayView4<f32>| v.mapv(f64::from);
        let widen16 = |v: ArrayView4<half::f16>| v.mapv(f64::from);
        let (attn, grad) = match self.step(i, target) {
            StepRef::F16(a, g) => (
                StepAttn::SelfAttn(widen16(a)),
                g.map(|g| StepAttn::SelfAttn(widen16(g))),
            ),
            StepRef::F32(a, g) => (
                StepAttn::SelfAttn(widen32(a)),
                g.map(|g| StepAttn::SelfAttn(widen32(g))),
            ),
            StepRef::F64(a, g) => (
                StepAttn::SelfAttn(a.to_owned()),
                g.map(|g| StepAttn::SelfAttn(g.to_owned())),
            ),
            StepRef::Tensors(a, g) => (a.clone(), g.cloned()),
        };
        StepTensors {
            step: self.start + i,
            n_tokens: self.n_tokens[i],
            present: self.present[i].clone(),
            attn,
            grad,
        }
    }
}

impl StepBlock {
    /// A cut step put back among every token, as f64, zeros at the absent ones.
    fn uncut_tensors(&self, i: usize, target: Option<usize>, idx: &[usize]) -> StepTensors {
        let BlockData::SelfAttn { shape, .. } = &self.data else {
            unreachable!("only single-stream blocks are cut")
        };
        let nt = self.n_tokens[i].min(shape[2]);
        let spread = |v: ArrayView4<f64>| {
            let mut out = Array4::<f64>::zeros((shape[0], shape[1], nt, nt));
            for l in 0..shape[0] {
                for h in 0..shape[1] {
                    for (a, &p) in idx.iter().enumerate() {
                        for (b, &q) in idx.iter().enumerate() {
                            out[[l, h, p, q]] = v[[l, h, a, b]];
                        }
                    }
                }
            }
            out
        };
        let (attn, grad) = match self.step(i, target) {
            StepRef::F16(a, g) => (
                spread(a.mapv(f64::from).view()),
                g.map(|g| spread(g.mapv(f64::from).view())),
            ),
            StepRef::F32(a, g) => (
                spread(a.mapv(f64::from).view()),
                g.map(|g| spread(g.mapv(f64::from).view())),
            ),
            StepRef::F64(a, g) => (spread(a), g.map(spread)),
            StepRef::Tensors(..) => unreachable!("only single-stream blocks are cut"),
        };
        StepTensors {
            step: self.start + i,
            n_tokens: self.n_tokens[i],
            present: self.present[i].clone(),
            attn: StepAttn::SelfAttn(attn),
            grad: grad.map(StepAttn::SelfAttn),
        }
    }
}

/// Runs of consecutive indices of `idx` (increasing), as (start, length): a camera's patches,
/// the prompt's words, one move each.
fn runs(idx: &[usize]) -> Vec<(usize, usize)> {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &c in idx {
        match runs.last_mut() {
            Some((s, len)) if *s + *len == c => *len += 1,
            _ => runs.push((c, 1)),
        }
    }
    runs
}

/// The rows and columns `idx` (increasing) of every `[N, N]` map of one `[L, H, N, N]` step,
/// packed in place at its start: each value moves to an index at or before its own, in
/// increasing order, so nothing is overwritten before it is read.
fn pack<T: Copy>(v: &mut [T], shape: &[usize; 4], idx: &[usize]) {
    let (n, k) = (shape[2], idx.len());
    let runs = runs(idx);
    let mut w = 0;
    for map in 0..shape[0] * shape[1] {
        let base = map * n * n;
        for &r in idx {
            let row = base + r * n;
            for &(c, len) in &runs {
                v.copy_within(row + c..row + c + len, w);
                w += len;
            }
        }
    }
    debug_assert_eq!(w, shape[0] * shape[1] * k * k);
}

/// Step `i` of a block of `[L, H, N, N]` steps, cut to its `nt` valid tokens; a step packed to
/// `m` tokens ([`StepBlock::cut_present`]) as `[L, H, m, m]`.
fn step_view<'a, T>(
    v: &'a [T],
    i: usize,
    shape: &[usize; 4],
    nt: usize,
    cut: Option<usize>,
) -> ArrayView4<'a, T> {
    let m: usize = shape.iter().product();
    if let Some(k) = cut {
        let len = shape[0] * shape[1] * k * k;
        return ArrayView4::from_shape((shape[0], shape[1], k, k), &v[i * m..i * m + len])
            .expect("a cut step fits its place");
    }
    let v = ArrayView4::from_shape(
        (shape[0], shape[1], shape[2], shape[3]),
        &v[i * m..(i + 1) * m],
    )
    .expect("a block holds whole steps");
    if nt < shape[2] || nt < shape[3] {
        v.slice_move(ndarray::s![.., .., ..nt.min(shape[2]), ..nt.min(shape[3])])
    } else {
        v
    }
}

/// One step of a single-stream file read a run of layers at a time ([`super::Episode::step_layers`]):
/// the attention and one target's gradient, in the file's width, never the whole step at once.
#[derive(Debug)]
pub struct StepLayers {
    pub(super) tree: Arc<dyn Tree>,
    pub(super) attn: String,
    pub(super) grad: Option<String>,
    /// The entry of the full tensors that holds the step.
    pub(super) entry: usize,
    pub step: usize,
    /// `[L, H, N, N]` as the file stores the step.
    pub shape: [usize; 4],
    /// The width both tensors are stored in.
    pub elem: Elem,
    /// Layers per read: runs start at multiples of it (the last may be shorter).
    pub unit: usize,
    /// The tokens the step has, where some are absent (`token_mask`): relevancy is computed
    /// over these, as for a block ([`StepBlock::cut_present`]).
    pub present: Option<Vec<usize>>,
    /// Whether [`StepLayers::read`] reads only the present tokens' rows of each map.
    pub(super) token_rows: bool,
}

impl StepLayers {
    /// Whether the gradient is read.
    pub fn has_grad(&self) -> bool {
        self.grad.is_some()
    }

    /// Whether [`StepLayers::read`] gives the present tokens' rows only (`[len, H, m, N]`):
    /// the columns are left to cut ([`pack_cols`]).
    pub fn rows_cut(&self) -> bool {
        self.token_rows && self.present.is_some()
    }

    /// The values one read of `layers` gives: `len·H·N²`, or `len·H·m·N` where
    /// [`StepLayers::rows_cut`].
    pub fn read_len(&self, layers: usize) -> usize {
        let [_, h, n, _] = self.shape;
        let rows = match (&self.present, self.token_rows) {
            (Some(idx), true) => idx.len(),
            _ => n,
        };
        layers * h * rows * n
    }

    /// Layers `layers` of the attention and, where one is read, the gradient, each
    /// [`StepLayers::read_len`] values. `Ok(false)`: this part cannot be read on its own; read
    /// the step whole.
    pub fn read(
        &self,
        layers: std::ops::Range<usize>,
        attn: Out<'_>,
        grad: Option<Out<'_>>,
    ) -> Result<bool, EpisodeError> {
        let tokens = if self.token_rows {
            self.present.as_deref()
        } else {
            None
        };
        if !self
            .tree
            .read_rows(&self.attn, self.entry, layers.clone(), tokens, attn)?
        {
            return Ok(false);
        }
        match (&self.grad, grad) {
            (Some(p), Some(g)) => self.tree.read_rows(p, self.entry, layers, tokens, g),
            (None, None) => Ok(true),
            _ => Ok(false),
        }
    }

    /// The runs of layers, last first, as [`StepLayers::read`] takes them.
    pub fn runs(&self) -> Vec<std::ops::Range<usize>> {
        let (l, u) = (self.shape[0], self.unit.max(1));
        let mut out: Vec<std::ops::Range<usize>> = (0..l.div_ceil(u))
            .map(|i| i * u..((i + 1) * u).min(l))
            .collect();
        out.reverse();
        out
    }
}

/// [`StepBlock::cut_present`]'s packing of one run of layers (`[len, H, N, N]`) to the tokens
/// `idx`, in place: `[len, H, m, m]` at the start of `v`.
pub fn pack_layers<T: Copy>(v: &mut [T], layers: usize, heads: usize, n: usize, idx: &[usize]) {
    pack(v, &[layers, heads, n, n], idx);
}

/// The columns `idx` of each of `maps` maps of `m` rows and `n` columns (`[maps, m, n]`, the
/// rows cut already), packed in place at the start of `v`: `[maps, m, m]`, each value moved to
/// an index at or before its own, in increasing order.
pub fn pack_cols<T: Copy>(v: &mut [T], maps: usize, m: usize, n: usize, idx: &[usize]) {
    let runs = runs(idx);
    let mut w = 0;
    for r in 0..maps * m {
        let row = r * n;
        for &(c, len) in &runs {
            v.copy_within(row + c..row + c + len, w);
            w += len;
        }
    }
    debug_assert_eq!(w, maps * m * idx.len());
}
