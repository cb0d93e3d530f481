//! One step's tensors and a block of steps, as the sources read them and the relevancy core
//! takes them.

use ndarray::{Array4, ArrayView4};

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

/// Floats in the width the file stores them: float16 and float32 as f32 (float16 widened
/// exactly), float64 as f64.
#[derive(Debug, Clone, PartialEq)]
pub enum Floats {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Floats {
    pub fn len(&self) -> usize {
        match self {
            Floats::F32(v) => v.len(),
            Floats::F64(v) => v.len(),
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
            BlockData::SelfAttn { shape, attn, grads } => match attn {
                Floats::F32(a) => StepRef::F32(
                    step_view(a, i, shape, nt),
                    target.and_then(|t| match grads.get(t) {
                        Some(Floats::F32(g)) => Some(step_view(g, i, shape, nt)),
                        _ => None,
                    }),
                ),
                Floats::F64(a) => StepRef::F64(
                    step_view(a, i, shape, nt),
                    target.and_then(|t| match grads.get(t) {
                        Some(Floats::F64(g)) => Some(step_view(g, i, shape, nt)),
                        _ => None,
                    }),
                ),
            },
            BlockData::Steps { attn, grads } => {
                StepRef::Tensors(&attn[i], target.and_then(|t| grads.get(t)).map(|g| &g[i]))
            }
        }
    }

    /// Step `start + i` as [`StepTensors`] (f64, cut), with the `target`-th gradient.
    pub fn tensors(&self, i: usize, target: Option<usize>) -> StepTensors {
        let widen32 = |v: ArrayView4<f32>| v.mapv(f64::from);
        let (attn, grad) = match self.step(i, target) {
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

/// Step `i` of a block of `[L, H, N, N]` steps, cut to its `nt` valid tokens.
fn step_view<'a, T>(v: &'a [T], i: usize, shape: &[usize; 4], nt: usize) -> ArrayView4<'a, T> {
    let m: usize = shape.iter().product();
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
