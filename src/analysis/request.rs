//! A request, resolved against an episode once: which steps, which target, which map (method,
//! heads, fusion, layers), which attention (layer and head), which image-space map. Every
//! command of the command line and the export build a [`Request`] from what they were given and
//! take the [`Resolved`] it gives, so that a step out of range, an unknown target or a method
//! without its gradient is found by one piece of code and said in one way ([`RequestError`]).
//!
//! The order of the checks: what the episode must hold ([`Need`]), the steps, then (for an
//! episode with attention) the method, the target, the gradient, the attention's layer and
//! head, an image-space map and the frame map. An episode without attention (a LIBERO
//! demonstration) computes no map: its method and target are taken as given, unchecked (a
//! summary of a directory lists demonstrations beside episodes; an export of one writes its
//! frames, series and metadata).

use crate::analysis::views::{resolve_layer, stacks, AttentionChoice, Stack, StackInfo};
use crate::episode::{Episode, SpatialMap};
use crate::relevancy::{Fusion, Heads, Method, Params};

/// The image-space map an animation's frames carry by default.
pub const DEFAULT_FRAME_MAP: &str = "grad_x_act";

/// What the episode must hold for the request to mean anything, and why (the message says).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Need {
    /// Attention, to explain (`relevancy`).
    Explain,
    /// Attention, and the faithfulness evaluation of its maps (`faithfulness`).
    Evaluate,
    /// Attention, whose relevancy shares are compared (`diff`).
    Compare,
}

/// Which steps are asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Steps {
    /// Every step of the episode.
    All,
    /// These steps, each checked.
    Listed(Vec<usize>),
    /// `A:B` as typed (`--steps`), both ends included.
    Range(String),
    /// A screen's cursor: a step of the episode, or 0 of an episode without steps (a screen
    /// of an empty episode is still drawn).
    Cursor(usize),
}

/// Which targets a named target must be one of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TargetRule {
    /// Any target of the episode; by default the first.
    Episode,
    /// A main target (the screen's heatmaps); by default the first.
    Main,
    /// A target the faithfulness evaluation judged; by default none (every evaluated one).
    Evaluated,
}

/// The map asked for, by the method's name (a core method, a precomputed map of the file, or
/// `shapley`) and the core's parameters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MapAsked {
    pub method: String,
    pub heads: Heads,
    pub fusion: Fusion,
    pub start_layer: i64,
    pub layer: i64,
}

impl MapAsked {
    /// The map `params` computes (as the terminal app holds it).
    pub fn of(params: &Params) -> MapAsked {
        MapAsked {
            method: params.method.name().to_string(),
            heads: params.heads,
            fusion: params.fusion,
            start_layer: params.start_layer,
            layer: params.layer,
        }
    }
    fn params(&self, method: Method) -> Params {
        Params {
            method,
            heads: self.heads,
            fusion: self.fusion,
            start_layer: self.start_layer,
            layer: self.layer,
        }
    }
}

impl Default for MapAsked {
    fn default() -> Self {
        MapAsked::of(&Params::DEFAULT)
    }
}

/// A method by its name alone, unchecked: a core method, `shapley`, or else a precomputed map
/// of that name. What a request of many episodes (`summary`) reports as its method.
pub fn method_by_name(name: &str) -> Method {
    Method::parse(name)
        .or((name == Method::Shapley.name()).then_some(Method::Shapley))
        .unwrap_or_else(|| Method::Precomputed(crate::episode::intern(name)))
}

/// What a command asks of one episode, as it was given.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    pub steps: Steps,
    /// The target named; `None`: the rule's default.
    pub target: Option<String>,
    pub target_rule: TargetRule,
    /// The map; `None`: none asked for (the default parameters, unchecked).
    pub map: Option<MapAsked>,
    /// The layer and head of the attention figures, where asked for.
    pub attention: Option<AttentionChoice>,
    /// An image-space map of the target: (camera, method).
    pub spatial: Option<(String, String)>,
    /// The image-space map an animation lays over its frames, as given (`none`, a method).
    pub frame_map: Option<String>,
    /// Whether the map must be computable here: a method of one target needs a target (the
    /// commands that compute the map; a screen draws why a map is empty instead).
    pub gradient: bool,
    /// What the episode must hold.
    pub need: Option<Need>,
}

impl Default for Request {
    fn default() -> Self {
        Request {
            steps: Steps::All,
            target: None,
            target_rule: TargetRule::Episode,
            map: None,
            attention: None,
            spatial: None,
            frame_map: None,
            gradient: false,
            need: None,
        }
    }
}

/// A request checked against an episode: everything in it exists there.
#[derive(Debug, Clone, PartialEq)]
pub struct Resolved {
    /// The steps, in the order asked.
    pub steps: Vec<usize>,
    /// The target: the one named, or the rule's default (`None` where there is none).
    pub target: Option<String>,
    /// The map's parameters, its method resolved against the episode.
    pub params: Params,
    /// The attention figures' layer in each stack (empty unless asked for).
    pub layers: Vec<(StackInfo, usize)>,
    /// The image-space map asked for.
    pub spatial: Option<SpatialMap>,
    /// The frame map: `None` for `none`.
    pub frame_map: Option<String>,
}

impl Resolved {
    /// The target, or `""` where the episode has none (what the analysis functions take).
    pub fn target_or_empty(&self) -> &str {
        self.target.as_deref().unwrap_or_default()
    }
}

/// What is wrong with a request. [`RequestError::is_usage`]: the request itself was wrong
/// (exit 2 on the command line); otherwise the episode lacks what the request needs (exit 1).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    #[error("{address}: step {step} out of range (valid: {valid})")]
    StepOutOfRange {
        address: String,
        step: usize,
        /// `0..=N-1`, or `none`.
        valid: String,
    },
    #[error(
        "--steps {given:?}: expected A:B with A <= B, e.g. 0:9 (both included; valid steps: \
         {valid})"
    )]
    BadRange { given: String, valid: String },
    #[error("{address}: no steps to animate")]
    NoSteps { address: String },
    /// A target, method or image-space map the episode does not have.
    #[error("{address}: unknown {what} {name:?} (valid: {})", list_or_none(valid))]
    Unknown {
        address: String,
        what: &'static str,
        name: String,
        valid: Vec<String>,
    },
    #[error(
        "{address}: target {target:?} was not evaluated (evaluated: {})",
        evaluated.join(", ")
    )]
    NotEvaluated {
        address: String,
        target: String,
        evaluated: Vec<String>,
    },
    #[error(
        "{address}: --target {target}: the screen shows the main targets ({})",
        main.join(", ")
    )]
    NotShown {
        address: String,
        target: String,
        main: Vec<String>,
    },
    #[error(
        "{address}: method {method} needs a target's gradient, and the file has no steps/grad \
         (methods without one: raw, rollout)"
    )]
    NoGradient { address: String, method: String },
    #[error("{address}: the episode has no attention{}", why(*need))]
    NoAttention { address: String, need: Need },
    #[error("{address}: {}", super::faith::NO_GROUP)]
    NoFaithfulness { address: String },
    #[error("{address}: the episode has no attention layers")]
    NoLayers { address: String },
    #[error(
        "{address}: layer {layer} out of range{stack} (valid: 0..={}, or -{layers}..=-1)",
        layers.saturating_sub(1)
    )]
    LayerOutOfRange {
        address: String,
        layer: i64,
        /// ` of the decoder stack` (empty for a single stack).
        stack: String,
        layers: usize,
    },
    #[error(
        "{address}: head {head} out of range (valid: 0..={} or mean)",
        heads.saturating_sub(1)
    )]
    HeadOutOfRange {
        address: String,
        head: usize,
        heads: usize,
    },
    #[error("--head {given:?}: expected a head number or `mean`")]
    BadHead { given: String },
    #[error(
        "--frame-map {given:?}: {address} has no image-space map by that method ({}; or `none`)",
        held_maps(held)
    )]
    NoFrameMap {
        address: String,
        given: String,
        held: Vec<String>,
    },
    #[error(
        "--format mp4 needs an ffmpeg binary on PATH, and there is none (install ffmpeg, e.g. \
         `apt-get install ffmpeg`, or set ATTNSCOPE_FFMPEG to one; --format gif needs nothing)"
    )]
    NoFfmpeg,
}

fn list_or_none(v: &[String]) -> String {
    if v.is_empty() {
        "none".to_string()
    } else {
        v.join(", ")
    }
}

fn held_maps(held: &[String]) -> String {
    if held.is_empty() {
        "it holds no image-space maps".to_string()
    } else {
        format!("it holds {}", held.join(", "))
    }
}

fn why(need: Need) -> &'static str {
    match need {
        Need::Explain => " to explain",
        Need::Evaluate => ", so no map to evaluate",
        Need::Compare => ": its relevancy shares cannot be compared",
    }
}

impl RequestError {
    /// Whether the request was wrong (rather than the episode lacking what it needs).
    pub fn is_usage(&self) -> bool {
        !matches!(
            self,
            RequestError::NoGradient { .. }
                | RequestError::NoAttention { .. }
                | RequestError::NoFaithfulness { .. }
        )
    }
}

/// `0..=N-1`, or `none`: the valid steps, for messages.
pub fn valid_steps(ep: &Episode) -> String {
    if ep.steps == 0 {
        "none".to_string()
    } else {
        format!("0..={}", ep.steps - 1)
    }
}

/// `A:B`, both ends included, `A <= B`.
fn parse_range(s: &str) -> Option<(usize, usize)> {
    let (a, b) = s.split_once(':')?;
    let (a, b) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
    (a <= b).then_some((a, b))
}

/// `--head`: a head number, or `mean` (`None`).
pub fn parse_head(given: &str) -> Result<Option<usize>, RequestError> {
    match given {
        "mean" => Ok(None),
        h => h
            .parse::<usize>()
            .map(Some)
            .map_err(|_| RequestError::BadHead {
                given: h.to_string(),
            }),
    }
}

impl Request {
    /// Checks the request against `ep` and resolves its names and defaults.
    pub fn resolve(&self, ep: &Episode) -> Result<Resolved, RequestError> {
        let address = || ep.address.clone();
        if let Some(need) = self.need {
            if ep.layout.is_none() {
                return Err(RequestError::NoAttention {
                    address: address(),
                    need,
                });
            }
            if need == Need::Evaluate && ep.faithfulness.is_none() {
                return Err(RequestError::NoFaithfulness { address: address() });
            }
        }
        let steps = self.steps(ep)?;
        let map = self.map.clone().unwrap_or_default();
        if ep.layout.is_none() {
            // Nothing to compute: the map and target as given.
            return Ok(Resolved {
                steps,
                target: self
                    .target
                    .clone()
                    .or_else(|| ep.targets.first().map(|t| t.name.clone())),
                params: map.params(method_by_name(&map.method)),
                layers: Vec::new(),
                spatial: None,
                frame_map: self.frame_map(ep)?,
            });
        }
        let method = match &self.map {
            Some(m) => method(ep, &m.method)?,
            None => Params::DEFAULT.method,
        };
        let params = map.params(method);
        let target = self.target(ep)?;
        if self.gradient && method.per_target() && ep.targets.is_empty() {
            return Err(RequestError::NoGradient {
                address: address(),
                method: method.name().to_string(),
            });
        }
        let layers = match &self.attention {
            Some(choice) => attention_layers(ep, choice)?,
            None => Vec::new(),
        };
        let spatial = match &self.spatial {
            Some((camera, method)) => {
                let t = target.as_deref().unwrap_or_default();
                match ep.spatial_map(method, t, camera) {
                    Some(m) => Some(m.clone()),
                    None => {
                        return Err(RequestError::Unknown {
                            address: address(),
                            what: "image-space map (method/target/camera)",
                            name: format!("{method}/{t}/{camera}"),
                            valid: ep
                                .spatial
                                .iter()
                                .map(|m| format!("{}/{}/{}", m.method, m.target, m.camera))
                                .collect(),
                        })
                    }
                }
            }
            None => None,
        };
        Ok(Resolved {
            steps,
            target,
            params,
            layers,
            spatial,
            frame_map: self.frame_map(ep)?,
        })
    }

    fn steps(&self, ep: &Episode) -> Result<Vec<usize>, RequestError> {
        let out_of_range = |step: usize, valid: String| RequestError::StepOutOfRange {
            address: ep.address.clone(),
            step,
            valid,
        };
        let steps = match &self.steps {
            Steps::All => return Ok((0..ep.steps).collect()),
            Steps::Cursor(s) => {
                let n = ep.steps.max(1);
                if *s >= n {
                    return Err(out_of_range(*s, format!("0..={}", n - 1)));
                }
                return Ok(vec![*s]);
            }
            Steps::Listed(v) => v.clone(),
            Steps::Range(r) => {
                let Some((lo, hi)) = parse_range(r) else {
                    return Err(RequestError::BadRange {
                        given: r.clone(),
                        valid: valid_steps(ep),
                    });
                };
                (lo..=hi).collect()
            }
        };
        match steps.iter().find(|&&s| s >= ep.steps) {
            Some(&s) => Err(out_of_range(s, valid_steps(ep))),
            None => Ok(steps),
        }
    }

    fn target(&self, ep: &Episode) -> Result<Option<String>, RequestError> {
        let first = || ep.targets.first().map(|t| t.name.clone());
        let Some(t) = &self.target else {
            return Ok(match self.target_rule {
                TargetRule::Evaluated => None,
                TargetRule::Episode | TargetRule::Main => first(),
            });
        };
        if self.target_rule == TargetRule::Evaluated {
            let evaluated = ep
                .faithfulness
                .as_ref()
                .map(|f| f.targets.clone())
                .unwrap_or_default();
            if !evaluated.contains(t) {
                return Err(RequestError::NotEvaluated {
                    address: ep.address.clone(),
                    target: t.clone(),
                    evaluated,
                });
            }
            return Ok(Some(t.clone()));
        }
        if ep.target(t).is_none() {
            return Err(RequestError::Unknown {
                address: ep.address.clone(),
                what: "target",
                name: t.clone(),
                valid: ep.targets.iter().map(|t| t.name.clone()).collect(),
            });
        }
        if self.target_rule == TargetRule::Main {
            let main = super::main_targets(ep);
            if !main.contains(t) {
                return Err(RequestError::NotShown {
                    address: ep.address.clone(),
                    target: t.clone(),
                    main,
                });
            }
        }
        Ok(Some(t.clone()))
    }

    fn frame_map(&self, ep: &Episode) -> Result<Option<String>, RequestError> {
        let Some(m) = self.frame_map.as_deref() else {
            return Ok(None);
        };
        if m == "none" {
            return Ok(None);
        }
        if m != DEFAULT_FRAME_MAP && !ep.spatial.iter().any(|s| s.method == m) {
            let mut held: Vec<String> = ep.spatial.iter().map(|s| s.method.clone()).collect();
            held.sort_unstable();
            held.dedup();
            return Err(RequestError::NoFrameMap {
                address: ep.address.clone(),
                given: m.to_string(),
                held,
            });
        }
        Ok(Some(m.to_string()))
    }
}

/// A method by name: one of the core's, or a map the episode holds (precomputed, or the
/// Shapley values of its faithfulness evaluation).
pub fn method(ep: &Episode, name: &str) -> Result<Method, RequestError> {
    Method::parse(name)
        .or_else(|| super::method_named(ep, name))
        .ok_or_else(|| RequestError::Unknown {
            address: ep.address.clone(),
            what: "method",
            name: name.to_string(),
            valid: super::methods(ep)
                .into_iter()
                .map(|m| m.name().to_string())
                .collect(),
        })
}

/// The layer of the attention figures in each stack, and the head, checked against the
/// episode.
pub fn attention_layers(
    ep: &Episode,
    choice: &AttentionChoice,
) -> Result<Vec<(StackInfo, usize)>, RequestError> {
    let all = stacks(ep);
    if all.is_empty() {
        return Err(RequestError::NoLayers {
            address: ep.address.clone(),
        });
    }
    let mut out = Vec::new();
    for info in all {
        let stack = match info.stack {
            Stack::SelfAttn => String::new(),
            s => format!(" of the {} stack", s.name()),
        };
        let Some(idx) = resolve_layer(choice.layer, info.layers) else {
            return Err(RequestError::LayerOutOfRange {
                address: ep.address.clone(),
                layer: choice.layer,
                stack,
                layers: info.layers,
            });
        };
        out.push((info, idx));
    }
    let heads = ep.layout.map(|l| l.heads()).unwrap_or(0);
    if let Some(h) = choice.head {
        if h >= heads {
            return Err(RequestError::HeadOutOfRange {
                address: ep.address.clone(),
                head: h,
                heads,
            });
        }
    }
    Ok(out)
}
