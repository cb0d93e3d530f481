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

/// One group of tokens: its name, how many, the first and last token's index, and the
/// first labels (a language group's word pieces).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TokenGroup {
    pub name: String,
    pub count: usize,
    pub first: usize,
    pub last: usize,
    #[serde(skip)]
    labels: Vec<String>,
}

/// The groups of `labels` by `of` (each token's group), in order of first appearance.
fn token_groups(names: Vec<String>, of: &[usize], labels: &[String]) -> Vec<TokenGroup> {
    let mut out: Vec<TokenGroup> = names
        .into_iter()
        .map(|name| TokenGroup {
            name,
            count: 0,
            first: usize::MAX,
            last: 0,
            labels: Vec::new(),
        })
        .collect();
    for (i, &g) in of.iter().enumerate() {
        let grp = &mut out[g];
        grp.count += 1;
        grp.first = grp.first.min(i);
        grp.last = i;
        if grp.labels.len() < 8 {
            grp.labels.push(labels.get(i).cloned().unwrap_or_default());
        }
    }
    out
}

impl TokenGroup {
    /// `base_0_rgb 256 (0-255)`, `state (816)`, `lang 48 (768-815: put the black ...)`.
    fn describe(&self) -> String {
        let span = if self.count == 1 {
            format!("{}", self.first)
        } else {
            format!("{}-{}", self.first, self.last)
        };
        let holes = if self.count != self.last + 1 - self.first {
            ", not contiguous"
        } else {
            ""
        };
        // A group of distinct labels that are not its name with an index (word pieces):
        // its first labels.
        let words = self.count > 1
            && !self.labels.iter().any(|l| l.starts_with(&self.name))
            && !self.labels.iter().all(|l| l == &self.labels[0]);
        let shown = if words {
            let more = if self.count > self.labels.len() {
                " ..."
            } else {
                ""
            };
            let words: Vec<&str> = self.labels.iter().map(|l| l.trim()).collect();
            format!(": {}{more}", words.join(" "))
        } else {
            String::new()
        };
        if self.count == 1 {
            format!("{} ({span}{shown})", self.name)
        } else {
            format!("{} {} ({span}{holes}{shown})", self.name, self.count)
        }
    }
}

/// The tokens line of `info`: the labels where there are few, else the groups.
const TOKENS_LISTED: usize = 16;

/// One episode, as `info` lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeInfo {
    pub path: String,
    pub kind: &'static str,
    pub steps: usize,
    /// The tokens' labels as the file gives them.
    pub tokens: Vec<String>,
    /// The tokens by group, as the inspector groups them (each camera's patches, the language
    /// tokens, the state, the action chunk, ...; [`crate::analysis::token_groups`]).
    pub token_groups: Vec<TokenGroup>,
    /// A reduced recording (FORMAT.md "Reduced steps"): the steps that keep their full tensors
    /// (`steps/kept`; empty: none). `None`: every step keeps them.
    pub kept: Option<Vec<usize>>,
    /// A reduced recording's rows, in words (what readouts, families and indices it holds).
    pub reduced: Option<String>,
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
            token_groups: ep
                .tokens
                .as_ref()
                .map(|t| {
                    let (names, of) = crate::analysis::token_groups(t);
                    token_groups(names, &of, &crate::analysis::token_labels(ep))
                })
                .unwrap_or_default(),
            kept: ep.kept.clone(),
            reduced: ep.reduced.as_ref().map(|r| reduced_words(ep, r)),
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

    /// The steps that keep their full tensors, in words (a reduced recording's line).
    fn kept_line(&self) -> Option<String> {
        let k = self.kept.as_ref()?;
        Some(match k.as_slice() {
            [] => "none: the file holds reduced rows only".into(),
            _ => {
                let shown: Vec<String> = k.iter().take(6).map(|s| s.to_string()).collect();
                let more = if k.len() > 6 { ", ..." } else { "" };
                format!(
                    "steps {}{more} ({} of {})",
                    shown.join(", "),
                    k.len(),
                    self.steps
                )
            }
        })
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
        if self.tokens.len() > TOKENS_LISTED && !self.token_groups.is_empty() {
            let groups: Vec<String> = self.token_groups.iter().map(|g| g.describe()).collect();
            s += &format!(
                "  tokens        {} in {} group{}: {}\n",
                self.tokens.len(),
                self.token_groups.len(),
                if self.token_groups.len() == 1 {
                    ""
                } else {
                    "s"
                },
                groups.join(", ")
            );
        } else if !self.tokens.is_empty() {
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
                s += &format!("  attention     self: {layers} layers x {heads} heads\n");
                if let Some(r) = &self.reduced {
                    s += &format!("  reduced       {r}\n");
                }
                if let Some(k) = self.kept_line() {
                    s += &format!("  full tensors  {k}\n");
                }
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
            match self.success {
                // Still being written: no outcome yet.
                Some(false) if self.completeness == "live" => "not reached so far (being recorded)",
                s => outcome(s),
            },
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
            match e.success {
                Some(false) if e.completeness == "live" => "so far",
                s => outcome(s),
            },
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

/// What a reduced recording's rows hold, in a line: `readout 817: 10 families at every index
/// (chefer_mean, ...); 49 extra readouts (818-866): chefer_mean, ... at their default index;
/// the readout's attention row at every layer and head; received attention`.
fn reduced_words(ep: &Episode, r: &crate::episode::Reduced) -> String {
    let keys_of = |readout: usize| -> Vec<String> {
        let mut v: Vec<String> = Vec::new();
        let families = match r.families(readout) {
            Ok(f) => f,
            Err(e) => return vec![format!("none readable ({e})")],
        };
        for f in families {
            if !v.contains(&f.key) {
                v.push(f.key.clone());
            }
        }
        v
    };
    let main = keys_of(r.readout);
    let label = |i: usize| {
        ep.tokens
            .as_ref()
            .and_then(|t| t.label.get(i).cloned())
            .unwrap_or_default()
    };
    let mut parts = vec![format!(
        "readout {} ({}): {} famil{} at every index ({})",
        label(r.readout),
        r.readout,
        main.len(),
        if main.len() == 1 { "y" } else { "ies" },
        main.join(", ")
    )];
    let extra: Vec<usize> = r
        .readouts
        .iter()
        .copied()
        .filter(|&i| i != r.readout)
        .collect();
    if let (Some(&a), Some(&b)) = (extra.first(), extra.last()) {
        let span = if extra.len() == 1 {
            format!("{} ({a})", label(a))
        } else {
            format!("{} to {} ({a}-{b})", label(a), label(b))
        };
        parts.push(format!(
            "{} extra readout{} {span}: {} at their default index",
            extra.len(),
            if extra.len() == 1 { "" } else { "s" },
            keys_of(a).join(", ")
        ));
    }
    if r.attention {
        parts.push("the readout's attention row at every layer and head".into());
    }
    if r.received {
        parts.push("the attention each token receives".into());
    }
    parts.join("; ")
}
