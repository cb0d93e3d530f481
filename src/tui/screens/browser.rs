//! The browser: the catalog of what was opened (and of what did not open), filtered by text
//! and by success; Enter opens the selected episode, or pairs it with the open one while
//! picking a pair.

use crossterm::event::{KeyCode, KeyEvent, KeyModifiers};
use ratatui::buffer::Buffer;

use super::Effect;
use crate::episode::Episode;
use crate::tui::action::Action;
use crate::tui::keymap::Section;
use crate::tui::layout::Areas;
use crate::tui::state::Screen;
use crate::tui::theme::Theme;
use crate::tui::widgets::browser as widget;

/// The key sections that work on the browser, in lookup order.
pub const SECTIONS: &[Section] = &[Section::Browser, Section::Global];

/// The browser's success filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SuccessFilter {
    All,
    Success,
    Failure,
}

impl SuccessFilter {
    pub fn name(self) -> &'static str {
        match self {
            SuccessFilter::All => "all",
            SuccessFilter::Success => "success",
            SuccessFilter::Failure => "failure",
        }
    }
    fn next(self) -> SuccessFilter {
        match self {
            SuccessFilter::All => SuccessFilter::Success,
            SuccessFilter::Success => SuccessFilter::Failure,
            SuccessFilter::Failure => SuccessFilter::All,
        }
    }
}

/// The browser's state.
#[derive(Debug, Clone, PartialEq)]
pub struct Browser {
    /// An index into `visible`.
    pub selected: usize,
    pub filter: String,
    /// Typing into the filter: keys are text.
    pub editing: bool,
    pub success: SuccessFilter,
    /// Indices into the entries that pass the filters.
    pub visible: Vec<usize>,
    /// Picking the episode to pair the open one with: Enter pairs instead of opening.
    pub picking: bool,
}

impl Browser {
    /// The browser over `entries`, every one shown.
    pub fn new(entries: &[Episode]) -> Browser {
        let mut b = Browser {
            selected: 0,
            filter: String::new(),
            editing: false,
            success: SuccessFilter::All,
            visible: Vec::new(),
            picking: false,
        };
        b.refilter(entries);
        b
    }

    /// The entry selected, if any passes the filters.
    pub fn selected_entry(&self) -> Option<usize> {
        self.visible.get(self.selected).copied()
    }

    /// While typing into the filter, the action a key is (text, backspace, the end of
    /// typing), before the keymap: `Some(None)` for a key that does nothing; `None` when not
    /// typing.
    pub fn text_input(&self, ev: &KeyEvent) -> Option<Option<Action>> {
        if !self.editing {
            return None;
        }
        Some(match ev.code {
            KeyCode::Enter | KeyCode::Esc => Some(Action::EndTyping),
            KeyCode::Backspace => Some(Action::Erase),
            KeyCode::Char(c) if !ev.modifiers.contains(KeyModifiers::CONTROL) => {
                Some(Action::Type(c))
            }
            _ => None,
        })
    }

    /// Begins picking the episode to pair the open one with.
    pub fn pick_pair(&mut self) {
        self.picking = true;
    }

    /// The browser's actions (the `browser` section, typed text, a click on a row).
    pub fn update(&mut self, action: &Action, entries: &[Episode]) -> Option<Effect> {
        use Action as A;
        match action {
            A::Up => self.selected = self.selected.saturating_sub(1),
            A::Down => {
                let n = self.visible.len();
                if n > 0 {
                    self.selected = (self.selected + 1).min(n - 1);
                }
            }
            A::Select(i) if *i < self.visible.len() => self.selected = *i,
            A::Open => {
                let i = self.selected_entry()?;
                return Some(if self.picking {
                    self.picking = false;
                    Effect::PairWith(i)
                } else {
                    Effect::Open(i)
                });
            }
            A::Filter => self.editing = true,
            A::Type(c) => {
                self.filter.push(*c);
                self.refilter(entries);
            }
            A::Erase => {
                self.filter.pop();
                self.refilter(entries);
            }
            A::EndTyping => self.editing = false,
            A::SuccessFilter => {
                self.success = self.success.next();
                self.refilter(entries);
            }
            _ => {}
        }
        None
    }

    /// Esc on the browser: stop picking a pair, clear the filter, or go back to the open
    /// episode (`open`: one is).
    pub fn back(&mut self, entries: &[Episode], open: bool) -> Option<Effect> {
        if self.picking {
            self.picking = false;
            Some(Effect::Show(Screen::Inspect))
        } else if !self.filter.is_empty() {
            self.filter.clear();
            self.refilter(entries);
            None
        } else if open {
            Some(Effect::Show(Screen::Inspect))
        } else {
            Some(Effect::Say("esc goes back; q quits"))
        }
    }

    /// Recomputes the visible rows.
    pub fn refilter(&mut self, entries: &[Episode]) {
        let needle = self.filter.to_lowercase();
        let sf = self.success;
        self.visible = entries
            .iter()
            .enumerate()
            .filter(|(_, e)| match sf {
                SuccessFilter::All => true,
                SuccessFilter::Success => e.succeeded() == Some(true),
                SuccessFilter::Failure => e.succeeded() == Some(false),
            })
            .filter(|(_, e)| {
                if needle.is_empty() {
                    return true;
                }
                let hay = [
                    e.address.clone(),
                    e.task_name().unwrap_or_default(),
                    e.language_instruction().unwrap_or_default(),
                    e.meta_str("env_name").unwrap_or_default(),
                    e.meta_str("suite").unwrap_or_default(),
                    e.kind.as_str().to_string(),
                ]
                .join(" ")
                .to_lowercase();
                hay.contains(&needle)
            })
            .map(|(i, _)| i)
            .collect();
        let n = self.visible.len();
        self.selected = self.selected.min(n.saturating_sub(1));
    }

    /// The catalog: the episodes that pass the filters, then what did not open
    /// (`unreadable`: path and why).
    pub fn draw(
        &self,
        buf: &mut Buffer,
        areas: &Areas,
        th: &Theme,
        entries: &[Episode],
        unreadable: &[(String, String)],
    ) {
        if let Some(r) = areas.browser {
            let props = widget::BrowserProps {
                selected: self.selected,
                filter: &self.filter,
                editing: self.editing,
                success: self.success.name(),
                visible: &self.visible,
            };
            widget::draw(buf, r, th, entries, unreadable, &props);
        }
    }
}
