//! The relevancy core: pure functions over ndarray views, accumulating in f64.
//!
//! Inputs for one step are as FORMAT.md stores them: `attn[L, H, N, N]` post-softmax
//! probabilities and `grad[L, H, N, N]` = d target / d attn, row = query, layer 0 first.
//! No files, no terminal, no global state.
//!
//! Modules, one per family of rules: [`self_attn`] (Chefer rules 5-6 and head fusion),
//! [`encdec`] (encoder-decoder, co-attention rule 10 with the normalisation of eqs 8-9),
//! [`bimodal`] (two-stream co-attention rules 10-11), [`baselines`] (raw attention, rollout,
//! gradient rollout, attention Grad-CAM, Grad-SAM), [`tokens`] (the rules over the recorder's
//! per-token reductions: AttCAT, value-norm attention). The functions below pick the rule from
//! [`Params`].
//!
//! Which parameters apply: `heads` to chefer only; `fusion` to rollout only; `start_layer` to
//! chefer, rollout and grad-rollout (for encoder-decoder models it selects the decoder layers,
//! the encoder is always used whole); `layer` to raw, gradcam and value-norm (for
//! encoder-decoder models: the decoder layer whose cross-attention is shown). Grad-SAM and
//! AttCAT take every layer.
//!
//! Input checks, all before anything is computed, in this order:
//! 1. Shapes ([`RelevancyError::Shape`]): maps square where they must be, the gradient exactly
//!    the attention's shape, at least one head where there is a layer, `row`/`query` < N (Q).
//! 2. A gradient method without a gradient: [`RelevancyError::NoGradient`]. Methods that do not
//!    use the gradient ignore it entirely (its shape and values).
//! 3. Layer indices ([`RelevancyError::Layer`]): `0..L` or `-L..=-1`; `start_layer = 0` is
//!    valid for any `L`.
//! 4. NaN or Inf anywhere in the attention or the gradient the method uses (unused layers and
//!    rows included): [`RelevancyError::NonFinite`], the first in (tensor, layer, head) order;
//!    tensors `attn`/`grad`, or `attn/encoder`, `grad/cross`, ... for encoder-decoder models.
//!    No result is ever returned from such inputs. (For steps with rows of 32 tokens or more
//!    the single-stream chefer paths test the values as they fuse them, head map by head map,
//!    instead of in a separate pass over the step: one pass over memory instead of two. On a
//!    failure they stop and the error is the same as a check beforehand gives.)
//!
//! Edge cases: `L = 0` (or a start layer past every layer) gives the identity for chefer and
//! rollout, and `R_de = 0` for encoder-decoder chefer; Grad-SAM's mean over no layer is 0; raw, gradcam and the encoder-decoder
//! rollouts need a layer and give [`RelevancyError::Layer`]. `N = 0` gives a 0 x 0 matrix
//! (and no valid row). Finite inputs so large that products overflow give `NonFinite` with
//! tensor `"result (overflow of finite inputs)"`: no NaN or Inf ever leaves the core.

use ndarray::{Array1, Array2, ArrayView4};

pub mod baselines;
pub mod bimodal;
pub mod encdec;
mod kernel;
pub mod reduce;
pub mod self_attn;
pub mod stream;
pub mod tokens;

pub use kernel::Level as SimdLevel;
pub use kernel::Value;

/// How the core may run a computation: never what it computes (every choice gives the same
/// bits). The caller decides; the core keeps no setting of its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Exec {
    /// Threads the row path may use for a big step (2^19 attention values and up); 1 keeps
    /// everything on the calling thread.
    pub threads: usize,
    /// The vector extension the hot loops run with; a level the CPU lacks runs the baseline.
    pub simd: SimdLevel,
}

impl Default for Exec {
    /// One thread, the best vector extension of this CPU.
    fn default() -> Self {
        Exec {
            threads: 1,
            simd: SimdLevel::best(),
        }
    }
}

use kernel::{need_grad, need_heads, one_layer, same_shape, shape_err, start_layer, Stack};

/// How a relevancy map is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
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
    /// Grad-SAM (Barkan et al. 2021): the mean over layers and heads of `A ⊙ max(0, ∇A)`.
    GradSam,
    /// AttCAT (Qiang et al. 2022): per layer, the head- and query-mean of the attention each
    /// token receives times its gradient x input at the block's input, summed over layers.
    /// Needs the recorder's reduction `steps/block_gxi/<target>` ([`tokens::attcat_row`]).
    AttCat,
    /// Norm-based attention (Kobayashi et al. 2020): `‖Σ_h α_h,ij f_h(x_j)‖` of one layer, from
    /// the recorder's reduction `steps/value_norm` ([`tokens::value_norm_row`]).
    ValueNorm,
    /// AttnLRP (Achtibat et al. 2024) of the trunk, per token: read from the file's
    /// `attribution/attnlrp/<target>` (computed by the recorder's replay), never by the core.
    AttnLrp,
    /// CP-LRP (relevance through the values only), per token: `attribution/cp-lrp/<target>`.
    CpLrp,
    /// Integrated Gradients over the tokens' input vectors: `attribution/ig/<target>`.
    IntGrad,
    /// A map computed elsewhere and stored with the episode (FORMAT.md `relevancy/<name>`): read,
    /// never computed by the core. The name is the file's.
    Precomputed(&'static str),
    /// The Shapley values of the tokens for a target, |value| per token, from the file's
    /// faithfulness evaluation (FORMAT.md `/faithfulness`): the ground truth the maps are
    /// ranked against, shown as one more map; read, never computed by the core.
    Shapley,
}

impl serde::Serialize for Method {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl Method {
    /// The methods the core computes from attention and gradients alone.
    pub const ALL: [Method; 6] = [
        Method::Chefer,
        Method::Raw,
        Method::Rollout,
        Method::GradRollout,
        Method::GradCam,
        Method::GradSam,
    ];
    /// The methods that need more than attention and gradients: the recorder's reductions
    /// (AttCAT, value-norm) or maps the recorder's replay stored (AttnLRP, CP-LRP, IG). An
    /// episode offers those its file holds.
    pub const EXTRA: [Method; 5] = [
        Method::AttCat,
        Method::ValueNorm,
        Method::AttnLrp,
        Method::CpLrp,
        Method::IntGrad,
    ];
    pub const fn name(self) -> &'static str {
        match self {
            Method::Chefer => "chefer",
            Method::Raw => "raw",
            Method::Rollout => "rollout",
            Method::GradRollout => "grad-rollout",
            Method::GradCam => "gradcam",
            Method::GradSam => "gradsam",
            Method::AttCat => "attcat",
            Method::ValueNorm => "value-norm",
            Method::AttnLrp => "attnlrp",
            Method::CpLrp => "cp-lrp",
            Method::IntGrad => "ig",
            Method::Precomputed(name) => name,
            Method::Shapley => "shapley",
        }
    }
    /// One of the core's methods by name ([`Method::ALL`]; a precomputed map is named by its
    /// episode).
    pub fn parse(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == s)
    }
    /// Any method with a fixed name: [`Method::ALL`], [`Method::EXTRA`] and `shapley` (whether
    /// an episode has what it needs is the episode's to say).
    pub fn parse_any(s: &str) -> Option<Method> {
        Method::ALL
            .into_iter()
            .chain(Method::EXTRA)
            .chain([Method::Shapley])
            .find(|m| m.name() == s)
    }
    /// Whether the map is read from the file rather than computed.
    pub fn is_precomputed(self) -> bool {
        matches!(
            self,
            Method::Precomputed(_)
                | Method::Shapley
                | Method::AttnLrp
                | Method::CpLrp
                | Method::IntGrad
        )
    }
    /// Whether the method is one of the maps the recorder's replay stores per target and token
    /// (`attribution/<method>/<target>`).
    pub fn is_attribution(self) -> bool {
        matches!(self, Method::AttnLrp | Method::CpLrp | Method::IntGrad)
    }
    /// Whether the core computes the method from the attention and one of the recorder's
    /// reductions ([`tokens`]).
    pub fn needs_reduction(self) -> bool {
        matches!(self, Method::AttCat | Method::ValueNorm)
    }
    /// Whether the map is of one target (the gradient methods, and the Shapley values);
    /// the others give one map whatever the target.
    pub fn per_target(self) -> bool {
        self.needs_grad()
            || self == Method::Shapley
            || self == Method::AttCat
            || self.is_attribution()
    }
    /// Whether the method needs the gradient of a target with respect to the attention.
    pub fn needs_grad(self) -> bool {
        matches!(
            self,
            Method::Chefer | Method::GradRollout | Method::GradCam | Method::GradSam
        )
    }
}

/// How heads are weighted in the Chefer rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Heads {
    Mean,
    #[serde(rename = "gradnorm")]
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

/// The core was asked to compute a map that is read from the file.
fn precomputed(name: &str) -> RelevancyError {
    RelevancyError::Shape {
        what: "method".into(),
        detail: format!("{name} is a precomputed map: it is read from the file, not computed"),
    }
}

/// The core was asked for a method that needs a reduction through the attention-only entry.
fn reduction(m: Method) -> RelevancyError {
    RelevancyError::Shape {
        what: "method".into(),
        detail: format!(
            "{} needs the recorder's reduction ({}), not only the attention: see relevancy::tokens",
            m.name(),
            if m == Method::AttCat {
                "steps/block_gxi/<target>"
            } else {
                "steps/value_norm"
            }
        ),
    }
}

macro_rules! display_by_name {
    ($($t:ty),*) => {$(
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    )*};
}
display_by_name!(Method, Heads, Fusion);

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

impl Params {
    /// The defaults, for the app and the command line alike: Chefer, head mean, rollout's
    /// fusion by mean, every layer from the first, the last layer for raw and Grad-CAM.
    pub const DEFAULT: Params = Params {
        method: Method::Chefer,
        heads: Heads::Mean,
        fusion: Fusion::Mean,
        start_layer: 0,
        layer: -1,
    };
}

impl Default for Params {
    fn default() -> Self {
        Params::DEFAULT
    }
}

/// Why the core refused a step.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RelevancyError {
    /// NaN or Inf in an input tensor.
    #[error("{value} in {tensor} at layer {layer}, head {head}")]
    NonFinite {
        tensor: String,
        layer: usize,
        head: usize,
        value: f64,
    },
    /// Inputs whose shapes are not [L, H, N, N] or disagree.
    #[error("{what}: {detail}")]
    Shape { what: String, detail: String },
    /// A gradient-based method called without a gradient.
    #[error("method {} needs the gradient of a target, and none was given", method.name())]
    NoGradient { method: Method },
    /// A layer index outside 0..L (or -L..-1).
    #[error(
        "{what} {index} is out of range for {layers} layers (valid: 0..={}, or -{layers}..=-1)",
        layers.saturating_sub(1)
    )]
    Layer {
        what: String,
        index: i64,
        layers: usize,
    },
}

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

/// The validated stacks of a single-stream step.
struct Single<'a, T: Value> {
    attn: Stack<'a, T>,
    grad: Option<Stack<'a, T>>,
}

fn single<'a, T: Value>(
    attn: ArrayView4<'a, T>,
    grad: Option<ArrayView4<'a, T>>,
    p: &Params,
) -> Result<Single<'a, T>, RelevancyError> {
    let a = Stack::new(attn);
    if a.nq != a.nk {
        return Err(shape_err(
            "attn",
            format!("expected [L, H, N, N], got {:?}", a.shape()),
        ));
    }
    need_heads("attn", &a)?;
    let g = if p.method.needs_grad() {
        let g = Stack::new(grad.ok_or(RelevancyError::NoGradient { method: p.method })?);
        same_shape("grad", &a, &g)?;
        Some(g)
    } else {
        None
    };
    Ok(Single { attn: a, grad: g })
}

/// The first NaN or Inf of a single-stream step, attention before gradient.
fn check_single<T: Value>(s: &Single<T>) -> Result<(), RelevancyError> {
    s.attn.check_finite("attn")?;
    if let Some(g) = &s.grad {
        g.check_finite("grad")?;
    }
    Ok(())
}

/// Whether the chefer paths check each row as they read it rather than the step up front:
/// one pass over memory instead of two, worth it once rows are long enough to amortise the
/// per-row test, or the step is too big for the cache. Steps of short rows (BAKU: N = 5) are
/// checked up front in one vectorised sweep.
fn checks_as_it_reads<T: Value>(s: &Single<T>) -> bool {
    let a = &s.attn;
    a.nk >= 32 || a.layers * a.heads * a.nq * a.nk > 1 << 16
}

/// A result of a rule that checks its inputs as it reads them (`None`: it met a value that
/// was not finite): the same error a check before computing gives. A product that overflowed
/// from finite inputs also stops the rule; then `again` computes without the check and the
/// final guard refuses the overflow.
fn checked<T: Value>(
    s: &Single<T>,
    r: Option<Vec<f64>>,
    again: impl FnOnce() -> Option<Vec<f64>>,
) -> Result<Vec<f64>, RelevancyError> {
    match r {
        Some(v) => Ok(v),
        None => {
            check_single(s)?;
            // Without the check the rules always return a value.
            again().ok_or_else(|| RelevancyError::NonFinite {
                tensor: "result (overflow of finite inputs)".into(),
                layer: 0,
                head: 0,
                value: f64::NAN,
            })
        }
    }
}

/// What one single-stream computation needs, resolved: the method and its layer.
enum Plan {
    Chefer(usize),
    Rollout(usize),
    GradRollout(usize),
    Raw(usize),
    GradCam(usize),
    GradSam,
}

fn plan<T: Value>(s: &Single<T>, p: &Params) -> Result<Plan, RelevancyError> {
    let l = s.attn.layers;
    Ok(match p.method {
        Method::Chefer => Plan::Chefer(start_layer("start layer", p.start_layer, l)?),
        Method::Rollout => Plan::Rollout(start_layer("start layer", p.start_layer, l)?),
        Method::GradRollout => Plan::GradRollout(start_layer("start layer", p.start_layer, l)?),
        Method::Raw => Plan::Raw(one_layer("layer", p.layer, l)?),
        Method::GradCam => Plan::GradCam(one_layer("layer", p.layer, l)?),
        Method::GradSam => Plan::GradSam,
        Method::AttCat | Method::ValueNorm => return Err(reduction(p.method)),
        Method::Precomputed(_)
        | Method::Shapley
        | Method::AttnLrp
        | Method::CpLrp
        | Method::IntGrad => return Err(precomputed(p.method.name())),
    })
}

/// The whole N x N relevancy of a single-stream model, from `f64` or `f32` inputs (the same
/// bits for the same values: see [`Value`]).
pub fn self_attn_full<T: Value>(
    attn: ArrayView4<T>,
    grad: Option<ArrayView4<T>>,
    p: &Params,
) -> Result<Array2<f64>, RelevancyError> {
    let s = single(attn, grad, p)?;
    let n = s.attn.nq;
    let a = &s.attn;
    let g = s.grad.as_ref();
    let plan = plan(&s, p)?;
    let fused = matches!(plan, Plan::Chefer(_)) && checks_as_it_reads(&s);
    if !fused {
        check_single(&s)?;
    }
    let m = match plan {
        Plan::Chefer(k) => {
            let g = need_grad(p.method, g)?;
            let simd = SimdLevel::best();
            checked(
                &s,
                self_attn::chefer_full_at(simd, a, g, p.heads, k, fused),
                || self_attn::chefer_full_at(simd, a, g, p.heads, k, false),
            )?
        }
        Plan::Rollout(k) => baselines::rollout_full(a, None, baselines::rollout_fuse(p.fusion), k),
        Plan::GradRollout(k) => baselines::rollout_full(a, g, kernel::Fuse::GradMean, k),
        Plan::Raw(l) => baselines::raw_full(a, l),
        Plan::GradCam(l) => baselines::gradcam_full(a, need_grad(p.method, g)?, l),
        Plan::GradSam => baselines::gradsam_full(a, need_grad(p.method, g)?),
    };
    kernel::to_array2(m, n, n)
}

/// Row `row` of [`self_attn_full`], by vector-matrix products, on the calling thread.
pub fn self_attn_row<T: Value>(
    attn: ArrayView4<T>,
    grad: Option<ArrayView4<T>>,
    p: &Params,
    row: usize,
) -> Result<Array1<f64>, RelevancyError> {
    self_attn_row_with(attn, grad, p, row, Exec::default())
}

/// [`self_attn_row`] run as `exec` says (threads for big steps, the vector extension).
pub fn self_attn_row_with<T: Value>(
    attn: ArrayView4<T>,
    grad: Option<ArrayView4<T>>,
    p: &Params,
    row: usize,
    exec: Exec,
) -> Result<Array1<f64>, RelevancyError> {
    let s = single(attn, grad, p)?;
    let n = s.attn.nq;
    if row >= n {
        return Err(shape_err("row", format!("row {row} of {n} tokens")));
    }
    let a = &s.attn;
    let g = s.grad.as_ref();
    let plan = plan(&s, p)?;
    let fused = matches!(plan, Plan::Chefer(_)) && checks_as_it_reads(&s);
    if !fused {
        check_single(&s)?;
    }
    let r = match plan {
        Plan::Chefer(k) => {
            let g = need_grad(p.method, g)?;
            checked(
                &s,
                self_attn::chefer_row(a, g, p.heads, k, fused, row, exec.simd, exec.threads),
                || self_attn::chefer_row(a, g, p.heads, k, false, row, exec.simd, exec.threads),
            )?
        }
        Plan::Rollout(k) => {
            baselines::rollout_row(a, None, baselines::rollout_fuse(p.fusion), k, row)
        }
        Plan::GradRollout(k) => baselines::rollout_row(a, g, kernel::Fuse::GradMean, k, row),
        Plan::Raw(l) => baselines::raw_row(a, l, row),
        Plan::GradCam(l) => baselines::gradcam_row(a, need_grad(p.method, g)?, l, row),
        Plan::GradSam => baselines::gradsam_row(a, need_grad(p.method, g)?, row),
    };
    kernel::to_array1(r)
}

/// The validated stacks of an encoder-decoder step.
struct EdStacks<'a> {
    enc: Stack<'a>,
    dec: Stack<'a>,
    cross: Stack<'a>,
}

fn ed_stacks<'a>(t: &'a EncDec<'_>) -> EdStacks<'a> {
    // Reborrowed views: `EncDec` is invariant in its lifetime, the borrow is all we need.
    EdStacks {
        enc: Stack::new(t.encoder.view()),
        dec: Stack::new(t.decoder.view()),
        cross: Stack::new(t.cross.view()),
    }
}

fn encdec_checked<'a>(
    attn: &'a EncDec<'_>,
    grad: Option<&'a EncDec<'_>>,
    p: &Params,
) -> Result<(EdStacks<'a>, Option<EdStacks<'a>>), RelevancyError> {
    let a = ed_stacks(attn);
    let (e, d, c) = (&a.enc, &a.dec, &a.cross);
    if e.nq != e.nk {
        return Err(shape_err(
            "encoder",
            format!("expected [Le, H, N, N], got {:?}", e.shape()),
        ));
    }
    if d.nq != d.nk {
        return Err(shape_err(
            "decoder",
            format!("expected [Ld, H, Q, Q], got {:?}", d.shape()),
        ));
    }
    if c.layers != d.layers || c.nq != d.nq || c.nk != e.nq {
        return Err(shape_err(
            "cross",
            format!(
                "expected [Ld, H, Q, N] = [{}, H, {}, {}], got {:?}",
                d.layers,
                d.nq,
                e.nq,
                c.shape()
            ),
        ));
    }
    need_heads("encoder", e)?;
    need_heads("decoder", d)?;
    need_heads("cross", c)?;
    let g = if p.method.needs_grad() {
        let g = ed_stacks(grad.ok_or(RelevancyError::NoGradient { method: p.method })?);
        same_shape("grad/encoder", e, &g.enc)?;
        same_shape("grad/decoder", d, &g.dec)?;
        same_shape("grad/cross", c, &g.cross)?;
        Some(g)
    } else {
        None
    };
    Ok((a, g))
}

/// The first NaN or Inf of an encoder-decoder step, every attention before every gradient.
fn check_ed(a: &EdStacks, g: Option<&EdStacks>) -> Result<(), RelevancyError> {
    a.enc.check_finite("attn/encoder")?;
    a.dec.check_finite("attn/decoder")?;
    a.cross.check_finite("attn/cross")?;
    if let Some(g) = g {
        g.enc.check_finite("grad/encoder")?;
        g.dec.check_finite("grad/decoder")?;
        g.cross.check_finite("grad/cross")?;
    }
    Ok(())
}

/// What one encoder-decoder computation needs, resolved.
enum EdPlan<'s, 'a> {
    Chefer(encdec::Ed<'s, 'a>),
    Rollout(baselines::EdRollout<'s, 'a>),
    Raw(usize),
    GradCam(usize),
    GradSam,
}

fn ed_plan<'s, 'a>(
    a: &'s EdStacks<'a>,
    g: Option<&'s EdStacks<'a>>,
    p: &Params,
) -> Result<EdPlan<'s, 'a>, RelevancyError> {
    let ld = a.dec.layers;
    Ok(match p.method {
        Method::Chefer => {
            let g = need_grad(p.method, g)?;
            EdPlan::Chefer(encdec::Ed {
                enc: &a.enc,
                dec: &a.dec,
                cross: &a.cross,
                genc: &g.enc,
                gdec: &g.dec,
                gcross: &g.cross,
                heads: p.heads,
                k0: start_layer("start layer", p.start_layer, ld)?,
            })
        }
        Method::Rollout | Method::GradRollout => {
            let k0 = start_layer("start layer", p.start_layer, ld)?;
            let cl = one_layer("cross layer (the last)", -1, ld)?;
            let (fuse, g) = if p.method == Method::Rollout {
                (baselines::rollout_fuse(p.fusion), None)
            } else {
                (kernel::Fuse::GradMean, Some(need_grad(p.method, g)?))
            };
            EdPlan::Rollout(baselines::EdRollout {
                enc: &a.enc,
                dec: &a.dec,
                cross: &a.cross,
                genc: g.map(|g| &g.enc),
                gdec: g.map(|g| &g.dec),
                gcross: g.map(|g| &g.cross),
                fuse,
                k0,
                cl,
            })
        }
        Method::Raw => EdPlan::Raw(one_layer("layer", p.layer, ld)?),
        Method::GradCam => EdPlan::GradCam(one_layer("layer", p.layer, ld)?),
        Method::GradSam => EdPlan::GradSam,
        Method::AttCat | Method::ValueNorm => return Err(reduction(p.method)),
        Method::Precomputed(_)
        | Method::Shapley
        | Method::AttnLrp
        | Method::CpLrp
        | Method::IntGrad => return Err(precomputed(p.method.name())),
    })
}

/// `R_de` (Q x N) of an encoder-decoder model.
pub fn encdec_full(
    attn: &EncDec,
    grad: Option<&EncDec>,
    p: &Params,
) -> Result<Array2<f64>, RelevancyError> {
    let (a, g) = encdec_checked(attn, grad, p)?;
    let (q, n) = (a.cross.nq, a.cross.nk);
    let plan = ed_plan(&a, g.as_ref(), p)?;
    check_ed(&a, g.as_ref())?;
    let m = match plan {
        EdPlan::Chefer(ed) => ed.full(),
        EdPlan::Rollout(r) => r.full(),
        EdPlan::Raw(l) => baselines::raw_full(&a.cross, l),
        EdPlan::GradCam(l) => {
            baselines::gradcam_full(&a.cross, &need_grad(p.method, g.as_ref())?.cross, l)
        }
        EdPlan::GradSam => {
            baselines::gradsam_full(&a.cross, &need_grad(p.method, g.as_ref())?.cross)
        }
    };
    kernel::to_array2(m, q, n)
}

/// Row `query` of [`encdec_full`].
pub fn encdec_row(
    attn: &EncDec,
    grad: Option<&EncDec>,
    p: &Params,
    query: usize,
) -> Result<Array1<f64>, RelevancyError> {
    let (a, g) = encdec_checked(attn, grad, p)?;
    let q = a.cross.nq;
    if query >= q {
        return Err(shape_err(
            "query",
            format!("query {query} of {q} decoder queries"),
        ));
    }
    let plan = ed_plan(&a, g.as_ref(), p)?;
    check_ed(&a, g.as_ref())?;
    let r = match plan {
        EdPlan::Chefer(ed) => ed.row(query),
        EdPlan::Rollout(r) => r.row(query),
        EdPlan::Raw(l) => baselines::raw_row(&a.cross, l, query),
        EdPlan::GradCam(l) => {
            baselines::gradcam_row(&a.cross, &need_grad(p.method, g.as_ref())?.cross, l, query)
        }
        EdPlan::GradSam => {
            baselines::gradsam_row(&a.cross, &need_grad(p.method, g.as_ref())?.cross, query)
        }
    };
    kernel::to_array1(r)
}
