//! What an episode's relevancy explains, written once: the readout (the row explained), the
//! token labels every screen, figure and report shows, the main targets and the target shown
//! by default.

use crate::episode::Episode;

/// The readout: the row of the relevancy map that is explained.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Readout {
    /// Its index: a token for a single-stream model, a decoder query for an encoder-decoder.
    pub index: usize,
    pub label: String,
    /// Whether the readout is one of the tokens of its own row (single-stream models). Then its
    /// own entry of the row is set to 0, and it is left out of the shares.
    #[serde(skip)]
    pub in_row: bool,
}

impl Readout {
    /// The token left out of the shares (the readout, where it is one of the row's tokens).
    pub fn excluded(&self) -> Option<usize> {
        self.in_row.then_some(self.index)
    }
}

/// The readout of an episode with attention (`None` without).
pub fn readout(ep: &Episode) -> Option<Readout> {
    match (&ep.decoder_tokens, &ep.tokens) {
        (Some(d), _) => Some(Readout {
            index: d.readout,
            label: d.label.get(d.readout).cloned().unwrap_or_default(),
            in_row: false,
        }),
        (None, Some(t)) => Some(Readout {
            index: t.readout,
            label: t.label.get(t.readout).cloned().unwrap_or_default(),
            in_row: true,
        }),
        _ => None,
    }
}

/// The readout's index (`None` without attention).
pub fn readout_of(ep: &Episode) -> Option<usize> {
    readout(ep).map(|r| r.index)
}

/// The labels of the tokens (the columns of a readout row), with `[-k]` for tokens of `k`
/// steps back: what every screen, figure and report shows.
pub fn token_labels(ep: &Episode) -> Vec<String> {
    let Some(t) = &ep.tokens else {
        return Vec::new();
    };
    (0..t.len())
        .map(|i| match t.step_offset.get(i).copied().unwrap_or(0) {
            0 => t.label[i].clone(),
            off => format!("{}[{off}]", t.label[i]),
        })
        .collect()
}

/// Makes another token the readout (`--readout`): a token index, or a token's label (`action
/// 3`: one action index of a predicted chunk). A reduced recording serves the rows it holds for
/// that readout (its extra readouts: FORMAT.md `steps/reduced`); the rest is computed from the
/// full tensors where the file keeps them, or said not held. Returns the token's index.
pub fn set_readout(ep: &mut Episode, spec: &str) -> Result<usize, String> {
    if ep.decoder_tokens.is_some() {
        return Err(format!(
            "--readout {spec}: an encoder-decoder episode's readout is a decoder query; only a \
             single-stream episode's readout token can be chosen"
        ));
    }
    let labels = token_labels(ep);
    let Some(t) = ep.tokens.as_mut() else {
        return Err(format!("--readout {spec}: this episode has no tokens"));
    };
    let n = t.len();
    let i = match spec.trim().parse::<usize>() {
        Ok(i) if i < n => i,
        Ok(i) => return Err(format!("--readout {i}: a token index below {n}")),
        Err(_) => {
            let found: Vec<usize> = (0..n).filter(|&i| labels[i] == spec.trim()).collect();
            match found[..] {
                [i] => i,
                [] => {
                    return Err(format!(
                        "--readout {spec}: no token has that label (a token index 0..{}, or a \
                         label such as {:?})",
                        n.saturating_sub(1),
                        labels.last().cloned().unwrap_or_default()
                    ))
                }
                _ => {
                    return Err(format!(
                        "--readout {spec}: {} tokens have that label (give the index: {:?})",
                        found.len(),
                        found
                    ))
                }
            }
        }
    };
    t.readout = i;
    Ok(i)
}

/// The tokens the inspector lets be the readout (`,` and `.`): the file's own readout, then
/// the predicted action chunk's tokens in chunk order (FORMAT.md `tokens/chunk_index`: π0's 50
/// action tokens), the file's readout not twice. One entry (or none): nothing to choose.
pub fn readout_choices(ep: &Episode) -> Vec<usize> {
    if ep.decoder_tokens.is_some() || ep.layout.is_none() {
        return Vec::new();
    }
    let Some(t) = &ep.tokens else {
        return Vec::new();
    };
    let chunk = t.chunk();
    let mut v = Vec::with_capacity(chunk.len() + 1);
    if !chunk.contains(&t.file_readout) {
        v.push(t.file_readout);
    }
    v.extend(chunk);
    v
}

/// The readout in words, for a screen: `action[3] (token 820, chunk action 3 of 50)`,
/// `readout (token 867)`.
pub fn readout_words(ep: &Episode) -> Option<String> {
    let t = ep.tokens.as_ref()?;
    let i = t.readout;
    let label = token_labels(ep).get(i).cloned().unwrap_or_default();
    let chunk = t.chunk();
    let own = if i == t.file_readout {
        ", the file's"
    } else {
        ""
    };
    Some(match chunk.iter().position(|&c| c == i) {
        Some(k) => format!(
            "{label} (token {i}, chunk action {k} of {}{own})",
            chunk.len()
        ),
        None => format!("{label} (token {i}{own})"),
    })
}

/// The labels of the rows of a full relevancy matrix: the decoder queries of an
/// encoder-decoder model, the tokens otherwise.
pub fn query_labels(ep: &Episode) -> Vec<String> {
    match &ep.decoder_tokens {
        Some(d) => d.label.clone(),
        None => token_labels(ep),
    }
}

/// The main targets: the first two (FORMAT.md: the two main maps of a viewer; BAKU's `action`
/// and `action_features`). An episode with attention but no targets has one map under the
/// empty name (methods without a gradient need none); one without attention has none.
pub fn main_targets(ep: &Episode) -> Vec<String> {
    if ep.layout.is_none() {
        return Vec::new();
    }
    let t: Vec<String> = ep.targets.iter().take(2).map(|t| t.name.clone()).collect();
    if t.is_empty() {
        vec![String::new()]
    } else {
        t
    }
}

/// The target a screen or figure shows when none is chosen: the given one, or the first (empty where the
/// episode has none).
pub fn chosen_target(ep: &Episode, chosen: Option<&str>) -> String {
    chosen
        .map(str::to_string)
        .or_else(|| ep.targets.first().map(|t| t.name.clone()))
        .unwrap_or_default()
}

/// The methods an episode's maps can be drawn with: the core's, then the file's precomputed
/// maps (`relevancy/<name>`).
pub fn methods(ep: &Episode) -> Vec<crate::relevancy::Method> {
    use crate::relevancy::Method;
    let mut out = Method::ALL.to_vec();
    if let Some(lt) = &ep.layer_tokens {
        if !lt.gxi.is_empty() {
            out.push(Method::AttCat);
        }
        if lt.value_norm {
            out.push(Method::ValueNorm);
        }
    }
    for m in [Method::AttnLrp, Method::CpLrp, Method::IntGrad] {
        if ep
            .attributions
            .iter()
            .any(|(x, t)| x == m.name() && !t.is_empty())
        {
            out.push(m);
        }
    }
    out.extend(
        ep.precomputed
            .iter()
            .map(|n| Method::Precomputed(crate::episode::intern(n))),
    );
    if ep
        .faithfulness
        .as_ref()
        .is_some_and(|f| f.methods.iter().any(|m| m == super::faith::SHAPLEY))
    {
        out.push(Method::Shapley);
    }
    out
}

/// A method of the episode by name (a core method or a precomputed map).
pub fn method_named(ep: &Episode, name: &str) -> Option<crate::relevancy::Method> {
    methods(ep).into_iter().find(|m| m.name() == name)
}
