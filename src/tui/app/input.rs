//! Input into actions: which key sections work now, why an action does nothing now (the key
//! bar lists only what works), keys and clicks turned into actions.

use super::*;

impl App {
    /// The key sections whose keys work now, in lookup order: the help's while it is open,
    /// else the screen's.
    pub fn active_sections(&self) -> &'static [Section] {
        if self.help.open {
            return screens::help::SECTIONS;
        }
        match self.screen() {
            Screen::Browser => screens::browser::SECTIONS,
            Screen::Inspect => screens::inspect::SECTIONS,
            Screen::Compare | Screen::Pair => screens::compare::SECTIONS,
            Screen::Attention | Screen::Grid => screens::attention::SECTIONS,
        }
    }

    /// Why `action` does nothing now (`None`: it is available). Decided here once: the key
    /// bar lists only what is available, and [`App::update`] says the reason for the rest.
    pub fn unavailable(&self, action: &Action) -> Option<&'static str> {
        use Action as A;
        let ep = self.episode();
        let screen = self.screen();
        match action {
            A::Pair => match ep {
                None => Some("open an episode first (enter in the browser)"),
                Some(e) if e.layout.is_none() => Some("this episode has no attention to compare"),
                _ if self.entries.len() < 2 => Some("one episode is open: nothing to pair it with"),
                _ => None,
            },
            A::Compare | A::Attention | A::Grid => match ep {
                None => Some("open an episode first (enter in the browser)"),
                Some(e) if e.layout.is_none() => Some("this episode has no attention to show"),
                _ => None,
            },
            A::Save => ep
                .is_none()
                .then_some("nothing to save: open an episode first"),
            A::Browser => {
                (screen == Screen::Browser && !self.help.open).then_some("this is the browser")
            }
            A::FaithToggle | A::FaithStrategyNext | A::FaithMeasureNext => {
                ep.is_none_or(|e| e.faithfulness.is_none()).then_some(
                    "no faithfulness evaluation in this episode: record it with replay inputs and \
                 run python -m attnscope_recorder.faithfulness (python/README.md)",
                )
            }
            A::OverlayToggle | A::OverlayNext | A::OverlayScale => ep
                .is_none_or(|e| views::overlay::sources(e).is_empty())
                .then_some(
                    "no image-patch tokens and no image-space maps in this episode: nothing to \
                     lay over the frames",
                ),
            A::Open => self
                .browser
                .visible
                .is_empty()
                .then_some("no episode to open"),
            A::MethodNext
            | A::MethodPrev
            | A::HeadsNext
            | A::NormToggle
            | A::ExpandToggle
            | A::SinksToggle
            | A::StartLayerNext
            | A::StartLayerPrev
            | A::FusionNext
            | A::MethodLayerNext
            | A::MethodLayerPrev
            | A::NextChange
            | A::PrevChange
            | A::SetParams(_)
                if ep.is_some_and(|e| e.layout.is_none()) =>
            {
                Some("this episode has no attention: no relevancy to change")
            }
            A::ReadoutNext | A::ReadoutPrev => match ep {
                None => Some("open an episode first"),
                Some(e) if e.layout.is_none() => {
                    Some("this episode has no attention: no readout to choose")
                }
                Some(e) if analysis::readout_choices(e).len() < 2 => Some(
                    "one readout in this episode: no action chunk to choose from (FORMAT.md                      tokens/chunk_index)",
                ),
                _ => None,
            },
            A::FirstSuccess => (ep.is_some_and(|e| e.first_success().is_none()))
                .then_some("the goal is never achieved in this episode"),
            A::TargetNext => (self.main_targets().len() < 2)
                .then_some("the episode has one target: nothing to switch to"),
            A::StackNext => (ep.map_or(0, |e| views::stacks(e).len()) < 2)
                .then_some("the episode has one attention stack"),
            A::OpenMap => (screen != Screen::Grid).then_some("only in the grid"),
            A::RowsUp | A::RowsDown => (!self.help.open
                && screens::scrolled_panel(screen, self.choice.focus).is_none())
            .then_some("nothing to scroll here: focus a heatmap, the episode or the series (tab)"),
            A::StepPrev
            | A::StepNext
            | A::StepBack10
            | A::StepForward10
            | A::First
            | A::Last
            | A::PlayPause
            | A::ClickStep(..)
            | A::Digit(_)
            | A::JumpCommit
            | A::JumpErase => ep.is_none().then_some("open an episode first"),
            _ => None,
        }
    }

    /// The key bar's entries now: (keys, label) of the available actions of the active
    /// sections that have a label.
    pub fn key_bar(&self) -> Vec<(String, &'static str)> {
        let mut out = Vec::new();
        for &s in self.active_sections() {
            for b in self.keymap.of(s) {
                let Some(label) = b.bar else { continue };
                if b.keys.is_empty() || self.unavailable(&b.action).is_some() {
                    continue;
                }
                // A pair shows both directions: `←/→ step`.
                let keys = match b.action.pair() {
                    Some(other) => format!(
                        "{}/{}",
                        b.keys[0],
                        self.keymap
                            .of(s)
                            .iter()
                            .find(|x| x.action == other)
                            .and_then(|x| x.keys.first())
                            .map(|k| k.to_string())
                            .unwrap_or_default()
                    ),
                    None => b.keys[0].to_string(),
                };
                out.push((keys, label));
            }
        }
        out
    }

    // ----- input -----

    /// The action a key press means now: text entry first (the filter, digits of a jump),
    /// then the keymap.
    pub fn action_for_key(&self, ev: &KeyEvent) -> Option<Action> {
        if ev.modifiers.contains(KeyModifiers::CONTROL) && ev.code == KeyCode::Char('c') {
            return Some(Action::QuitNow);
        }
        if self.screen() == Screen::Browser && !self.help.open {
            if let Some(typed) = self.browser.text_input(ev) {
                return typed;
            }
        }
        let active = self.active_sections();
        if active.contains(&Section::Steps) {
            if let KeyCode::Char(c) = ev.code {
                if let Some(d) = c.to_digit(10) {
                    if ev.modifiers & !KeyModifiers::SHIFT == KeyModifiers::NONE {
                        return Some(Action::Digit(d as u8));
                    }
                }
            }
            if !self.playback.jump.is_empty() {
                match ev.code {
                    KeyCode::Enter => return Some(Action::JumpCommit),
                    KeyCode::Backspace => return Some(Action::JumpErase),
                    KeyCode::Esc => return Some(Action::Back),
                    _ => {}
                }
            }
        }
        self.keymap.lookup(active, ev)
    }

    /// A key press.
    pub fn on_key(&mut self, ev: KeyEvent) {
        let action = self.action_for_key(&ev);
        // Any other key ends a jump being typed.
        if !matches!(
            action,
            Some(Action::Digit(_) | Action::JumpCommit | Action::JumpErase | Action::Back)
        ) {
            self.playback.jump.clear();
        }
        if let Some(a) = action {
            self.update(a);
        }
    }

    /// The action a mouse event means: clicks on the scrubber, heatmap columns, browser rows
    /// and panels; the wheel steps (or moves the browser's selection).
    pub fn action_for_mouse(&self, ev: &MouseEvent) -> Option<Action> {
        let (x, y) = (ev.column, ev.row);
        match ev.kind {
            MouseEventKind::Down(MouseButton::Left) | MouseEventKind::Drag(MouseButton::Left) => {
                let areas = self.areas();
                let steps = self.episode().map(|e| e.steps).unwrap_or(0);
                let hit = |r: Rect| x >= r.x && x < r.right() && y >= r.y && y < r.bottom();
                if let Some(r) = areas.scrubber.filter(|r| hit(*r)) {
                    return Some(match layout::scrubber_step_at(r, steps, x) {
                        Some(s) => Action::ClickStep(s, Some(Panel::Scrubber)),
                        None => Action::Focus(Panel::Scrubber),
                    });
                }
                for (panel, r) in &areas.heatmaps {
                    if hit(*r) {
                        let grid = layout::heatmap_grid(*r);
                        let s = layout::heatmap_step_at(
                            grid,
                            steps,
                            self.playback.step,
                            self.choice.columns,
                            x,
                        );
                        return match (s, panel) {
                            (Some(s), p) => Some(Action::ClickStep(s, *p)),
                            (None, Some(p)) => Some(Action::Focus(*p)),
                            (None, None) => None,
                        };
                    }
                }
                if let Some(r) = areas.browser.filter(|r| hit(*r)) {
                    let n = self.browser.visible.len();
                    return layout::browser_row_at(r, self.browser.selected, n, y)
                        .map(Action::Select);
                }
                areas
                    .panels
                    .iter()
                    .find(|(_, r)| hit(*r))
                    .map(|(p, _)| Action::Focus(*p))
            }
            MouseEventKind::ScrollUp => Some(if self.screen() == Screen::Browser {
                Action::Up
            } else {
                Action::StepPrev
            }),
            MouseEventKind::ScrollDown => Some(if self.screen() == Screen::Browser {
                Action::Down
            } else {
                Action::StepNext
            }),
            _ => None,
        }
    }

    /// A mouse event.
    pub fn on_mouse(&mut self, ev: MouseEvent) {
        if let Some(a) = self.action_for_mouse(&ev) {
            self.update(a);
        }
    }

    /// The terminal's new size ([`Action::Resize`]).
    pub fn on_resize(&mut self, w: u16, h: u16) {
        self.update(Action::Resize(w, h));
    }

    /// Time passes ([`Action::Tick`]): call often with the current time.
    pub fn tick(&mut self, now: Instant) {
        self.update(Action::Tick(now));
    }
}
