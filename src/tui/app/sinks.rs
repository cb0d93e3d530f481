//! `x`: the attention sinks left out of the heatmaps and share plots, renormalised (the sink
//! report of `analysis::sinks`, computed once per episode when first asked for), the mass left
//! out in each heatmap's and share plot's title.

use super::*;
use crate::analysis::sinks::{drop_tokens, sink_report, DEFAULT_SHARE};
use crate::tui::state::{SinksOut, TimelineKey};

/// The steps a sink report of the app reads: every step where the file has its reduced
/// `received` (small), else at most this many steps' full tensors, spread over the episode.
const FULL_STEPS: usize = 4;

impl SinksOut {
    /// The sink report of an episode (no heatmaps yet).
    pub fn of(ep: &Episode) -> SinksOut {
        let held: Vec<usize> = if ep.reduced.as_ref().is_some_and(|r| r.received) {
            (0..ep.steps).collect()
        } else {
            let full: Vec<usize> = (0..ep.steps).filter(|&s| ep.has_full(s)).collect();
            let k = full.len().div_ceil(FULL_STEPS).max(1);
            full.into_iter().step_by(k).collect()
        };
        let tokens = if ep.layout.is_none() {
            Err("this episode has no attention: no sinks to leave out".to_string())
        } else {
            sink_report(ep, &held, DEFAULT_SHARE)
                .map(|r| r.indices())
                .map_err(|e| e.to_string())
        };
        let all = analysis::token_labels(ep);
        let labels = match &tokens {
            Ok(t) => t.iter().filter_map(|&i| all.get(i).cloned()).collect(),
            Err(_) => Vec::new(),
        };
        SinksOut {
            tokens,
            labels,
            heatmaps: HashMap::new(),
            shares: HashMap::new(),
        }
    }

    /// The sinks, where there are some.
    pub fn some(&self) -> Option<&[usize]> {
        self.tokens.as_deref().ok().filter(|t| !t.is_empty())
    }

    /// The heatmaps and shares of a timeline with the sinks left out.
    pub fn derive(
        &mut self,
        ep: &Episode,
        key: &TimelineKey,
        timeline: &Timeline,
        film: Option<Vec<f64>>,
    ) {
        let Some(tokens) = self.some().map(<[usize]>::to_vec) else {
            return;
        };
        let mut shown = timeline.clone();
        let mass = drop_tokens(&mut shown.rows, &tokens);
        let valid: Vec<f64> = (0..shown.steps())
            .filter(|&t| timeline.is_valid(t))
            .map(|t| mass[t])
            .collect();
        let mean = valid.iter().sum::<f64>() / valid.len().max(1) as f64;
        let max = valid.iter().copied().fold(0.0, f64::max);
        let words = format!(
            "sinks out ({}): {:.1}% of the row (mean, max {:.1}%)",
            self.labels.join(", "),
            100.0 * mean,
            100.0 * max
        );
        let short = format!("sinks out: {:.1}% of the row (x)", 100.0 * mean);
        for norm in Normalisation::ALL {
            for rows in [Rows::Tokens, Rows::Groups] {
                let mut h = Heatmap::new(ep, &shown, norm, rows);
                h.title = format!("{} · {words}", h.title);
                h.note = Some(words.clone());
                self.heatmaps.insert((key.clone(), norm, rows), h);
            }
        }
        if let Some(mut lines) = ShareLines::new(ep, &shown) {
            lines.title = format!("{} · {words}", lines.title);
            lines.note = Some(short);
            self.shares.insert(key.clone(), lines.with_film(film));
        }
    }
}

impl App {
    /// `x`: leave the sinks out, or put them back.
    pub(super) fn toggle_sinks(&mut self) {
        let Some(ep) = self.episode().cloned() else {
            return;
        };
        if self.choice.sinks_out {
            self.choice.sinks_out = false;
            self.say("attention sinks shown again");
            return;
        }
        self.ensure_sinks(&ep);
        let cache = self.caches.entry(ep.address.clone()).or_default();
        let Some(s) = &cache.sinks else {
            return;
        };
        let msg = match &s.tokens {
            Err(e) => format!("no sink report: {e}"),
            Ok(t) if t.is_empty() => format!(
                "no attention sinks: no token receives >= {DEFAULT_SHARE} of the attention at \
                 most layers"
            ),
            Ok(_) => {
                self.choice.sinks_out = true;
                format!(
                    "attention sinks left out, rows renormalised: {} (x: show them)",
                    s.labels.join(", ")
                )
            }
        };
        self.say(msg);
    }

    /// The episode's sink report, and the sinks-out heatmaps of every ready timeline.
    pub(super) fn ensure_sinks(&mut self, ep: &Episode) {
        let cache = self.caches.entry(ep.address.clone()).or_default();
        if cache.sinks.is_some() {
            return;
        }
        let mut s = SinksOut::of(ep);
        for (key, state) in &cache.timelines {
            if let TimelineState::Ready(t) = state {
                let film = cache
                    .faith
                    .as_ref()
                    .and_then(|f| f.film(&key.0))
                    .map(<[f64]>::to_vec);
                s.derive(ep, key, t, film);
            }
        }
        cache.sinks = Some(s);
    }
}
