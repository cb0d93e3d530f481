//! The plain attention of one layer and head: per stack (a single-stream model's self-attention;
//! an encoder-decoder's encoder, decoder and cross-attention), each labelled with its own
//! queries (rows) and keys (columns).

use ndarray::Array2;

use crate::analysis::{layer_attention, query_labels, token_labels, AnalysisError};
use crate::episode::{Episode, Layout, StepTensors};

/// An attention stack of the episode (FORMAT.md `steps/attn/<stack>`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stack {
    /// `attn/self`: tokens x tokens.
    #[serde(rename = "self")]
    SelfAttn,
    /// `attn/encoder`: tokens x tokens.
    Encoder,
    /// `attn/decoder`: queries x queries.
    Decoder,
    /// `attn/cross`: queries x tokens.
    Cross,
}

impl Stack {
    pub fn name(self) -> &'static str {
        match self {
            Stack::SelfAttn => "self",
            Stack::Encoder => "encoder",
            Stack::Decoder => "decoder",
            Stack::Cross => "cross",
        }
    }
    pub fn parse(s: &str) -> Option<Stack> {
        [
            Stack::SelfAttn,
            Stack::Encoder,
            Stack::Decoder,
            Stack::Cross,
        ]
        .into_iter()
        .find(|k| k.name() == s)
    }
}

/// A stack of an episode: its size and the labels of its rows and columns.
#[derive(Debug, Clone, PartialEq)]
pub struct StackInfo {
    pub stack: Stack,
    pub layers: usize,
    pub heads: usize,
    /// The queries (rows).
    pub rows: Vec<String>,
    /// The keys (columns).
    pub cols: Vec<String>,
}

/// The stacks of an episode, in the order the views cycle through them.
pub fn stacks(ep: &Episode) -> Vec<StackInfo> {
    let tokens = token_labels(ep);
    let queries = query_labels(ep);
    match ep.layout {
        None => Vec::new(),
        Some(Layout::SelfAttn { layers, heads, .. }) => vec![StackInfo {
            stack: Stack::SelfAttn,
            layers,
            heads,
            rows: tokens.clone(),
            cols: tokens,
        }],
        Some(Layout::EncDec {
            enc_layers,
            dec_layers,
            heads,
            ..
        }) => vec![
            StackInfo {
                stack: Stack::Encoder,
                layers: enc_layers,
                heads,
                rows: tokens.clone(),
                cols: tokens.clone(),
            },
            StackInfo {
                stack: Stack::Decoder,
                layers: dec_layers,
                heads,
                rows: queries.clone(),
                cols: queries.clone(),
            },
            StackInfo {
                stack: Stack::Cross,
                layers: dec_layers,
                heads,
                rows: queries,
                cols: tokens,
            },
        ],
    }
}

/// Which attention the attention screen and figure show: the one default for the app and the
/// command line is the last layer of the first stack, head mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AttentionChoice {
    /// Negative counts from the end: -1 is the last layer.
    pub layer: i64,
    /// `None`: the mean over heads.
    pub head: Option<usize>,
}

impl AttentionChoice {
    pub const DEFAULT: AttentionChoice = AttentionChoice {
        layer: -1,
        head: None,
    };
}

impl Default for AttentionChoice {
    fn default() -> Self {
        AttentionChoice::DEFAULT
    }
}

/// A layer index that may count from the end, checked against `layers`.
pub fn resolve_layer(layer: i64, layers: usize) -> Option<usize> {
    let idx = if layer < 0 {
        layers as i64 + layer
    } else {
        layer
    };
    (0..layers as i64).contains(&idx).then_some(idx as usize)
}

/// One layer and head of one stack at one step.
#[derive(Debug, Clone, PartialEq)]
pub struct AttentionMatrix {
    pub stack: Stack,
    pub layer: usize,
    pub head: Option<usize>,
    pub step: usize,
    /// The queries (rows) and keys (columns), cut to the matrix (padding never reaches here).
    pub rows: Vec<String>,
    pub cols: Vec<String>,
    /// Probabilities, untouched.
    pub values: Array2<f64>,
    /// The largest finite probability (the colour scale's top; 1 where all are 0).
    pub max: f64,
}

impl AttentionMatrix {
    /// `attention · layer 3 · head mean` (a single-stream model), `cross attention · layer 0 ·
    /// head 2` (a stack of an encoder-decoder).
    pub fn describe(&self) -> String {
        Self::describe_choice(self.stack, self.layer, self.head)
    }
    /// [`AttentionMatrix::describe`] of a matrix not (or not yet) read.
    pub fn describe_choice(stack: Stack, layer: usize, head: Option<usize>) -> String {
        let head = head
            .map(|h| format!("head {h}"))
            .unwrap_or_else(|| "head mean".into());
        let stack = match stack {
            Stack::SelfAttn => String::new(),
            s => format!("{} ", s.name()),
        };
        format!("{stack}attention · layer {layer} · {head}")
    }
    /// Values over their maximum, in [0, 1].
    pub fn scaled(&self) -> Array2<f64> {
        let m = self.max;
        self.values.mapv(|x| x / m)
    }
}

/// The attention of `layer` (resolved) and `head` of `stack` at the step of `tensors`.
pub fn attention_matrix(
    info: &StackInfo,
    tensors: &StepTensors,
    layer: usize,
    head: Option<usize>,
) -> Result<AttentionMatrix, AnalysisError> {
    let values = layer_attention(tensors, info.stack, layer, head)?;
    let max = values
        .iter()
        .filter(|x| x.is_finite())
        .fold(0.0f64, |a, &b| a.max(b));
    let mut rows = info.rows.clone();
    rows.truncate(values.nrows());
    let mut cols = info.cols.clone();
    cols.truncate(values.ncols());
    Ok(AttentionMatrix {
        stack: info.stack,
        layer,
        head,
        step: tensors.step,
        rows,
        cols,
        values,
        max: if max > 0.0 { max } else { 1.0 },
    })
}
