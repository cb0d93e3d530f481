//! The relevancy core: pure functions over ndarray views, accumulating in f64.
//!
//! Inputs for one step are as FORMAT.md stores them: `attn[L, H, N, N]` post-softmax
//! probabilities and `grad[L, H, N, N]` = d target / d attn, row = query, layer 0 first.
//! No files, no terminal, no global state.

use ndarray::{Array1, Array2, ArrayView4};

/// How a relevancy map is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Chefer, Gur & Wolf (2021), rules 5-6 (and 10-11 for encoder-decoder models).
    Chefer,
    /// The head mean of one layer's attention.
    Raw,
    /// Abnar & Zuidema's attention rollout.
    Rollout,
    /// Rollout of `max(0, mean_h(A ⊙ ∇A))`.
    GradRollout,
    /// Attention Grad-CAM.
    GradCam,
}

impl Method {
    pub const ALL: [Method; 5] = [
        Method::Chefer,
        Method::Raw,
        Method::Rollout,
        Method::GradRollout,
        Method::GradCam,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Method::Chefer => "chefer",
            Method::Raw => "raw",
            Method::Rollout => "rollout",
            Method::GradRollout => "grad-rollout",
            Method::GradCam => "gradcam",
        }
    }
    pub fn parse(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == s)
    }
    /// Whether the method needs the gradient of a target.
    pub fn needs_grad(self) -> bool {
        matches!(self, Method::Chefer | Method::GradRollout | Method::GradCam)
    }
}

/// How heads are weighted in the Chefer rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Heads {
    Mean,
    GradNorm,
    Max,
}

impl Heads {
    pub const ALL: [Heads; 3] = [Heads::Mean, Heads::GradNorm, Heads::Max];
    pub fn name(self) -> &'static str {
        match self {
            Heads::Mean => "mean",
            Heads::GradNorm => "gradnorm",
            Heads::Max => "max",
        }
    }
    pub fn parse(s: &str) -> Option<Heads> {
        Heads::ALL.into_iter().find(|m| m.name() == s)
    }
}

/// How heads are fused in rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fusion {
    Mean,
    Max,
    Min,
}

impl Fusion {
    pub const ALL: [Fusion; 3] = [Fusion::Mean, Fusion::Max, Fusion::Min];
    pub fn name(self) -> &'static str {
        match self {
            Fusion::Mean => "mean",
            Fusion::Max => "max",
            Fusion::Min => "min",
        }
    }
    pub fn parse(s: &str) -> Option<Fusion> {
        Fusion::ALL.into_iter().find(|m| m.name() == s)
    }
}

/// Everything that picks one relevancy map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
pub struct Params {
    pub method: Method,
    pub heads: Heads,
    pub fusion: Fusion,
    /// Chefer: use layers K..L-1 only; negative counts from the end (-1: the last layer).
    pub start_layer: i64,
    /// Raw and Grad-CAM: the layer to show; negative counts from the end (default -1).
    pub layer: i64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            method: Method::Chefer,
            heads: Heads::Mean,
            fusion: Fusion::Mean,
            start_layer: 0,
            layer: -1,
        }
    }
}

/// Why the core refused a step.
#[derive(Debug, Clone, PartialEq)]
pub enum RelevancyError {
    /// NaN or Inf in an input tensor.
    NonFinite {
        tensor: String,
        layer: usize,
        head: usize,
        value: f64,
    },
    /// Inputs whose shapes are not [L, H, N, N] or disagree.
    Shape { what: String, detail: String },
    /// A gradient-based method called without a gradient.
    NoGradient { method: Method },
    /// A layer index outside 0..L (or -L..-1).
    Layer { what: String, index: i64, layers: usize },
}

impl std::fmt::Display for RelevancyError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RelevancyError::NonFinite {
                tensor,
                layer,
                head,
                value,
            } => write!(f, "{value} in {tensor} at layer {layer}, head {head}"),
            RelevancyError::Shape { what, detail } => write!(f, "{what}: {detail}"),
            RelevancyError::NoGradient { method } => write!(
                f,
                "method {} needs the gradient of a target, and none was given",
                method.name()
            ),
            RelevancyError::Layer {
                what,
                index,
                layers,
            } => write!(
                f,
                "{what} {index} is out of range for {layers} layers (valid: {}..={}, or -{layers}..=-1)",
                0,
                layers.saturating_sub(1)
            ),
        }
    }
}

impl std::error::Error for RelevancyError {}

/// The attention (or gradient) tensors of an encoder-decoder model for one step.
#[derive(Debug, Clone, Copy)]
pub struct EncDec<'a> {
    /// [Le, H, N, N]
    pub encoder: ArrayView4<'a, f64>,
    /// [Ld, H, Q, Q]
    pub decoder: ArrayView4<'a, f64>,
    /// [Ld, H, Q, N]
    pub cross: ArrayView4<'a, f64>,
}

/// The whole N x N relevancy of a single-stream model.
pub fn self_attn_full(
    attn: ArrayView4<f64>,
    grad: Option<ArrayView4<f64>>,
    p: &Params,
) -> Result<Array2<f64>, RelevancyError> {
    let _ = (attn, grad, p);
    unimplemented!("relevancy core in progress")
}

/// Row `row` of [`self_attn_full`], by vector-matrix products.
pub fn self_attn_row(
    attn: ArrayView4<f64>,
    grad: Option<ArrayView4<f64>>,
    p: &Params,
    row: usize,
) -> Result<Array1<f64>, RelevancyError> {
    let _ = (attn, grad, p, row);
    unimplemented!("relevancy core in progress")
}

/// `R_de` (Q x N) of an encoder-decoder model.
pub fn encdec_full(
    attn: &EncDec,
    grad: Option<&EncDec>,
    p: &Params,
) -> Result<Array2<f64>, RelevancyError> {
    let _ = (attn, grad, p);
    unimplemented!("relevancy core in progress")
}

/// Row `query` of [`encdec_full`].
pub fn encdec_row(
    attn: &EncDec,
    grad: Option<&EncDec>,
    p: &Params,
    query: usize,
) -> Result<Array1<f64>, RelevancyError> {
    let _ = (attn, grad, p, query);
    unimplemented!("relevancy core in progress")
}
