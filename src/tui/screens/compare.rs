//! The comparison screen: one target's heatmap under every method, side by side (ranked by
//! the file's faithfulness evaluation where it has one), and under them, or alone (F), the
//! faithfulness panel of the step: each method's deletion curve and its ranking.

use ratatui::buffer::Buffer;

use super::{heatmap_props, Ctx, Effect, Need};
use crate::analysis::views::format;
use crate::analysis::{self, faith};
use crate::relevancy::{Method, Params};
use crate::tui::action::Action;
use crate::tui::keymap::Section;
use crate::tui::layout::Areas;
use crate::tui::state::{Panel, Screen};
use crate::tui::widgets::{faith as faith_widget, heatmap};

/// The key sections that work on the comparison (and the pair) screen, in lookup order.
pub const SECTIONS: &[Section] = &[Section::Steps, Section::Relevancy, Section::Global];

/// The comparison's state.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Compare {
    /// The target compared (an index into the main targets, round).
    pub target: usize,
    /// The faithfulness panel alone, without the heatmaps.
    pub faith_alone: bool,
}

impl Compare {
    /// A newly opened episode starts at its first target.
    pub fn opened(&mut self) {
        self.target = 0;
    }

    /// The target compared.
    pub fn target_name(&self, ctx: &Ctx) -> Option<String> {
        let t = ctx.main_targets();
        (!t.is_empty()).then(|| t[self.target % t.len()].clone())
    }

    /// Whether the target has a faithfulness evaluation in the file.
    pub fn faith_available(&self, ctx: &Ctx) -> bool {
        match (&ctx.episode.faithfulness, self.target_name(ctx)) {
            (Some(f), Some(t)) => f.targets.contains(&t),
            _ => false,
        }
    }

    /// The methods in the order the panels show them: by the file's faithfulness ranking for
    /// the target where it has one (the ranked methods first, then the others, the Shapley
    /// values last), else the episode's order.
    pub fn methods(&self, ctx: &Ctx) -> Vec<Method> {
        let ep = ctx.episode;
        let mut ms = analysis::methods(ep);
        if let (Some(f), Some(t)) = (&ep.faithfulness, self.target_name(ctx)) {
            let ranking = f.ranking(&t);
            let params = ctx.choice.params;
            let rank = |m: &Method| {
                faith::key_of(&Params {
                    method: *m,
                    ..params
                })
                .and_then(|k| ranking.iter().position(|r| *r == k))
                .unwrap_or(usize::MAX)
            };
            ms.sort_by_key(|m| (*m == Method::Shapley, rank(m)));
        }
        ms
    }

    /// `t`: the next target; `F`: the faithfulness panel alone or with the heatmaps (from
    /// another screen, straight to it alone).
    pub fn update(&mut self, action: &Action, targets: usize, shown: bool) -> Option<Effect> {
        match action {
            Action::TargetNext => self.target = (self.target + 1) % targets.max(1),
            Action::FaithToggle if shown => self.faith_alone = !self.faith_alone,
            Action::FaithToggle => {
                self.faith_alone = true;
                return Some(Effect::Show(Screen::Compare));
            }
            _ => {}
        }
        None
    }

    /// The target's timeline under every method.
    pub fn needs(&self, ctx: &Ctx) -> Vec<Need> {
        let Some(t) = self.target_name(ctx) else {
            return Vec::new();
        };
        let params = ctx.choice.params;
        analysis::methods(ctx.episode)
            .into_iter()
            .map(|method| Need::Timeline {
                pair: false,
                target: t.clone(),
                params: Params { method, ..params },
            })
            .collect()
    }

    pub fn draw(&self, buf: &mut Buffer, areas: &Areas, ctx: &Ctx) {
        self.draw_heatmaps(buf, areas, ctx);
        if let Some(r) = areas.faith {
            self.draw_faith(buf, r, ctx);
        }
    }

    fn draw_heatmaps(&self, buf: &mut Buffer, areas: &Areas, ctx: &Ctx) {
        let Some(target) = self.target_name(ctx) else {
            return;
        };
        let ep = ctx.episode;
        let chosen = ctx.choice.params;
        for ((_, r), m) in areas.heatmaps.iter().zip(self.methods(ctx)) {
            let params = Params {
                method: m,
                ..chosen
            };
            // Ranked by the file's faithfulness evaluation where it has one: the rank and
            // mean gap over the episode (the faithfulness panel has the step's).
            let means = ep
                .faithfulness
                .as_ref()
                .and_then(|f| faith::key_of(&params).and_then(|k| f.means(&target, &k)));
            // The rank counts every method x head weighting the file ranked (`#2/7`): the
            // panels of other weightings are not on screen.
            let ranked = ep
                .faithfulness
                .as_ref()
                .map_or(0, |f| f.ranking(&target).len());
            let title = match means {
                Some(f) => {
                    let rank = f.rank.and_then(|r| usize::try_from(r).ok());
                    format::standing(rank, ranked, f.gap, m == Method::Shapley)
                }
                None => format!("{} →", if target.is_empty() { "—" } else { &target }),
            };
            let p = heatmap::HeatmapProps {
                offset: ctx.scroll_of(Panel::Heatmap(0)),
                ..heatmap_props(ctx, title, &target, params, m == chosen.method)
            };
            heatmap::draw(buf, *r, ctx.theme, &p);
        }
    }

    /// The step's deletion curves and ranking.
    fn draw_faith(&self, buf: &mut Buffer, r: ratatui::layout::Rect, ctx: &Ctx) {
        let ep = ctx.episode;
        let target = self.target_name(ctx).unwrap_or_default();
        let loaded = ctx.cache.and_then(|c| c.faith.as_deref());
        let data = loaded.map(|f| f.target(&target));
        let step = match data {
            Some(Some(d)) => Some(d.step(ctx.step)),
            _ => None,
        };
        let status = match data {
            None => Some("reading the evaluation…".to_string()),
            Some(None) => Some(format!(
                "cannot read the evaluation of {target:?}: {}",
                loaded.map(|f| f.errors.join("; ")).unwrap_or_default()
            )),
            Some(Some(_)) => None,
        };
        let keys = ep
            .faithfulness
            .as_ref()
            .map(|f| f.methods.clone())
            .unwrap_or_default();
        let current = faith::key_of(&ctx.choice.params);
        let note = match &current {
            None => Some(faith::not_evaluated(&ctx.choice.params)),
            Some(_) => None,
        };
        faith_widget::draw(
            buf,
            r,
            ctx.theme,
            &faith_widget::FaithProps {
                target,
                step: step.as_ref(),
                status,
                keys,
                current,
                note,
                focused: false,
            },
        );
    }
}
