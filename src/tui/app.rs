//! The app's state and `update(action)`: everything that changes lives here, apart from
//! drawing. Input (keys, typed text, digits, mouse clicks) becomes an [`Action`] in
//! [`App::on_key`] and [`App::on_mouse`], results of the worker threads come in through
//! [`App::pump`], and drawing ([`super::draw`]) only reads.
//!
//! The state is grouped: what is open ([`App::entries`], [`App::current`], the [`Screen`]),
//! the [`Playback`], the [`ViewParams`] (what the maps show), and one [`EpisodeCache`] per
//! episode, so that forgetting an episode is one removal.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossterm::event::{KeyCode, KeyEvent, KeyModifiers, MouseButton, MouseEvent, MouseEventKind};
use ratatui::layout::Rect;
use ratatui_image::picker::Picker;

use super::action::Action;
use super::action::Answer;
use super::keymap::{Keymap, Section};
use super::layout::{self, Areas};
pub use super::state::*;
use super::theme::Theme;
use super::worker::{Done, FrameKey, Job, OverlaySpec, Worker};
use super::{Opener, SaveError, SaveRequest, Saver};
use crate::analysis::views::{self, AttentionChoice, Heatmap, Rows, ShareLines, StackInfo};
use crate::analysis::{self, Normalisation, Timeline};
use crate::episode::Episode;
use crate::relevancy::{Heads, Params};

/// How many steps ahead of the cursor frames are decoded.
pub const PREFETCH: usize = 6;

/// What a save's thread that stopped without a word says.
const STOPPED: &str = "the saving thread stopped";

/// Everything the app needs besides the episodes.
pub struct AppConfig {
    pub theme: Theme,
    pub keymap: Keymap,
    /// Encodes frames; `None` shows no images.
    pub picker: Option<Picker>,
    /// A label for the graphics in use (`halfblocks`, `kitty`, ..., `none`).
    pub graphics: String,
    pub opener: Box<dyn Opener>,
    pub saver: Box<dyn Saver>,
    /// What was asked for and did not open: (path, why). The browser lists them.
    pub unreadable: Vec<(String, String)>,
}

/// The app.
pub struct App {
    pub entries: Vec<Episode>,
    /// The episode shown beside the open one on the pair screen.
    pub pair: Option<usize>,
    /// Files that did not open: (path, why).
    pub unreadable: Vec<(String, String)>,
    pub current: Option<usize>,
    pub screen: Screen,
    pub help: HelpState,
    pub focus: Panel,
    pub playback: Playback,
    pub choice: ViewParams,
    pub browser: BrowserState,
    pub status: Option<String>,
    pub area: Rect,
    pub theme: Theme,
    pub keymap: Keymap,
    pub graphics: String,
    pub should_quit: bool,
    /// Per episode, by address.
    pub caches: HashMap<String, EpisodeCache>,
    worker: Worker,
    opener: Box<dyn Opener>,
    saver: std::sync::Arc<dyn Saver>,
    /// The save in flight (`s`): its answer, from the saving thread.
    saving: Option<std::sync::mpsc::Receiver<Result<String, SaveError>>>,
    status_at: Option<Instant>,
    /// When the open file was last checked, and whether it changed since it was opened.
    watched_at: Option<Instant>,
    stale: bool,
    has_picker: bool,
}

impl App {
    /// An app over `entries`: one entry opens straight into it, more start in the browser.
    pub fn new(entries: Vec<Episode>, cfg: AppConfig, area: Rect) -> App {
        let has_picker = cfg.picker.is_some();
        let worker = Worker::start(cfg.picker);
        let single = entries.len() == 1;
        let unreadable = cfg.unreadable;
        let mut app = App {
            entries,
            pair: None,
            unreadable,
            current: None,
            screen: Screen::Browser,
            help: HelpState::default(),
            focus: Panel::Heatmap(0),
            playback: Playback {
                step: 0,
                jump: String::new(),
                playing: false,
                rate: 3,
                anchor: None,
            },
            choice: ViewParams::default(),
            browser: BrowserState {
                selected: 0,
                filter: String::new(),
                editing: false,
                success: SuccessFilter::All,
                visible: vec![],
                picking: false,
            },
            status: None,
            area,
            theme: cfg.theme,
            keymap: cfg.keymap,
            graphics: cfg.graphics,
            should_quit: false,
            caches: HashMap::new(),
            worker,
            opener: cfg.opener,
            saver: std::sync::Arc::from(cfg.saver),
            saving: None,
            status_at: None,
            watched_at: None,
            stale: false,
            has_picker,
        };
        app.refilter();
        if single {
            app.open(0);
        }
        if !app.unreadable.is_empty() {
            let n = app.unreadable.len();
            let (path, why) = &app.unreadable[0];
            app.say(if n == 1 {
                format!("did not open {path}: {why}")
            } else {
                format!("{n} files did not open (b: the browser lists them); {path}: {why}")
            });
        }
        app
    }

    // ----- what is open -----

    pub fn episode(&self) -> Option<&Episode> {
        self.current.and_then(|i| self.entries.get(i))
    }

    /// The cache of the open episode.
    pub fn cache(&self) -> Option<&EpisodeCache> {
        self.caches.get(&self.episode()?.address)
    }

    pub fn step(&self) -> usize {
        self.playback.step
    }

    /// Whether playback is running.
    pub fn playing(&self) -> bool {
        self.playback.playing
    }

    /// What the status line says.
    pub fn status(&self) -> Option<&str> {
        self.status.as_deref()
    }

    /// Whether the user asked to quit.
    pub fn should_quit(&self) -> bool {
        self.should_quit
    }

    /// The last valid step (0 for an empty episode): of the open episode, or on the pair
    /// screen of the longer of the two.
    pub fn last_step(&self) -> usize {
        let steps = self.episode().map_or(0, |e| e.steps);
        let steps = match self.pair_episode() {
            Some(b) if self.screen_shown() == Screen::Pair => steps.max(b.steps),
            _ => steps,
        };
        steps.saturating_sub(1)
    }

    /// The names of the main targets of the open episode ([`analysis::main_targets`]).
    pub fn main_targets(&self) -> Vec<String> {
        self.episode()
            .map(analysis::main_targets)
            .unwrap_or_default()
    }

    /// The target of the comparison screen.
    /// The episode's faithfulness evaluation and FiLM shares, once read.
    pub fn faith(&self) -> Option<&crate::analysis::faith::EpisodeFaith> {
        self.cache()?.faith.as_deref()
    }

    /// Whether the comparison's target has a faithfulness evaluation in the file.
    pub fn compare_faith_available(&self) -> bool {
        match (self.episode(), self.compare_target_name()) {
            (Some(ep), Some(t)) => ep
                .faithfulness
                .as_ref()
                .is_some_and(|f| f.targets.contains(&t)),
            _ => false,
        }
    }

    /// The comparison's methods in the order its panels show them: by the file's
    /// faithfulness ranking for the target where it has one (the ranked methods first, then
    /// the others, the Shapley values last), else the episode's order.
    pub fn compare_methods(&self) -> Vec<crate::relevancy::Method> {
        use crate::relevancy::Method;
        let Some(ep) = self.episode() else {
            return Vec::new();
        };
        let mut ms = analysis::methods(ep);
        if let (Some(f), Some(t)) = (&ep.faithfulness, self.compare_target_name()) {
            let ranking = f.ranking(&t);
            let params = self.choice.params;
            let rank = |m: &Method| {
                crate::analysis::faith::key_of(&Params {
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

    pub fn compare_target_name(&self) -> Option<String> {
        let t = self.main_targets();
        (!t.is_empty()).then(|| t[self.choice.compare_target % t.len()].clone())
    }

    /// The target the shares, the overlay and the scrubber follow: the focused heatmap's.
    pub fn focused_target(&self) -> Option<String> {
        let t = self.main_targets();
        let i = match self.focus {
            Panel::Heatmap(i) if i < t.len() => i,
            _ => 0,
        };
        t.get(i).cloned()
    }

    /// The state of a timeline of the open episode.
    pub fn timeline_state(&self, target: &str, params: Params) -> Option<&TimelineState> {
        self.cache()?.timelines.get(&(target.to_string(), params))
    }

    /// The ready timeline of a target with the current parameters.
    pub fn ready_timeline(&self, target: &str) -> Option<&Arc<Timeline>> {
        match self.timeline_state(target, self.choice.params)? {
            TimelineState::Ready(timeline) => Some(timeline),
            _ => None,
        }
    }

    /// The rows the heatmaps of the open episode have now.
    pub fn rows(&self) -> Rows {
        self.episode()
            .map(|ep| Rows::default_for(ep, self.choice.every_token))
            .unwrap_or(Rows::Tokens)
    }

    /// The heatmap of a timeline, for the current normalisation and rows.
    pub fn heatmap(&self, target: &str, params: Params) -> Option<&Heatmap> {
        let key = ((target.to_string(), params), self.choice.norm, self.rows());
        self.cache()?.heatmaps.get(&key)
    }

    pub fn shares_of(&self, target: &str, params: Params) -> Option<&ShareLines> {
        self.cache()?.shares.get(&(target.to_string(), params))
    }

    pub fn series_state(&self) -> Option<&SeriesState> {
        self.cache().map(|c| &c.series)
    }

    pub fn step_maps(&self) -> Option<&MapsState> {
        self.cache()?.maps.get(&self.playback.step)
    }

    /// The stack the attention screens show.
    pub fn stack(&self) -> Option<StackInfo> {
        let all = views::stacks(self.episode()?);
        let n = all.len();
        (n > 0)
            .then(|| all.into_iter().nth(self.choice.stack % n))
            .flatten()
    }

    /// The attention layer shown, resolved (the choice may count from the end).
    pub fn attention_layer(&self) -> usize {
        self.stack()
            .and_then(|s| views::resolve_layer(self.choice.attention.layer, s.layers))
            .unwrap_or(0)
    }

    /// How far the help scrolls: its lines past what the popup shows.
    fn help_max(&self) -> u16 {
        use super::widgets::help;
        let n = help::content_rows(&self.keymap);
        layout::window(n, help::capacity(self.area), usize::MAX).first as u16
    }

    /// The first row shown of a panel's list.
    pub fn scroll_of(&self, panel: Panel) -> usize {
        self.choice.scroll.get(&panel).copied().unwrap_or(0)
    }

    /// The panel whose rows J/K scroll now: the focused heatmap or the series on the inspect
    /// screen, the heatmaps (together) on the comparison screen.
    fn scrolled_panel(&self) -> Option<Panel> {
        match (self.screen_shown(), self.focus) {
            (Screen::Compare, _) => Some(Panel::Heatmap(0)),
            (Screen::Inspect, p @ (Panel::Heatmap(_) | Panel::Series | Panel::Episode)) => Some(p),
            _ => None,
        }
    }

    /// How far a panel's list can scroll: its rows past what its area shows. Each widget says
    /// how many rows its content takes and how many its area shows.
    fn scroll_max(&self, panel: Panel) -> usize {
        use super::widgets::{heatmap, meta, series};
        let areas = self.areas();
        let (n, capacity) = match panel {
            Panel::Heatmap(i) => {
                let Some(ep) = self.episode() else { return 0 };
                let rect = areas
                    .heatmaps
                    .iter()
                    .find(|(p, _)| *p == Some(Panel::Heatmap(i)) || p.is_none())
                    .map(|(_, r)| *r);
                // The heatmap's own rows once it is computed; the episode's before.
                let target = self.main_targets().get(i).cloned().unwrap_or_default();
                let n = match self.heatmap(&target, self.choice.params) {
                    Some(d) => heatmap::content_rows(d),
                    None => self.rows().count(ep),
                };
                (n, rect.map(heatmap::capacity).unwrap_or(0))
            }
            Panel::Series => {
                let n = match self.series_state() {
                    Some(SeriesState::Ready { series, .. }) => {
                        series::content_rows(&series.iter().collect::<Vec<_>>())
                    }
                    _ => 0,
                };
                (n, areas.series.map(series::capacity).unwrap_or(0))
            }
            Panel::Episode => {
                let Some(p) = self.meta_props() else { return 0 };
                let n = meta::content_rows(&self.theme, &p);
                (n, areas.meta.map(meta::capacity).unwrap_or(0))
            }
            _ => return 0,
        };
        layout::window(n, capacity, usize::MAX).first
    }

    /// What the episode panel draws: the open episode at the cursor, the refused steps of the
    /// focused target's timeline.
    pub fn meta_props(&self) -> Option<super::widgets::meta::MetaProps<'_>> {
        let episode = self.episode()?;
        let timeline = self
            .focused_target()
            .and_then(|t| self.ready_timeline(&t).cloned());
        let invalid = timeline.and_then(|tl| {
            tl.invalid
                .first()
                .map(|(s, why)| (tl.invalid.len(), *s, why.clone()))
        });
        Some(super::widgets::meta::MetaProps {
            episode,
            step: self.playback.step,
            focused: self.focus == Panel::Episode,
            invalid,
            offset: self.scroll_of(Panel::Episode),
        })
    }

    /// The state of a frame at the size the layout gives it.
    pub fn frame_state(&self, camera: &str, cols: u16, rows: u16) -> Option<&FrameState> {
        let key = FrameKey {
            camera: camera.to_string(),
            step: self.playback.step,
            cols,
            rows,
            overlay: self.overlay_id(),
        };
        self.cache()?.frames.get(&key)
    }

    pub fn has_graphics(&self) -> bool {
        self.has_picker
    }

    pub fn areas(&self) -> Areas {
        layout::compute(&self.shape(), self.area)
    }

    /// What the layout needs to know of what is shown now.
    pub fn shape(&self) -> layout::Shape {
        let screen = self.screen_shown();
        let Some(ep) = self.episode() else {
            return layout::Shape {
                screen,
                heat_rows: 1,
                ..Default::default()
            };
        };
        layout::Shape {
            screen,
            attention: ep.layout.is_some(),
            cameras: ep.cameras.iter().map(|c| c.name.clone()).collect(),
            overlay_row: !views::overlay::sources(ep).is_empty(),
            targets: self.main_targets().len(),
            heat_rows: self.rows().count(ep),
            methods: analysis::methods(ep).len(),
            faith: screen == Screen::Compare && self.compare_faith_available(),
            faith_alone: self.choice.faith_full,
        }
    }

    /// The key sections whose keys work now, in lookup order.
    pub fn active_sections(&self) -> Vec<Section> {
        if self.help.open {
            return vec![Section::Help, Section::Global];
        }
        match self.screen_shown() {
            Screen::Browser => vec![Section::Browser, Section::Global],
            Screen::Inspect => vec![
                Section::Steps,
                Section::Relevancy,
                Section::Camera,
                Section::Global,
            ],
            Screen::Compare | Screen::Pair => {
                vec![Section::Steps, Section::Relevancy, Section::Global]
            }
            Screen::Attention | Screen::Grid => {
                vec![Section::Attention, Section::Steps, Section::Global]
            }
        }
    }

    /// The screen on view: the browser while nothing is open.
    pub fn screen_shown(&self) -> Screen {
        if self.episode().is_none() {
            Screen::Browser
        } else {
            self.screen
        }
    }

    /// Why `action` does nothing now (`None`: it is available). Decided here once: the key
    /// bar lists only what is available, and [`App::update`] says the reason for the rest.
    pub fn unavailable(&self, action: &Action) -> Option<&'static str> {
        use Action as A;
        let ep = self.episode();
        let screen = self.screen_shown();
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
            A::FaithToggle => ep.is_none_or(|e| e.faithfulness.is_none()).then_some(
                "no faithfulness evaluation in this episode: record it with replay inputs and \
                 run python -m attnscope_recorder.faithfulness (python/README.md)",
            ),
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
            A::FirstSuccess => (ep.is_some_and(|e| e.first_success().is_none()))
                .then_some("the goal is never achieved in this episode"),
            A::TargetNext => (self.main_targets().len() < 2)
                .then_some("the episode has one target: nothing to switch to"),
            A::StackNext => {
                (self.stack_count() < 2).then_some("the episode has one attention stack")
            }
            A::OpenMap => (screen != Screen::Grid).then_some("only in the grid"),
            A::RowsUp | A::RowsDown => (!self.help.open && self.scrolled_panel().is_none())
                .then_some(
                    "nothing to scroll here: focus a heatmap, the episode or the series (tab)",
                ),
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

    fn stack_count(&self) -> usize {
        self.episode().map(|e| views::stacks(e).len()).unwrap_or(0)
    }

    /// The key bar's entries now: (keys, label) of the available actions of the active
    /// sections that have a label.
    pub fn key_bar(&self) -> Vec<(String, &'static str)> {
        let mut out = Vec::new();
        for s in self.active_sections() {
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

    pub fn pending_jobs(&self) -> usize {
        self.worker.pending() + self.saving.is_some() as usize
    }

    // ----- input -----

    /// The action a key press means now: text entry first (the filter, digits of a jump),
    /// then the keymap.
    pub fn action_for_key(&self, ev: &KeyEvent) -> Option<Action> {
        if ev.modifiers.contains(KeyModifiers::CONTROL) && ev.code == KeyCode::Char('c') {
            return Some(Action::QuitNow);
        }
        if self.screen_shown() == Screen::Browser && self.browser.editing && !self.help.open {
            return match ev.code {
                KeyCode::Enter | KeyCode::Esc => Some(Action::EndTyping),
                KeyCode::Backspace => Some(Action::Erase),
                KeyCode::Char(c) if !ev.modifiers.contains(KeyModifiers::CONTROL) => {
                    Some(Action::Type(c))
                }
                _ => None,
            };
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
        self.keymap.lookup(&active, ev)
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
            MouseEventKind::ScrollUp => Some(if self.screen_shown() == Screen::Browser {
                Action::Up
            } else {
                Action::StepPrev
            }),
            MouseEventKind::ScrollDown => Some(if self.screen_shown() == Screen::Browser {
                Action::Down
            } else {
                Action::StepNext
            }),
            _ => None,
        }
    }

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

    /// Playback, status expiry and the open file's watch, at `now`.
    fn on_tick(&mut self, now: Instant) {
        if let Some(at) = self.status_at {
            if now.duration_since(at) > Duration::from_secs(6) && !self.stale {
                self.status = None;
                self.status_at = None;
            }
        }
        // Every two seconds: has the open episode's file changed on disk? Said at once (and
        // until reloaded), before a read fails on it.
        if self
            .watched_at
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(2))
        {
            self.watched_at = Some(now);
            if let Some(ep) = self.episode() {
                let then = self.caches.get(&ep.address).and_then(|c| c.stamp);
                let changed = then.is_some() && crate::episode::stamp(&ep.path) != then;
                if changed && !self.stale {
                    let msg = format!("{} changed on disk: r to reload", ep.address);
                    self.stale = true;
                    self.say(msg);
                }
            }
        }
        if self.playback.playing {
            let (t0, s0) = *self
                .playback
                .anchor
                .get_or_insert((now, self.playback.step));
            let adv = (now.duration_since(t0).as_secs_f64() * self.playback.rate()) as usize;
            let target = (s0 + adv).min(self.last_step());
            if target != self.playback.step {
                self.move_to(target);
            }
            if target >= self.last_step() {
                self.playback.playing = false;
                self.playback.anchor = None;
            }
        }
    }

    /// How long the event loop may sleep.
    pub fn idle_timeout(&self) -> Duration {
        if self.playback.playing {
            Duration::from_millis((1000.0 / self.playback.rate()).clamp(10.0, 100.0) as u64)
        } else if self.pending_jobs() > 0 {
            Duration::from_millis(30)
        } else {
            Duration::from_millis(250)
        }
    }

    /// Puts `msg` on the status line.
    fn say(&mut self, msg: impl Into<String>) {
        self.status = Some(msg.into());
        self.status_at = Some(Instant::now());
    }

    // ----- update -----

    /// Applies one action: the one way the state changes.
    pub fn update(&mut self, action: Action) {
        use Action as A;
        // What does not come from the user: time, the terminal, the threads' answers.
        match action {
            A::Tick(now) => return self.on_tick(now),
            A::Resize(w, h) => {
                self.area = Rect::new(0, 0, w, h);
                return self.request();
            }
            A::Done(answer) => return self.accept(answer.into_inner()),
            A::Saved(answer) => return self.save_done(answer),
            _ => {}
        }
        if let Some(why) = self.unavailable(&action) {
            self.say(why);
            return;
        }
        match action {
            // Inside the help, q closes it; elsewhere it quits.
            A::Quit if self.help.open => self.help.open = false,
            A::Quit | A::QuitNow => {
                self.should_quit = true;
                if self.saving.is_some() {
                    // The loop waits for the files before it leaves.
                    self.say("finishing the save before quitting ...");
                }
            }
            A::SetParams(p) => self.choice.params = p,
            A::Tick(_) | A::Resize(..) | A::Done(_) | A::Saved(_) => {}
            A::Back => self.back(),
            A::Help => {
                self.help.open = !self.help.open;
                self.help.scroll = 0;
            }
            A::ScrollUp => self.help.scroll = self.help.scroll.saturating_sub(1),
            A::ScrollDown => self.help.scroll = (self.help.scroll + 1).min(self.help_max()),
            A::Save => self.save(),
            A::Reload => self.reload(),
            A::FocusNext | A::FocusPrev => {
                let order = Panel::ORDER;
                let i = order.iter().position(|p| *p == self.focus).unwrap_or(0);
                let n = order.len();
                self.focus = if action == A::FocusNext {
                    order[(i + 1) % n]
                } else {
                    order[(i + n - 1) % n]
                };
            }
            A::Focus(p) => self.focus = p,
            A::RowsUp | A::RowsDown => {
                if self.help.open {
                    self.help.scroll = if action == A::RowsDown {
                        (self.help.scroll + 1).min(self.help_max())
                    } else {
                        self.help.scroll.saturating_sub(1)
                    };
                } else if let Some(p) = self.scrolled_panel() {
                    let max = self.scroll_max(p);
                    let cur = self.scroll_of(p).min(max);
                    let next = if action == A::RowsDown {
                        (cur + 1).min(max)
                    } else {
                        cur.saturating_sub(1)
                    };
                    self.choice.scroll.insert(p, next);
                }
            }
            A::Browser => {
                self.screen = Screen::Browser;
                self.help.open = false;
            }
            A::Compare => self.screen = Screen::Compare,
            A::Attention => self.screen = Screen::Attention,
            A::Grid => self.screen = Screen::Grid,
            A::Pair => {
                let cur = self.current.unwrap_or(0);
                if self.entries.len() == 2 {
                    self.pair_with(1 - cur.min(1));
                } else {
                    self.browser.picking = true;
                    self.screen = Screen::Browser;
                    self.say("pick the episode to pair with (enter); esc: back");
                }
            }
            A::OpenMap => self.screen = Screen::Attention,
            A::StepPrev => self.set_step(self.playback.step.saturating_sub(1)),
            A::StepNext => self.set_step(self.playback.step.saturating_add(1)),
            A::StepBack10 => self.set_step(self.playback.step.saturating_sub(10)),
            A::StepForward10 => self.set_step(self.playback.step.saturating_add(10)),
            A::First => self.set_step(0),
            A::Last => self.set_step(self.last_step()),
            A::ClickStep(s, panel) => {
                self.set_step(s);
                if let Some(p) = panel {
                    self.focus = p;
                }
            }
            A::Digit(d) => {
                if self.playback.jump.len() < 9 {
                    self.playback.jump.push(char::from(b'0' + d.min(9)));
                }
            }
            A::JumpErase => {
                self.playback.jump.pop();
            }
            A::JumpCommit => {
                let target = self.playback.jump.parse::<usize>().unwrap_or(0);
                self.playback.jump.clear();
                self.set_step(target);
            }
            A::PlayPause => {
                self.playback.playing = !self.playback.playing;
                if self.playback.playing && self.playback.step >= self.last_step() {
                    self.set_step(0);
                    self.playback.playing = true;
                }
                self.playback.anchor = None;
            }
            A::FirstSuccess => {
                if let Some(s) = self.episode().and_then(|e| e.first_success()) {
                    self.set_step(s);
                }
            }
            A::NextChange | A::PrevChange => {
                let big = self
                    .focused_target()
                    .and_then(|t| self.ready_timeline(&t).cloned())
                    .map(|tl| analysis::big_changes(&tl))
                    .unwrap_or_default();
                let cur = self.playback.step;
                let to = if action == A::NextChange {
                    big.iter().copied().find(|&s| s > cur)
                } else {
                    big.iter().rev().copied().find(|&s| s < cur)
                };
                match to {
                    Some(s) => self.set_step(s),
                    None => self.say(if action == A::NextChange {
                        "no later step where the readout row changes much"
                    } else {
                        "no earlier step where the readout row changes much"
                    }),
                }
            }
            A::StartLayerNext | A::StartLayerPrev => {
                let layers = self.stack().map(|s| s.layers as i64).unwrap_or(1);
                let p = &mut self.choice.params;
                let cur = if p.start_layer < 0 {
                    layers + p.start_layer
                } else {
                    p.start_layer
                };
                p.start_layer = if action == A::StartLayerNext {
                    (cur + 1).min(layers - 1)
                } else {
                    (cur - 1).max(0)
                };
            }
            A::FusionNext => {
                let p = &mut self.choice.params;
                p.fusion = cycle(&crate::relevancy::Fusion::ALL, p.fusion, true);
            }
            A::MethodLayerNext | A::MethodLayerPrev => {
                let layers = self.stack().map(|s| s.layers as i64).unwrap_or(1);
                let p = &mut self.choice.params;
                let cur = if p.layer < 0 {
                    layers + p.layer
                } else {
                    p.layer
                };
                p.layer = if action == A::MethodLayerNext {
                    (cur + 1).min(layers - 1)
                } else {
                    (cur - 1).max(0)
                };
            }
            A::Faster => {
                self.playback.rate = (self.playback.rate + 1).min(RATES.len() - 1);
                self.playback.anchor = None;
            }
            A::Slower => {
                self.playback.rate = self.playback.rate.saturating_sub(1);
                self.playback.anchor = None;
            }
            A::MethodNext | A::MethodPrev => {
                let all = self.episode().map(analysis::methods).unwrap_or_default();
                let p = &mut self.choice.params;
                p.method = cycle(&all, p.method, action == A::MethodNext);
            }
            A::HeadsNext => {
                let p = &mut self.choice.params;
                p.heads = cycle(&Heads::ALL, p.heads, true);
            }
            A::NormToggle => self.choice.norm = self.choice.norm.toggled(),
            A::BinToggle => self.choice.columns = self.choice.columns.toggled(),
            A::ExpandToggle => self.choice.every_token = !self.choice.every_token,
            A::TargetNext => {
                let n = self.main_targets().len().max(1);
                self.choice.compare_target = (self.choice.compare_target + 1) % n;
            }
            A::FaithToggle => {
                if self.screen == Screen::Compare {
                    self.choice.faith_full = !self.choice.faith_full;
                } else {
                    self.screen = Screen::Compare;
                    self.choice.faith_full = true;
                }
            }
            A::OverlayToggle => self.choice.overlay = !self.choice.overlay,
            A::OverlayNext => {
                let n = self
                    .episode()
                    .map(|e| views::overlay::sources(e).len())
                    .unwrap_or(1);
                self.choice.overlay_source = (self.choice.overlay_source + 1) % n.max(1);
                self.choice.overlay = true;
            }
            A::OverlayScale => {
                self.choice.overlay_scale = self.choice.overlay_scale.toggled();
                self.choice.overlay = true;
            }
            A::StackNext => {
                self.choice.stack = (self.choice.stack + 1) % self.stack_count().max(1);
                self.choice.attention.layer = AttentionChoice::default().layer;
            }
            A::LayerPrev | A::LayerNext => {
                let layers = self.stack().map(|s| s.layers).unwrap_or(1);
                let l = self.attention_layer();
                let l = if action == A::LayerNext {
                    (l + 1).min(layers.saturating_sub(1))
                } else {
                    l.saturating_sub(1)
                };
                self.choice.attention.layer = l as i64;
            }
            A::HeadPrev | A::HeadNext => {
                let h = self.stack().map(|s| s.heads).unwrap_or(0);
                // The cycle: mean, 0, 1, ..., H-1, mean.
                let pos = self.choice.attention.head.map(|x| x + 1).unwrap_or(0);
                let n = h + 1;
                let next = if action == A::HeadNext {
                    (pos + 1) % n
                } else {
                    (pos + n - 1) % n
                };
                self.choice.attention.head = if next == 0 { None } else { Some(next - 1) };
            }
            A::Up => self.browser.selected = self.browser.selected.saturating_sub(1),
            A::Down => {
                let n = self.browser.visible.len();
                if n > 0 {
                    self.browser.selected = (self.browser.selected + 1).min(n - 1);
                }
            }
            A::Select(i) => {
                if i < self.browser.visible.len() {
                    self.browser.selected = i;
                }
            }
            A::Open => {
                if let Some(&i) = self.browser.visible.get(self.browser.selected) {
                    if self.browser.picking {
                        self.pair_with(i);
                    } else {
                        self.open(i);
                    }
                }
            }
            A::Filter => self.browser.editing = true,
            A::Type(c) => {
                self.browser.filter.push(c);
                self.refilter();
            }
            A::Erase => {
                self.browser.filter.pop();
                self.refilter();
            }
            A::EndTyping => self.browser.editing = false,
            A::SuccessFilter => {
                self.browser.success = match self.browser.success {
                    SuccessFilter::All => SuccessFilter::Success,
                    SuccessFilter::Success => SuccessFilter::Failure,
                    SuccessFilter::Failure => SuccessFilter::All,
                };
                self.refilter();
            }
        }
        // The pair screen's steps run to the longer episode's end; anywhere else, to the open
        // one's.
        self.playback.step = self.playback.step.min(self.last_step());
        self.request();
    }

    /// Esc: close the help, cancel a jump, leave a sub-screen, clear the filter, go back to
    /// the open episode. Never quits (q does).
    fn back(&mut self) {
        if self.help.open {
            self.help.open = false;
        } else if !self.playback.jump.is_empty() {
            self.playback.jump.clear();
        } else {
            match self.screen_shown() {
                Screen::Compare | Screen::Attention | Screen::Grid | Screen::Pair => {
                    self.screen = Screen::Inspect
                }
                Screen::Browser => {
                    if self.browser.picking {
                        self.browser.picking = false;
                        self.screen = Screen::Inspect;
                    } else if !self.browser.filter.is_empty() {
                        self.browser.filter.clear();
                        self.refilter();
                    } else if self.current.is_some() {
                        self.screen = Screen::Inspect;
                    } else {
                        self.say("esc goes back; q quits");
                    }
                }
                Screen::Inspect => self.say("esc goes back; q quits"),
            }
        }
    }

    /// Moves the cursor and stops playback.
    fn set_step(&mut self, s: usize) {
        self.playback.playing = false;
        self.playback.anchor = None;
        self.move_to(s);
    }

    /// Moves the cursor (playback goes on).
    fn move_to(&mut self, s: usize) {
        self.playback.step = s.min(self.last_step());
        self.worker.generation.fetch_add(1, Ordering::Relaxed);
        self.request();
    }

    /// Shows entry `i` beside the open episode (the pair screen).
    fn pair_with(&mut self, i: usize) {
        self.browser.picking = false;
        if Some(i) == self.current {
            self.say("that is the open episode: pick another");
            self.screen = Screen::Inspect;
            return;
        }
        if self.entries.get(i).is_some_and(|e| e.layout.is_none()) {
            self.say("that episode has no attention to compare");
            self.screen = Screen::Inspect;
            return;
        }
        self.pair = Some(i);
        self.screen = Screen::Pair;
        // The picker's prompt is done with: say what is paired instead.
        if let Some(ep) = self.entries.get(i) {
            let name = ep
                .address
                .rsplit('/')
                .next()
                .unwrap_or(&ep.address)
                .to_string();
            self.say(format!("B: {name}, aligned by step with A; esc: back"));
        }
        if let Some(ep) = self.entries.get(i).cloned() {
            if !self.caches.contains_key(&ep.address) {
                self.caches
                    .insert(ep.address.clone(), EpisodeCache::default());
            }
        }
    }

    /// The paired episode.
    pub fn pair_episode(&self) -> Option<&Episode> {
        self.pair.and_then(|i| self.entries.get(i))
    }

    /// The state of a timeline of the paired episode.
    pub fn pair_timeline_state(&self, target: &str, params: Params) -> Option<&TimelineState> {
        let ep = self.pair_episode()?;
        self.caches
            .get(&ep.address)?
            .timelines
            .get(&(target.to_string(), params))
    }

    /// A heatmap of the paired episode (the current normalisation and rows).
    pub fn pair_heatmap(&self, target: &str, params: Params) -> Option<&Heatmap> {
        let ep = self.pair_episode()?;
        let rows = Rows::default_for(ep, self.choice.every_token);
        let key = ((target.to_string(), params), self.choice.norm, rows);
        self.caches.get(&ep.address)?.heatmaps.get(&key)
    }

    /// The shares of the paired episode.
    pub fn pair_shares(&self, target: &str, params: Params) -> Option<&ShareLines> {
        let ep = self.pair_episode()?;
        self.caches
            .get(&ep.address)?
            .shares
            .get(&(target.to_string(), params))
    }

    /// Opens entry `i` in the inspect screen.
    pub fn open(&mut self, i: usize) {
        if i >= self.entries.len() {
            return;
        }
        self.current = Some(i);
        self.screen = Screen::Inspect;
        self.playback.step = 0;
        self.playback.jump.clear();
        self.playback.playing = false;
        self.choice.compare_target = 0;
        self.choice.stack = 0;
        self.choice.attention = AttentionChoice::default();
        self.choice.overlay = false;
        let ep = self.entries[i].clone();
        if !self.caches.contains_key(&ep.address) {
            let cache = EpisodeCache {
                stamp: crate::episode::stamp(&ep.path),
                ..Default::default()
            };
            self.caches.insert(ep.address.clone(), cache);
            self.worker.send(Job::Series { ep });
        }
        self.request();
    }

    /// Recomputes the browser's visible rows.
    pub fn refilter(&mut self) {
        let needle = self.browser.filter.to_lowercase();
        let sf = self.browser.success;
        self.browser.visible = self
            .entries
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
        let n = self.browser.visible.len();
        self.browser.selected = self.browser.selected.min(n.saturating_sub(1));
    }

    /// What `s` saves now: the screen's target, parameters and attention choice.
    pub fn save_request(&self) -> Option<SaveRequest> {
        let ep = self.episode()?;
        let target = if self.screen == Screen::Compare {
            self.compare_target_name()
        } else {
            self.focused_target()
        };
        Some(SaveRequest {
            episode: ep.clone(),
            screen: self.screen,
            step: self.playback.step,
            target: target.filter(|t| !t.is_empty()),
            params: self.choice.params,
            norm: self.choice.norm,
            attention: AttentionChoice {
                layer: self.attention_layer() as i64,
                head: self.choice.attention.head,
            },
            cache: self.worker.cache.clone(),
        })
    }

    fn save(&mut self) {
        if self.saving.is_some() {
            self.say("still saving the last view: one save at a time");
            return;
        }
        let Some(req) = self.save_request() else {
            return;
        };
        // Off the UI thread: the app keeps drawing and stepping while the files are written.
        let (tx, rx) = std::sync::mpsc::channel();
        let saver = self.saver.clone();
        let spawned = std::thread::Builder::new()
            .name("attnscope-save".into())
            .spawn(move || {
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| saver.save(&req)))
                    .unwrap_or_else(|p| Err(SaveError::Panicked(super::worker::panic_message(p))));
                let _ = tx.send(r);
            });
        match spawned {
            Ok(_) => {
                self.saving = Some(rx);
                self.say(format!("saving step {} ...", self.playback.step));
            }
            Err(e) => self.say(format!("save failed: cannot start a thread: {e}")),
        }
    }

    /// Whether a save (`s`) is still writing its files.
    pub fn saving(&self) -> bool {
        self.saving.is_some()
    }

    /// Waits up to `timeout` for the save in flight (before quitting: its files are not cut
    /// off half written). `true` when none is left.
    pub fn wait_save(&mut self, timeout: Duration) -> bool {
        use std::sync::mpsc::RecvTimeoutError;
        let Some(rx) = &self.saving else {
            return true;
        };
        let answer = match rx.recv_timeout(timeout) {
            Ok(answer) => answer,
            Err(RecvTimeoutError::Timeout) => return false,
            Err(RecvTimeoutError::Disconnected) => Err(SaveError::Thread(STOPPED.into())),
        };
        self.update(Action::Saved(answer));
        true
    }

    /// The answer of the save in flight, if it came.
    fn poll_save(&self) -> Option<Result<String, SaveError>> {
        use std::sync::mpsc::TryRecvError;
        match self.saving.as_ref()?.try_recv() {
            Ok(answer) => Some(answer),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => Some(Err(SaveError::Thread(STOPPED.into()))),
        }
    }

    /// The save in flight has answered.
    fn save_done(&mut self, answer: Result<String, SaveError>) {
        self.saving = None;
        self.say(match answer {
            Ok(m) => format!("saved: {m}"),
            Err(e) => format!("save failed: {e}"),
        });
    }

    fn reload(&mut self) {
        let idx = match self.screen_shown() {
            Screen::Browser => self.browser.visible.get(self.browser.selected).copied(),
            _ => self.current,
        };
        let Some(idx) = idx else {
            self.say("nothing to reload");
            return;
        };
        let address = self.entries[idx].address.clone();
        let fresh = match self.opener.open(&address) {
            Ok(eps) => {
                let j = eps
                    .iter()
                    .position(|e| e.address == address)
                    .or(if eps.is_empty() { None } else { Some(0) });
                j.and_then(|j| eps.into_iter().nth(j))
            }
            Err(e) => {
                self.say(format!("reload failed: {e}"));
                return;
            }
        };
        let Some(ep) = fresh else {
            self.say(format!("reload: {address} holds no episode now"));
            return;
        };
        self.forget(&address);
        self.stale = false;
        self.entries[idx] = ep;
        self.refilter();
        if self.current == Some(idx) {
            self.playback.step = self.playback.step.min(self.last_step());
            let ep = self.entries[idx].clone();
            let cache = EpisodeCache {
                stamp: crate::episode::stamp(&ep.path),
                ..Default::default()
            };
            self.caches.insert(ep.address.clone(), cache);
            self.worker.send(Job::Series { ep });
        }
        self.say(format!("reloaded {address}"));
    }

    fn forget(&mut self, address: &str) {
        self.worker.cache.forget(address);
        self.worker.reloads.bump(address);
        self.caches.remove(address);
    }

    // ----- requests to the worker -----

    /// The timelines the current screen needs.
    pub fn needed_timelines(&self) -> Vec<(String, Params)> {
        let params = self.choice.params;
        match self.screen_shown() {
            Screen::Inspect => self
                .main_targets()
                .into_iter()
                .map(|t| (t, params))
                .collect(),
            Screen::Compare => match self.compare_target_name() {
                Some(t) => self
                    .episode()
                    .map(analysis::methods)
                    .unwrap_or_default()
                    .into_iter()
                    .map(|method| (t.clone(), Params { method, ..params }))
                    .collect(),
                None => Vec::new(),
            },
            _ => Vec::new(),
        }
    }

    /// Asks the worker for what the current screen needs and does not have.
    pub fn request(&mut self) {
        let Some(ep) = self.episode().cloned() else {
            return;
        };
        let screen = self.screen_shown();
        let step = self.playback.step;
        let needed = self.needed_timelines();
        let frames = self.frames_wanted(&ep);
        let cache = self.caches.entry(ep.address.clone()).or_default();
        let mut jobs = Vec::new();
        if ep.layout.is_some() {
            for (target, params) in needed {
                let key = (target.clone(), params);
                if let std::collections::hash_map::Entry::Vacant(v) = cache.timelines.entry(key) {
                    v.insert(TimelineState::Queued);
                    jobs.push(Job::Timeline {
                        ep: ep.clone(),
                        target,
                        params,
                    });
                }
            }
            if matches!(screen, Screen::Attention | Screen::Grid) {
                if let std::collections::hash_map::Entry::Vacant(v) = cache.maps.entry(step) {
                    v.insert(MapsState::Pending);
                    jobs.push(Job::StepMaps {
                        ep: ep.clone(),
                        step,
                    });
                }
                // Keep a few steps around the cursor.
                if cache.maps.len() > 24 {
                    cache.maps.retain(|&k, _| k + 8 >= step && k <= step + 8);
                }
            }
        }
        let gen = self.worker.generation.load(Ordering::Relaxed);
        for (key, overlay) in frames {
            if !cache.frames.contains_key(&key) {
                cache.frames.insert(key.clone(), FrameState::Pending);
                jobs.push(Job::Frame {
                    ep: ep.clone(),
                    key,
                    overlay,
                    generation: gen,
                });
            }
        }
        // Drop frames far from the cursor.
        if cache.frames.len() > 160 {
            cache.frames.retain(|k, v| {
                matches!(v, FrameState::Pending)
                    || (k.step + 4 >= step && k.step <= step + 2 * PREFETCH)
            });
        }
        // The paired episode's timelines of the same targets and parameters.
        if screen == Screen::Pair {
            if let Some(pair) = self.pair_episode().cloned() {
                let targets = analysis::main_targets(&pair);
                let params = self.choice.params;
                let pc = self.caches.entry(pair.address.clone()).or_default();
                for target in targets {
                    let key = (target.clone(), params);
                    if let std::collections::hash_map::Entry::Vacant(v) = pc.timelines.entry(key) {
                        v.insert(TimelineState::Queued);
                        jobs.push(Job::Timeline {
                            ep: pair.clone(),
                            target,
                            params,
                        });
                    }
                }
            }
        }
        for job in jobs {
            self.worker.send(job);
        }
    }

    /// The frames the inspect screen shows now and next (the cursor and [`PREFETCH`] ahead),
    /// with their overlays.
    fn frames_wanted(&self, ep: &Episode) -> Vec<(FrameKey, Option<OverlaySpec>)> {
        let mut out = Vec::new();
        if !self.has_picker || self.screen_shown() != Screen::Inspect || ep.cameras.is_empty() {
            return out;
        }
        let step = self.playback.step;
        let areas = self.areas();
        let overlay = self.overlay_spec();
        let id = overlay.as_ref().map(OverlaySpec::id).unwrap_or(0);
        for (camera, r) in &areas.cameras {
            if r.width == 0 || r.height == 0 {
                continue;
            }
            for s in step..(step + 1 + PREFETCH).min(ep.steps) {
                let key = FrameKey {
                    camera: camera.clone(),
                    step: s,
                    cols: r.width,
                    rows: r.height,
                    overlay: id,
                };
                out.push((key, overlay.clone()));
            }
        }
        out
    }

    /// An id for the overlay laid over the frames now: 0 where there is none.
    pub fn overlay_id(&self) -> u64 {
        self.overlay_spec().map(|o| o.id()).unwrap_or(0)
    }

    /// What the overlay lays over the frames now (`None` while it is off).
    pub fn overlay_source(&self) -> Option<views::OverlaySource> {
        if !self.choice.overlay {
            return None;
        }
        let all = views::overlay::sources(self.episode()?);
        (!all.is_empty()).then(|| all[self.choice.overlay_source % all.len()])
    }

    /// What the frame jobs lay over the frames now: the focused target's overlay of the chosen
    /// source and scale, which the worker computes per camera and step through
    /// [`views::frame_overlay`] (the figures' function). `None` while the overlay is off, and
    /// for patch tokens until the target's timeline is ready.
    pub fn overlay_spec(&self) -> Option<OverlaySpec> {
        let source = self.overlay_source()?;
        let target = self.focused_target()?;
        let timeline = self.ready_timeline(&target).cloned();
        if source == views::OverlaySource::Patches && timeline.is_none() {
            return None;
        }
        Some(OverlaySpec {
            source,
            scale: self.choice.overlay_scale,
            target,
            timeline,
            ramp: self.theme.ramp.clone(),
        })
    }

    // ----- results -----

    /// Takes in whatever the worker and the saver have finished, as actions
    /// ([`Action::Done`], [`Action::Saved`]). Returns whether anything changed.
    pub fn pump(&mut self) -> bool {
        let mut changed = false;
        if let Some(answer) = self.poll_save() {
            self.update(Action::Saved(answer));
            changed = true;
        }
        while let Some(d) = self.worker.try_recv() {
            self.update(Action::Done(Answer::new(d)));
            changed = true;
        }
        changed
    }

    /// Waits until the worker has answered every job (tests, benchmarks), up to `timeout`.
    pub fn settle(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            self.pump();
            if self.pending_jobs() == 0 {
                return true;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            if let Some(d) = self
                .worker
                .recv_timeout(left.min(Duration::from_millis(50)))
            {
                self.update(Action::Done(Answer::new(d)));
            }
        }
    }

    fn accept(&mut self, d: Done) {
        let address = d.address().to_string();
        let Some(ep) = self.entries.iter().find(|e| e.address == address).cloned() else {
            return;
        };
        let Some(cache) = self.caches.get_mut(&address) else {
            return;
        };
        let mut again = false;
        match d {
            Done::Progress {
                key, done, total, ..
            } => {
                if let Some(s) = cache.timelines.get_mut(&key) {
                    if !matches!(s, TimelineState::Ready(_) | TimelineState::Failed(_)) {
                        *s = TimelineState::Computing { done, total };
                    }
                }
            }
            Done::Timeline { key, result, .. } => match result {
                Ok(timeline) => {
                    derive(&ep, cache, &key, &timeline);
                    cache.timelines.insert(key, TimelineState::Ready(timeline));
                    again = self.choice.overlay;
                }
                Err(e) => {
                    cache.timelines.insert(key, TimelineState::Failed(e));
                }
            },
            Done::Series {
                series,
                errors,
                faith,
                ..
            } => {
                cache.series = SeriesState::Ready { series, errors };
                // Shares already derived gain their FiLM line.
                for ((target, _), lines) in cache.shares.iter_mut() {
                    if lines.film.is_none() {
                        lines.film = faith
                            .film(target)
                            .filter(|f| f.len() == lines.values.nrows())
                            .map(<[f64]>::to_vec);
                    }
                }
                cache.faith = Some(faith);
            }
            Done::StepMaps { step, result, .. } => {
                let state = match result {
                    Ok(m) => MapsState::Ready(m),
                    Err(e) => MapsState::Failed(e),
                };
                cache.maps.insert(step, state);
            }
            Done::Frame { key, result, .. } => match result {
                None => {
                    cache.frames.remove(&key);
                    // Still wanted? Ask again.
                    let step = self.playback.step;
                    again = key.step >= step && key.step <= step + PREFETCH;
                }
                Some(Ok(p)) => {
                    cache.frames.insert(key, FrameState::Ready(p));
                }
                Some(Err(e)) => {
                    cache.frames.insert(key, FrameState::Failed(e));
                }
            },
            Done::Skipped { .. } => {}
        }
        if again {
            self.request();
        }
    }
}

/// Heatmaps and shares of a fresh timeline, for both normalisations and kinds of rows, so that
/// drawing only looks up.
fn derive(ep: &Episode, cache: &mut EpisodeCache, key: &TimelineKey, timeline: &Timeline) {
    for norm in Normalisation::ALL {
        for rows in [Rows::Tokens, Rows::Groups] {
            cache.heatmaps.insert(
                (key.clone(), norm, rows),
                Heatmap::new(ep, timeline, norm, rows),
            );
        }
    }
    if let Some(lines) = ShareLines::new(ep, timeline) {
        let film = cache
            .faith
            .as_ref()
            .and_then(|f| f.film(&key.0))
            .map(<[f64]>::to_vec);
        cache.shares.insert(key.clone(), lines.with_film(film));
    }
}

/// The next (or previous) of `all` after `x`, round.
fn cycle<T: Copy + PartialEq>(all: &[T], x: T, forward: bool) -> T {
    let n = all.len();
    let i = all.iter().position(|m| *m == x).unwrap_or(0);
    if forward {
        all[(i + 1) % n]
    } else {
        all[(i + n - 1) % n]
    }
}
