//! The help: a popup over any screen saying what was decided about the terminal (graphics,
//! cell size, colours, and why) and listing every key, generated from the keymap (its
//! sections, each with its own key commands), scrolled with the arrows or J/K.

use ratatui::buffer::Buffer;
use ratatui::layout::Rect;

use crate::tui::action::Action;
use crate::tui::keymap::{Keymap, Section};
use crate::tui::layout;
use crate::tui::theme::Theme;
use crate::tui::widgets::help as widget;

/// The key sections that work while the help is open, in lookup order.
pub const SECTIONS: &[Section] = &[Section::Help, Section::Global];

/// The popup's state.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Help {
    pub open: bool,
    /// The first line shown.
    pub scroll: u16,
}

impl Help {
    /// How far the popup scrolls over a screen of `area`: its lines past what it shows.
    /// `terminal`: the terminal section's lines (what was decided, and why).
    pub fn scroll_max(keymap: &Keymap, terminal: &[(String, String)], area: Rect) -> u16 {
        let n = widget::content_rows(keymap, terminal, area);
        layout::window(n, widget::capacity(area), usize::MAX).first as u16
    }

    /// The actions the help handles: `?` opens and closes it; while it is open, scrolling,
    /// and q and esc close it. `false`: not the help's (the app goes on with it).
    pub fn update(&mut self, action: &Action, max: u16) -> bool {
        use Action as A;
        match action {
            A::Help => {
                self.open = !self.open;
                self.scroll = 0;
            }
            A::Quit | A::Back if self.open => self.open = false,
            A::ScrollUp => self.scroll = self.scroll.saturating_sub(1),
            A::ScrollDown => self.scroll = (self.scroll + 1).min(max),
            A::RowsUp if self.open => self.scroll = self.scroll.saturating_sub(1),
            A::RowsDown if self.open => self.scroll = (self.scroll + 1).min(max),
            _ => return false,
        }
        true
    }

    /// The popup over `screen`, where it is open.
    pub fn draw(
        &self,
        buf: &mut Buffer,
        screen: Rect,
        th: &Theme,
        keymap: &Keymap,
        terminal: &[(String, String)],
    ) {
        if self.open {
            widget::draw(buf, screen, th, keymap, terminal, self.scroll);
        }
    }
}
