//! The pair screen: the open episode (A) and another (B) side by side, aligned by step: each
//! the focused target's heatmap over its share plot, one step axis (the longer episode's) and
//! one share axis for both, so a column and a height mean the same on either side.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;

use super::{heatmap_props, Ctx, Need};
use crate::analysis::views::format::{self, fit};
use crate::episode::Episode;
use crate::tui::layout::Areas;
use crate::tui::state::Panel;
use crate::tui::widgets::util::put;
use crate::tui::widgets::{heatmap, shares};

/// Which episode is paired with the open one.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Pair {
    /// An index into the entries.
    pub with: Option<usize>,
}

impl Pair {
    /// The main targets' timelines of both episodes, with the chosen parameters.
    pub fn needs(&self, a: &Ctx, b: Option<&Ctx>) -> Vec<Need> {
        let params = a.choice.params;
        let mut out = Vec::new();
        for (pair, ctx) in [(false, Some(a)), (true, b)] {
            let Some(ctx) = ctx else { continue };
            out.extend(ctx.main_targets().into_iter().map(|target| Need::Timeline {
                pair,
                target,
                params,
            }));
        }
        out
    }

    /// A (`a`) and B (`b`) side by side.
    pub fn draw(&self, buf: &mut Buffer, areas: &Areas, a: &Ctx, b: &Ctx) {
        let th = a.theme;
        let params = a.choice.params;
        let target = a.focused_target().unwrap_or_default();
        let describe = |ep: &Episode| {
            let ok = format::outcome(ep.succeeded());
            format!(
                "{} · {ok} · {} steps",
                ep.task_name().unwrap_or_else(|| ep.address.clone()),
                ep.steps
            )
        };
        // One x axis for both (the longer episode's steps), one y axis for both plots of
        // shares: a column, a height mean the same step and share on either side.
        let span = a.episode.steps.max(b.episode.steps);
        let range = [a.shares(&target, params), b.shares(&target, params)]
            .into_iter()
            .flatten()
            .map(|s| s.y_range())
            .reduce(|x, y| (x.0.min(y.0), x.1.max(y.1)));
        let axis = range.map(|range| shares::SharedAxis { steps: span, range });
        for (k, (name, ctx)) in [("A", a), ("B", b)].into_iter().enumerate() {
            let Some((_, heat)) = areas.heatmaps.get(k) else {
                continue;
            };
            let ep = ctx.episode;
            let cursor = a.step.min(span.saturating_sub(1));
            let line = Rect::new(heat.x, heat.y.saturating_sub(1), heat.width, 1);
            put(
                buf,
                line,
                line.x,
                line.y,
                &fit(&format!(" {name}: {}", describe(ep)), heat.width as usize),
                if k == 0 { th.bold() } else { th.accent() },
            );
            let title = if ep.steps < span {
                format!(
                    "{name} · {target} (ends at step {}) →",
                    ep.steps.saturating_sub(1)
                )
            } else {
                format!("{name} · {target} →")
            };
            let p = heatmap::HeatmapProps {
                steps: span,
                cursor,
                offset: a.scroll_of(Panel::Heatmap(0)),
                ..heatmap_props(ctx, title, &target, params, k == 0)
            };
            heatmap::draw(buf, *heat, th, &p);
            if let Some(r) = areas.pair_shares.get(k) {
                if r.height >= 3 {
                    shares::draw(
                        buf,
                        *r,
                        th,
                        &shares::SharesProps {
                            target: format!("{name} · {target}"),
                            shares: ctx.shares(&target, params),
                            status: None,
                            cursor,
                            focused: false,
                            axis,
                        },
                    );
                }
            }
        }
    }
}
