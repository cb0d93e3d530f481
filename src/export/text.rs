//! The text file of a step: metadata, goal status and the step's numbers.

use crate::episode::Episode;

use super::{readout_rows, step_desc, token_labels, ExportError, ExportOptions};

/// The text file of one step: every meta attr, the goal status at the step and the first
/// success step, the tokens, and the readout row of every target and method (head mean) in
/// full precision (shortest decimals that read back to the same f64).
pub fn step_text(ep: &Episode, opts: &ExportOptions, step: usize) -> Result<String, ExportError> {
    let mut s = String::new();
    let kv = |s: &mut String, k: &str, v: &str| *s += &format!("{k:<22} {v}\n");
    s += &format!(
        "# attnscope export · {} of {}\n",
        step_desc(ep, step),
        ep.steps
    );
    kv(&mut s, "file", &ep.address);
    kv(&mut s, "kind", ep.kind.as_str());
    kv(&mut s, "step", &step.to_string());
    if let Some(t) = ep.t.get(step) {
        kv(&mut s, "env step (t)", &t.to_string());
    }
    s += "\n## meta\n";
    if ep.meta.is_empty() {
        s += "(none)\n";
    }
    for (k, v) in &ep.meta {
        kv(&mut s, k, &v.to_string().replace('\n', " "));
    }
    s += "\n## goal\n";
    let at = ep.success.as_ref().and_then(|v| v.get(step).copied());
    kv(
        &mut s,
        "achieved after step",
        match at {
            Some(true) => "yes",
            Some(false) => "no",
            None => "unknown",
        },
    );
    kv(
        &mut s,
        "first success step",
        &ep.first_success()
            .map(|t| t.to_string())
            .unwrap_or_else(|| match ep.success {
                Some(_) => "never".into(),
                None => "unknown".into(),
            }),
    );
    let Some(tokens) = &ep.tokens else {
        s += "\n## attention\nnone (the episode has no attention)\n";
        return Ok(s);
    };
    let labels = token_labels(ep);
    s += "\n## tokens\n";
    for (i, l) in labels.iter().enumerate() {
        s += &format!(
            "{i:<4} {l:<20} {:<8} {}\n",
            tokens.modality[i].as_str(),
            tokens.camera[i]
        );
    }
    match &ep.decoder_tokens {
        Some(d) => kv(
            &mut s,
            "readout",
            &format!("decoder query {} ({})", d.label[d.readout], d.readout),
        ),
        None => kv(
            &mut s,
            "readout",
            &format!("{} ({})", tokens.label[tokens.readout], tokens.readout),
        ),
    }
    if let Some(n) = ep.n_tokens.as_ref().and_then(|v| v.get(step)) {
        kv(&mut s, "valid tokens", &n.to_string());
    }
    s += &format!(
        "\n## readout rows (heads mean, fusion {}, start layer {}, layer {}; the readout's own \
         entry is 0)\n",
        opts.params.fusion.name(),
        opts.params.start_layer,
        opts.params.layer
    );
    let w = labels.iter().map(|l| l.len()).max().unwrap_or(0).max(22);
    s += &format!("{:<18} {:<13}", "target", "method");
    for l in &labels {
        s += &format!(" {l:>w$}");
    }
    s += "\n";
    for (target, method, row) in readout_rows(ep, opts, step)? {
        let t = if method.needs_grad() {
            target.as_str()
        } else {
            "-"
        };
        s += &format!("{:<18} {:<13}", t, method.name());
        match row {
            Ok(r) => {
                for x in r {
                    s += &format!(" {:>w$}", format!("{x}"));
                }
            }
            Err(e) => s += &format!(" invalid: {e}"),
        }
        s += "\n";
    }
    Ok(s)
}
