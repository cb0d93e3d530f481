//! `attnscope info`: what each episode holds.

use serde::Serialize;

use super::ordered_map;
use crate::analysis::views::format::{completeness, completeness_line, fold, outcome};
use crate::episode::{Episode, Incomplete, Layout, MetaValue};

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraInfo {
    pub name: String,
    pub height: usize,
    pub width: usize,
    pub channels: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeriesWidth {
    pub name: String,
    pub width: usize,
    /// Rows per step: 1, or the chunk length `K` of `action_chunk` [T, K, width].
    pub rows: usize,
}

/// What a file's faithfulness evaluation covers (`attnscope faithfulness` has its numbers).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaithInfo {
    pub policy: String,
    pub steps_evaluated: usize,
    pub methods: Vec<String>,
    /// The removal strategies and measures, the default first.
    pub strategies: Vec<String>,
    pub measures: Vec<String>,
    /// Per target, the method keys by decreasing mean gap (the default strategy and measure).
    pub ranking: Vec<(String, Vec<String>)>,
}

/// An image-space map the file holds (`steps/spatial/<method>/<target>/<camera>`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SpatialInfo {
    pub method: String,
    pub target: String,
    pub camera: String,
    pub height: usize,
    pub width: usize,
}

/// A target the recorder found degenerate, and what it said.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TargetWarning {
    pub target: String,
    pub warning: String,
}

/// The attention an episode carries.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum AttentionInfo {
    #[serde(rename = "self")]
    SelfAttn { layers: usize, heads: usize },
    EncoderDecoder {
        encoder_layers: usize,
        decoder_layers: usize,
        heads: usize,
        queries: usize,
    },
}

/// A recording that did not finish (FORMAT.md, "Recordings that stopped").
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IncompleteInfo {
    /// The line `info` prints (`no, stopped after step 127: ...`).
    pub line: String,
    /// Why its steps stop, in words.
    pub reason: String,
    /// A writer is still adding steps.
    pub live: bool,
    /// The last step it holds whole.
    pub last_whole_step: usize,
    #[serde(flatten)]
    pub detail: Incomplete,
}

impl IncompleteInfo {
    pub fn new(ep: &Episode) -> Option<IncompleteInfo> {
        let inc = ep.incomplete.as_ref()?;
        Some(IncompleteInfo {
            line: completeness_line(ep).unwrap_or_default(),
            reason: inc.reason(),
            live: inc.is_live(),
            last_whole_step: ep.steps.saturating_sub(1),
            detail: inc.clone(),
        })
    }
}

/// One episode, as `info` lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeInfo {
    pub path: String,
    pub kind: &'static str,
    pub steps: usize,
    /// The tokens' labels as the file gives them.
    pub tokens: Vec<String>,
    /// Layers (encoder + decoder for an encoder-decoder model) and heads.
    pub layers: Option<usize>,
    pub heads: Option<usize>,
    pub attention: Option<AttentionInfo>,
    pub readout: Option<usize>,
    pub targets: Vec<String>,
    /// The recorder's warnings on its targets (constant over the episode, gradients far below
    /// another target's).
    pub warnings: Vec<TargetWarning>,
    pub cameras: Vec<CameraInfo>,
    pub series: Vec<SeriesWidth>,
    pub precomputed: Vec<String>,
    /// Image-space maps inside the camera tokens.
    pub spatial: Vec<SpatialInfo>,
    /// Targets with a FiLM attribution (`steps/film`).
    pub film: Vec<String>,
    /// The faithfulness evaluation: per target, the method keys by decreasing mean gap.
    pub faithfulness: Option<FaithInfo>,
    pub success: Option<bool>,
    pub first_success_step: Option<usize>,
    /// Whether the recording finished; what is known of one that did not.
    pub complete: bool,
    /// `yes`, `no`, `live` or `-` (not a recording).
    pub completeness: &'static str,
    pub incomplete: Option<IncompleteInfo>,
    pub task_name: Option<String>,
    pub language_instruction: Option<String>,
    #[serde(serialize_with = "ordered_map")]
    pub meta: Vec<(String, MetaValue)>,
    pub file_size: u64,
}

/// An entry of the listing: an episode, or a file that did not open.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum InfoEntry {
    Episode(Box<EpisodeInfo>),
    Error { path: String, error: String },
}

impl EpisodeInfo {
    pub fn new(ep: &Episode) -> EpisodeInfo {
        EpisodeInfo {
            path: ep.address.clone(),
            kind: ep.kind.as_str(),
            steps: ep.steps,
            tokens: ep
                .tokens
                .as_ref()
                .map(|t| t.label.clone())
                .unwrap_or_default(),
            layers: ep.layout.map(|l| l.layers()),
            heads: ep.layout.map(|l| l.heads()),
            attention: ep.layout.map(|l| match l {
                Layout::SelfAttn { layers, heads, .. } => AttentionInfo::SelfAttn { layers, heads },
                Layout::EncDec {
                    enc_layers,
                    dec_layers,
                    heads,
                    q,
                    ..
                } => AttentionInfo::EncoderDecoder {
                    encoder_layers: enc_layers,
                    decoder_layers: dec_layers,
                    heads,
                    queries: q,
                },
            }),
            readout: crate::analysis::readout_of(ep),
            targets: ep.targets.iter().map(|t| t.name.clone()).collect(),
            warnings: ep
                .targets
                .iter()
                .filter_map(|t| {
                    t.warning.as_ref().map(|w| TargetWarning {
                        target: t.name.clone(),
                        warning: w.clone(),
                    })
                })
                .collect(),
            cameras: ep
                .cameras
                .iter()
                .map(|c| CameraInfo {
                    name: c.name.clone(),
                    height: c.height,
                    width: c.width,
                    channels: c.channels,
                })
                .collect(),
            series: ep
                .series
                .iter()
                .map(|s| SeriesWidth {
                    name: s.name.clone(),
                    width: s.width,
                    rows: s.rows,
                })
                .collect(),
            precomputed: ep.precomputed.clone(),
            spatial: ep
                .spatial
                .iter()
                .map(|m| SpatialInfo {
                    method: m.method.clone(),
                    target: m.target.clone(),
                    camera: m.camera.clone(),
                    height: m.height,
                    width: m.width,
                })
                .collect(),
            film: ep.film.clone(),
            faithfulness: ep.faithfulness.as_ref().map(|f| FaithInfo {
                policy: f.policy.clone(),
                steps_evaluated: f.steps_evaluated,
                methods: f.methods.clone(),
                strategies: f.strategies.clone(),
                measures: f.measures.clone(),
                ranking: f
                    .targets
                    .iter()
                    .map(|t| (t.clone(), f.ranking(t).to_vec()))
                    .collect(),
            }),
            success: ep.succeeded(),
            first_success_step: ep.first_success(),
            complete: ep.is_complete(),
            completeness: completeness(ep),
            incomplete: IncompleteInfo::new(ep),
            task_name: ep.task_name(),
            language_instruction: ep.language_instruction(),
            meta: ep.meta.clone(),
            file_size: ep.file_size,
        }
    }

    /// The block `info FILE` prints for one episode.
    pub fn block(&self) -> String {
        let mut s = String::new();
        let or_dash = |v: &Option<String>| v.clone().unwrap_or_else(|| "-".into());
        let list = |v: Vec<String>| {
            if v.is_empty() {
                "-".to_string()
            } else {
                v.join(", ")
            }
        };
        s += &format!("{}\n", self.path);
        s += &format!("  kind          {}\n", self.kind);
        s += &format!("  task          {}\n", or_dash(&self.task_name));
        s += &format!("  instruction   {}\n", or_dash(&self.language_instruction));
        s += &format!("  steps         {}\n", self.steps);
        match &self.incomplete {
            Some(inc) => s += &format!("  complete      {}\n", inc.line),
            None if self.kind == "episode" => s += "  complete      yes\n",
            None => {}
        }
        if !self.tokens.is_empty() {
            s += &format!(
                "  tokens        {} ({})\n",
                self.tokens.len(),
                self.tokens.join(", ")
            );
        }
        match (self.readout, &self.attention) {
            (Some(r), Some(AttentionInfo::EncoderDecoder { .. })) => {
                s += &format!("  readout       decoder query {r}\n")
            }
            (Some(r), _) => {
                if let Some(l) = self.tokens.get(r) {
                    s += &format!("  readout       {l} ({r})\n");
                }
            }
            (None, _) => {}
        }
        match &self.attention {
            Some(AttentionInfo::SelfAttn { layers, heads }) => {
                s += &format!("  attention     self: {layers} layers x {heads} heads\n")
            }
            Some(AttentionInfo::EncoderDecoder {
                encoder_layers,
                decoder_layers,
                heads,
                queries,
            }) => {
                s += &format!(
                    "  attention     encoder-decoder: {encoder_layers} + {decoder_layers} layers \
                     x {heads} heads, {queries} queries\n"
                )
            }
            None => s += "  attention     none\n",
        }
        s += &format!("  targets       {}\n", list(self.targets.clone()));
        for w in &self.warnings {
            s += &format!("  warning       {}: {}\n", w.target, w.warning);
        }
        let cams = self
            .cameras
            .iter()
            .map(|c| {
                format!(
                    "{} {}x{}{}",
                    c.name,
                    c.width,
                    c.height,
                    if c.channels == 1 { " grey" } else { "" }
                )
            })
            .collect();
        s += &format!("  cameras       {}\n", list(cams));
        let series: Vec<String> = self
            .series
            .iter()
            .map(|x| match x.rows {
                1 => format!("{}[{}]", x.name, x.width),
                k => format!("{}[{k}x{}]", x.name, x.width),
            })
            .collect();
        s += &format!("  series        {}\n", series.join(", "));
        if !self.precomputed.is_empty() {
            s += &format!("  precomputed   {}\n", self.precomputed.join(", "));
        }
        if !self.spatial.is_empty() {
            let maps: Vec<String> = self
                .spatial
                .iter()
                .map(|m| {
                    format!(
                        "{}/{}/{} {}x{}",
                        m.method, m.target, m.camera, m.width, m.height
                    )
                })
                .collect();
            s += &format!("  spatial maps  {}\n", maps.join(", "));
        }
        if !self.film.is_empty() {
            s += &format!("  FiLM          {} (lang via FiLM)\n", self.film.join(", "));
        }
        if let Some(f) = &self.faithfulness {
            let best: Vec<String> = f
                .ranking
                .iter()
                .map(|(t, r)| format!("{t}: {}", r.first().map(String::as_str).unwrap_or("-")))
                .collect();
            s += &format!(
                "  faithfulness  {} steps, {} methods, strategies {}; most faithful {} (by {}, \
                 {}; attnscope faithfulness)\n",
                f.steps_evaluated,
                f.methods.len(),
                f.strategies.join(", "),
                best.join(", "),
                f.measures.first().map_or("-", String::as_str),
                f.strategies.first().map_or("-", String::as_str),
            );
        }
        s += &format!(
            "  success       {}{}\n",
            outcome(self.success),
            self.first_success_step
                .map(|t| format!(" (first at step {t})"))
                .unwrap_or_default()
        );
        let known = [
            "task_name",
            "language_instruction",
            "env_name",
            "suite",
            "agent",
            "task_id",
            "episode_index",
            "seed",
            "checkpoint",
            "recorder",
        ];
        for (k, v) in &self.meta {
            if known.contains(&k.as_str())
                && !matches!(k.as_str(), "task_name" | "language_instruction")
            {
                s += &format!("  {k:<13} {}\n", fold(&v.to_string()));
            }
        }
        // (`complete`, `stopped`, `last_step`: said on the `complete` line)
        let status = ["complete", "stopped", "last_step"];
        for (k, v) in &self.meta {
            if !known.contains(&k.as_str()) && !status.contains(&k.as_str()) {
                s += &format!("  {k:<13} {}\n", fold(&v.to_string()));
            }
        }
        s += &format!("  file size     {}\n", human_size(self.file_size));
        s
    }
}

/// `5.6 MiB`.
pub fn human_size(bytes: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", units[u])
    }
}

/// The listing of many episodes: a line each, then the totals. `files` is the number of files
/// that opened, `bytes` their size, `unreadable` the number that did not.
pub fn listing(eps: &[EpisodeInfo], files: usize, bytes: u64, unreadable: usize) -> String {
    let pw = eps
        .iter()
        .map(|e| e.path.chars().count())
        .max()
        .unwrap_or(4)
        .max(4);
    let mut s = format!(
        "{:<pw$} {:<12} {:>6} {:>6} {:<8} {:<8} {}\n",
        "path", "kind", "steps", "tokens", "success", "complete", "task"
    );
    for e in eps {
        s += &format!(
            "{:<pw$} {:<12} {:>6} {:>6} {:<8} {:<8} {}\n",
            e.path,
            e.kind,
            e.steps,
            e.tokens.len(),
            outcome(e.success),
            e.completeness,
            e.task_name.clone().unwrap_or_default()
        );
    }
    let stopped: Vec<&EpisodeInfo> = eps.iter().filter(|e| e.incomplete.is_some()).collect();
    for e in &stopped {
        if let Some(inc) = &e.incomplete {
            s += &format!("{}: complete {}\n", e.path, inc.line);
        }
    }
    let ok = eps.iter().filter(|e| e.success == Some(true)).count();
    let steps: usize = eps.iter().map(|e| e.steps).sum();
    s += &format!(
        "total: {} episodes in {} files ({}), {} steps, {} succeeded, {}{} unreadable\n",
        eps.len(),
        files,
        human_size(bytes),
        steps,
        ok,
        if stopped.is_empty() {
            String::new()
        } else {
            format!("{} incomplete, ", stopped.len())
        },
        unreadable
    );
    s
}
