//! The attention screens: the plain attention of the step for one layer and one head (or the
//! head mean) of one stack, labelled with its queries and keys; and the grid of every layer x
//! head of the stack, whose selected map Enter opens.

use ratatui::buffer::Buffer;

use super::{Ctx, Effect, Need};
use crate::analysis::views::{self, AttentionChoice, StackInfo};
use crate::episode::Episode;
use crate::tui::action::Action;
use crate::tui::keymap::Section;
use crate::tui::layout::Areas;
use crate::tui::state::Screen;
use crate::tui::widgets::attention as widget;

/// The key sections that work on the attention screens, in lookup order.
pub const SECTIONS: &[Section] = &[Section::Attention, Section::Steps, Section::Global];

/// Which attention the screens show.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Attention {
    /// The stack (an index into [`views::stacks`]).
    pub stack: usize,
    /// Its layer (which may count from the end) and head: the command line's default to start.
    pub choice: AttentionChoice,
}

impl Attention {
    /// A newly opened episode starts at the first stack, the default layer and head.
    pub fn opened(&mut self) {
        *self = Attention::default();
    }

    /// The stack shown.
    pub fn stack_info(&self, ep: &Episode) -> Option<StackInfo> {
        let all = views::stacks(ep);
        let n = all.len();
        (n > 0)
            .then(|| all.into_iter().nth(self.stack % n))
            .flatten()
    }

    /// The layer shown, resolved (the choice may count from the end).
    pub fn layer(&self, ep: &Episode) -> usize {
        self.stack_info(ep)
            .and_then(|s| views::resolve_layer(self.choice.layer, s.layers))
            .unwrap_or(0)
    }

    /// What `s` saves: the layer resolved, the head.
    pub fn resolved(&self, ep: &Episode) -> AttentionChoice {
        AttentionChoice {
            layer: self.layer(ep) as i64,
            head: self.choice.head,
        }
    }

    /// The `attention` section's actions.
    pub fn update(&mut self, action: &Action, ep: &Episode) -> Option<Effect> {
        use Action as A;
        match action {
            A::StackNext => {
                self.stack = (self.stack + 1) % views::stacks(ep).len().max(1);
                self.choice.layer = AttentionChoice::default().layer;
            }
            A::LayerPrev | A::LayerNext => {
                let layers = self.stack_info(ep).map(|s| s.layers).unwrap_or(1);
                let l = self.layer(ep);
                let l = if *action == A::LayerNext {
                    (l + 1).min(layers.saturating_sub(1))
                } else {
                    l.saturating_sub(1)
                };
                self.choice.layer = l as i64;
            }
            A::HeadPrev | A::HeadNext => {
                let h = self.stack_info(ep).map(|s| s.heads).unwrap_or(0);
                // The cycle: mean, 0, 1, ..., H-1, mean.
                let pos = self.choice.head.map(|x| x + 1).unwrap_or(0);
                let n = h + 1;
                let next = if *action == A::HeadNext {
                    (pos + 1) % n
                } else {
                    (pos + n - 1) % n
                };
                self.choice.head = if next == 0 { None } else { Some(next - 1) };
            }
            A::OpenMap => return Some(Effect::Show(Screen::Attention)),
            _ => {}
        }
        None
    }

    /// Every map of the step, where the episode has attention.
    pub fn needs(&self, ctx: &Ctx) -> Vec<Need> {
        if ctx.episode.layout.is_none() {
            return Vec::new();
        }
        vec![Need::StepMaps(ctx.step)]
    }

    /// One map (`grid` false) or the layers x heads grid.
    pub fn draw(&self, buf: &mut Buffer, areas: &Areas, ctx: &Ctx, grid: bool) {
        let Some(r) = areas.attention else { return };
        let ep = ctx.episode;
        let stack = self.stack_info(ep);
        widget::draw(
            buf,
            r,
            ctx.theme,
            &widget::AttentionProps {
                grid,
                stack: stack.as_ref(),
                stack_index: self.stack,
                stacks: views::stacks(ep).len(),
                layer: self.layer(ep),
                head: self.choice.head,
                step: ctx.step,
                maps: ctx.cache.and_then(|c| c.maps.get(&ctx.step)),
            },
        );
    }
}
