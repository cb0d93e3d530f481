//! The app's state and `update(action)`: everything that changes lives here, apart from
//! drawing. Input becomes an [`Action`] through the keymap, results of the worker threads come
//! in through [`App::pump`], and drawing ([`super::draw`]) only reads.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossterm::event::{KeyCode, KeyEvent, KeyModifiers, MouseButton, MouseEvent, MouseEventKind};
use ndarray::Array2;
use ratatui::layout::Rect;
use ratatui_image::picker::Picker;
use ratatui_image::protocol::Protocol;

use super::action::Action;
use super::keymap::{Component, Keymap};
use super::layout::{self, Areas};
use super::theme::Theme;
use super::widgets::heatmap::{self, ColMode};
use super::worker::{Done, FrameKey, Job, Overlay, StepMaps, TlKey, Worker};
use super::{Opener, SaveRequest, Saver};
use crate::analysis::{self, Normalisation, Shares, Timeline};
use crate::episode::{Episode, Series};
use crate::relevancy::{Heads, Method, Params};

/// The screens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum View {
    Browser,
    Inspect,
    Compare,
    Attention,
    Grid,
}

impl View {
    pub fn name(self) -> &'static str {
        match self {
            View::Browser => "browser",
            View::Inspect => "inspect",
            View::Compare => "compare",
            View::Attention => "attention",
            View::Grid => "grid",
        }
    }
}

/// The panels of the inspect view, in focus order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Panel {
    HeatA,
    HeatB,
    Modality,
    Camera,
    Meta,
    Series,
    Timeline,
}

impl Panel {
    pub const ORDER: [Panel; 7] = [
        Panel::HeatA,
        Panel::HeatB,
        Panel::Modality,
        Panel::Camera,
        Panel::Meta,
        Panel::Series,
        Panel::Timeline,
    ];
}

/// Success filter of the browser.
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
}

/// Where a timeline stands.
#[derive(Debug, Clone)]
pub enum TlState {
    Queued,
    Computing { done: usize, total: usize },
    Ready(Arc<Timeline>),
    Failed(String),
}

/// What a heatmap shows, derived once when its timeline arrives.
#[derive(Debug, Clone)]
pub struct HeatData {
    /// Row labels (tokens or groups).
    pub labels: Vec<String>,
    /// Whether a row is the readout token (zero by construction).
    pub readout_row: Vec<bool>,
    /// [T, R] in [0, 1]; NaN marks an invalid step.
    pub values: Array2<f64>,
    /// The numeric range the colour scale stands for.
    pub range: (f64, f64),
    pub grouped: bool,
    pub invalid: usize,
    /// Valid tokens per step where it varies: cells of rows at or past it are padding.
    pub n_tokens: Option<Vec<usize>>,
}

/// A frame's state.
#[derive(Clone)]
pub enum FrameState {
    Pending,
    Ready(Arc<Protocol>),
    Failed(String),
}

impl std::fmt::Debug for FrameState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameState::Pending => f.write_str("Pending"),
            FrameState::Ready(_) => f.write_str("Ready"),
            FrameState::Failed(e) => write!(f, "Failed({e:?})"),
        }
    }
}

/// One step's attention maps.
#[derive(Debug, Clone)]
pub enum MapsState {
    Pending,
    Ready(Arc<StepMaps>),
    Failed(String),
}

/// Browser state.
#[derive(Debug, Clone)]
pub struct BrowserState {
    pub selected: usize,
    pub filter: String,
    pub editing: bool,
    pub success: SuccessFilter,
    /// Indices into the entries that pass the filters.
    pub visible: Vec<usize>,
}

/// Playback rates, steps per second.
pub const RATES: [f64; 7] = [1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0];

/// How many steps ahead of the cursor frames are decoded.
pub const PREFETCH: usize = 6;

/// Below this the app says the terminal is too small.
pub const MIN_SIZE: (u16, u16) = (80, 24);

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
}

/// The app.
pub struct App {
    pub entries: Vec<Episode>,
    pub current: Option<usize>,
    pub view: View,
    pub help: bool,
    pub help_scroll: u16,
    pub focus: Panel,
    pub step: usize,
    pub jump: String,
    pub playing: bool,
    pub rate: usize,
    pub params: Params,
    pub norm: Normalisation,
    pub col_mode: ColMode,
    pub expanded: bool,
    pub overlay: bool,
    pub compare_target: usize,
    pub attn_layer: usize,
    /// `None`: the head mean.
    pub attn_head: Option<usize>,
    pub browser: BrowserState,
    pub status: Option<String>,
    pub area: Rect,
    pub theme: Theme,
    pub keymap: Keymap,
    pub graphics: String,
    pub should_quit: bool,
    pub timelines: HashMap<TlKey, TlState>,
    pub heat: HashMap<(TlKey, Normalisation, bool), HeatData>,
    pub shares: HashMap<TlKey, Shares>,
    pub series: HashMap<String, Vec<Series>>,
    pub series_errors: HashMap<String, Vec<String>>,
    pub maps: HashMap<(String, usize), MapsState>,
    pub frames: HashMap<FrameKey, FrameState>,
    worker: Worker,
    opener: Box<dyn Opener>,
    saver: std::sync::Arc<dyn Saver>,
    /// The save in flight (`s`): its answer, from the saving thread.
    saving: Option<std::sync::mpsc::Receiver<anyhow::Result<String>>>,
    play_anchor: Option<(Instant, usize)>,
    status_at: Option<Instant>,
    has_picker: bool,
}

impl App {
    /// An app over `entries`: one entry opens straight into it, more start in the browser.
    pub fn new(entries: Vec<Episode>, cfg: AppConfig, area: Rect) -> App {
        let has_picker = cfg.picker.is_some();
        let worker = Worker::start(cfg.picker);
        let single = entries.len() == 1;
        let mut app = App {
            entries,
            current: None,
            view: View::Browser,
            help: false,
            help_scroll: 0,
            focus: Panel::HeatA,
            step: 0,
            jump: String::new(),
            playing: false,
            rate: 3,
            params: Params::default(),
            norm: Normalisation::PerStep,
            col_mode: ColMode::Scroll,
            expanded: false,
            overlay: false,
            compare_target: 0,
            attn_layer: 0,
            attn_head: None,
            browser: BrowserState {
                selected: 0,
                filter: String::new(),
                editing: false,
                success: SuccessFilter::All,
                visible: vec![],
            },
            status: None,
            area,
            theme: cfg.theme,
            keymap: cfg.keymap,
            graphics: cfg.graphics,
            should_quit: false,
            timelines: HashMap::new(),
            heat: HashMap::new(),
            shares: HashMap::new(),
            series: HashMap::new(),
            series_errors: HashMap::new(),
            maps: HashMap::new(),
            frames: HashMap::new(),
            worker,
            opener: cfg.opener,
            saver: std::sync::Arc::from(cfg.saver),
            saving: None,
            play_anchor: None,
            status_at: None,
            has_picker,
        };
        app.refilter();
        if single {
            app.open(0);
        }
        app
    }

    // ----- what is open -----

    pub fn episode(&self) -> Option<&Episode> {
        self.current.and_then(|i| self.entries.get(i))
    }

    /// The last valid step (0 for an empty episode).
    pub fn last_step(&self) -> usize {
        self.episode()
            .map(|e| e.steps.saturating_sub(1))
            .unwrap_or(0)
    }

    /// The names of the two main targets (fewer where the episode has fewer). Methods without
    /// gradients need no target: an episode without targets still shows one map.
    pub fn main_targets(&self) -> Vec<String> {
        match self.episode() {
            Some(ep) if ep.layout.is_some() => {
                let t: Vec<String> = ep.targets.iter().take(2).map(|t| t.name.clone()).collect();
                if t.is_empty() {
                    vec![String::new()]
                } else {
                    t
                }
            }
            _ => vec![],
        }
    }

    pub fn compare_target_name(&self) -> Option<String> {
        let t = self.main_targets();
        if t.is_empty() {
            None
        } else {
            Some(t[self.compare_target % t.len()].clone())
        }
    }

    pub fn tl_key(&self, target: &str, params: Params) -> Option<TlKey> {
        self.episode()
            .map(|ep| (ep.address.clone(), target.to_string(), params))
    }

    /// The state of a timeline.
    pub fn timeline_state(&self, target: &str, params: Params) -> Option<&TlState> {
        self.tl_key(target, params)
            .and_then(|k| self.timelines.get(&k))
    }

    /// The derived heatmap of a timeline, for the current normalisation and grouping.
    pub fn heat_data(&self, target: &str, params: Params) -> Option<&HeatData> {
        let k = self.tl_key(target, params)?;
        self.heat.get(&(k, self.norm, self.expanded))
    }

    pub fn shares_of(&self, target: &str, params: Params) -> Option<&Shares> {
        let k = self.tl_key(target, params)?;
        self.shares.get(&k)
    }

    pub fn series_of(&self, name: &str) -> Option<&Series> {
        let ep = self.episode()?;
        self.series
            .get(&ep.address)?
            .iter()
            .find(|s| s.info.name == name)
    }

    pub fn step_maps(&self) -> Option<&MapsState> {
        let ep = self.episode()?;
        self.maps.get(&(ep.address.clone(), self.step))
    }

    /// The state of a frame at the size the layout gives it.
    pub fn frame_state(&self, camera: &str, cols: u16, rows: u16) -> Option<&FrameState> {
        let ep = self.episode()?;
        let key = FrameKey {
            address: ep.address.clone(),
            camera: camera.to_string(),
            step: self.step,
            cols,
            rows,
            overlay: self.overlay_id(camera, self.step),
        };
        self.frames.get(&key)
    }

    pub fn has_graphics(&self) -> bool {
        self.has_picker
    }

    pub fn areas(&self) -> Areas {
        layout::compute(self, self.area)
    }

    /// The components whose keys work now, in lookup order.
    pub fn active_components(&self) -> Vec<Component> {
        if self.help {
            return vec![Component::Help, Component::Global];
        }
        match self.view {
            View::Browser => vec![Component::Browser, Component::Global],
            View::Inspect => vec![
                Component::Timeline,
                Component::Relevancy,
                Component::Camera,
                Component::Global,
            ],
            View::Compare => vec![Component::Timeline, Component::Relevancy, Component::Global],
            View::Attention | View::Grid => {
                vec![Component::Attention, Component::Timeline, Component::Global]
            }
        }
    }

    pub fn playing_rate(&self) -> f64 {
        RATES[self.rate.min(RATES.len() - 1)]
    }

    pub fn pending_jobs(&self) -> usize {
        self.worker.pending() + self.saving.is_some() as usize
    }

    // ----- input -----

    /// A key press: text entry first (filter, digits), then the keymap.
    pub fn on_key(&mut self, ev: KeyEvent) {
        if ev.modifiers.contains(KeyModifiers::CONTROL) && ev.code == KeyCode::Char('c') {
            self.should_quit = true;
            return;
        }
        if self.view == View::Browser && self.browser.editing && !self.help {
            match ev.code {
                KeyCode::Enter | KeyCode::Esc => self.browser.editing = false,
                KeyCode::Backspace => {
                    self.browser.filter.pop();
                    self.refilter();
                }
                KeyCode::Char(c) if !ev.modifiers.contains(KeyModifiers::CONTROL) => {
                    self.browser.filter.push(c);
                    self.refilter();
                }
                _ => {}
            }
            return;
        }
        let timeline_active = self.active_components().contains(&Component::Timeline);
        if timeline_active {
            if let KeyCode::Char(c) = ev.code {
                if c.is_ascii_digit() && ev.modifiers & !KeyModifiers::SHIFT == KeyModifiers::NONE {
                    if self.jump.len() < 9 {
                        self.jump.push(c);
                    }
                    return;
                }
            }
            if !self.jump.is_empty() {
                match ev.code {
                    KeyCode::Enter => {
                        let target = self.jump.parse::<usize>().unwrap_or(0);
                        self.jump.clear();
                        self.set_step(target);
                        return;
                    }
                    KeyCode::Backspace => {
                        self.jump.pop();
                        return;
                    }
                    KeyCode::Esc => {
                        self.jump.clear();
                        return;
                    }
                    _ => self.jump.clear(),
                }
            }
        }
        let active = self.active_components();
        if let Some(a) = self.keymap.lookup(&active, &ev) {
            self.update(a);
        } else if self.view == View::Grid && ev.code == KeyCode::Enter {
            self.update(Action::Attention);
        }
    }

    /// A mouse event: clicks on the timeline, heatmap columns, browser rows and panels.
    pub fn on_mouse(&mut self, ev: MouseEvent) {
        let (x, y) = (ev.column, ev.row);
        match ev.kind {
            MouseEventKind::Down(MouseButton::Left) | MouseEventKind::Drag(MouseButton::Left) => {
                let areas = self.areas();
                let hit = |r: Rect| x >= r.x && x < r.right() && y >= r.y && y < r.bottom();
                if let Some(r) = areas.timeline {
                    if hit(r) {
                        let steps = self.episode().map(|e| e.steps).unwrap_or(0);
                        if let Some(s) = super::widgets::timeline::step_at(r, steps, x) {
                            self.set_step(s);
                        }
                        self.focus = Panel::Timeline;
                        return;
                    }
                }
                for (panel, r) in &areas.heatmaps {
                    if hit(*r) {
                        let steps = self.episode().map(|e| e.steps).unwrap_or(0);
                        let inner = heatmap::grid_rect(*r);
                        if let Some(s) = heatmap::step_at(inner, steps, self.step, self.col_mode, x)
                        {
                            self.set_step(s);
                        }
                        if let Some(p) = panel {
                            self.focus = *p;
                        }
                        return;
                    }
                }
                if let Some(r) = areas.browser {
                    if hit(r) && y >= r.y + 2 {
                        let first = super::widgets::browser::first_row(
                            r,
                            self.browser.selected,
                            self.browser.visible.len(),
                        );
                        let i = first + (y - r.y - 2) as usize;
                        if i < self.browser.visible.len() {
                            self.browser.selected = i;
                        }
                        return;
                    }
                }
                for (panel, r) in &areas.panels {
                    if hit(*r) {
                        self.focus = *panel;
                        return;
                    }
                }
            }
            MouseEventKind::ScrollUp => self.update(if self.view == View::Browser {
                Action::Up
            } else {
                Action::StepPrev
            }),
            MouseEventKind::ScrollDown => self.update(if self.view == View::Browser {
                Action::Down
            } else {
                Action::StepNext
            }),
            _ => {}
        }
    }

    pub fn on_resize(&mut self, w: u16, h: u16) {
        self.area = Rect::new(0, 0, w, h);
        self.request();
    }

    /// Playback and status expiry; call often with the current time.
    pub fn tick(&mut self, now: Instant) {
        if let Some(at) = self.status_at {
            if now.duration_since(at) > Duration::from_secs(6) {
                self.status = None;
                self.status_at = None;
            }
        }
        if self.playing {
            let (t0, s0) = *self.play_anchor.get_or_insert((now, self.step));
            let adv = (now.duration_since(t0).as_secs_f64() * self.playing_rate()) as usize;
            let target = (s0 + adv).min(self.last_step());
            if target != self.step {
                self.set_step_keep_playing(target);
            }
            if target >= self.last_step() {
                self.playing = false;
                self.play_anchor = None;
            }
        }
    }

    /// How long the event loop may sleep.
    pub fn idle_timeout(&self) -> Duration {
        if self.playing {
            Duration::from_millis((1000.0 / self.playing_rate()).clamp(10.0, 100.0) as u64)
        } else if self.pending_jobs() > 0 {
            Duration::from_millis(30)
        } else {
            Duration::from_millis(250)
        }
    }

    /// Puts `msg` on the status line.
    pub(crate) fn say(&mut self, msg: impl Into<String>) {
        self.status = Some(msg.into());
        self.status_at = Some(Instant::now());
    }

    // ----- update -----

    /// Applies one action.
    pub fn update(&mut self, action: Action) {
        use Action as A;
        match action {
            A::Quit => self.should_quit = true,
            A::Back => {
                if self.help {
                    self.help = false;
                } else if !self.jump.is_empty() {
                    self.jump.clear();
                } else {
                    match self.view {
                        View::Compare | View::Attention | View::Grid => self.view = View::Inspect,
                        View::Browser => {
                            if !self.browser.filter.is_empty() {
                                self.browser.filter.clear();
                                self.refilter();
                            } else if self.current.is_some() {
                                self.view = View::Inspect;
                            } else {
                                self.should_quit = true;
                            }
                        }
                        View::Inspect => self.should_quit = true,
                    }
                }
            }
            A::Help => {
                self.help = !self.help;
                self.help_scroll = 0;
            }
            A::ScrollUp => self.help_scroll = self.help_scroll.saturating_sub(1),
            A::ScrollDown => self.help_scroll = self.help_scroll.saturating_add(1).min(500),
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
            A::Browser => {
                self.view = View::Browser;
                self.help = false;
            }
            A::Compare | A::Attention | A::Grid => {
                if self.episode().is_none() {
                    self.say("open an episode first (enter in the browser)");
                } else if self.episode().is_some_and(|e| e.layout.is_none()) {
                    self.say("this episode has no attention to show");
                } else {
                    self.view = match action {
                        A::Compare => View::Compare,
                        A::Attention => View::Attention,
                        _ => View::Grid,
                    };
                }
            }
            A::StepPrev => self.set_step(self.step.saturating_sub(1)),
            A::StepNext => self.set_step(self.step.saturating_add(1)),
            A::StepBack10 => self.set_step(self.step.saturating_sub(10)),
            A::StepForward10 => self.set_step(self.step.saturating_add(10)),
            A::First => self.set_step(0),
            A::Last => self.set_step(self.last_step()),
            A::PlayPause => {
                if self.episode().is_some() {
                    self.playing = !self.playing;
                    if self.playing && self.step >= self.last_step() {
                        self.set_step(0);
                        self.playing = true;
                    }
                    self.play_anchor = None;
                }
            }
            A::Faster => {
                self.rate = (self.rate + 1).min(RATES.len() - 1);
                self.play_anchor = None;
            }
            A::Slower => {
                self.rate = self.rate.saturating_sub(1);
                self.play_anchor = None;
            }
            A::MethodNext | A::MethodPrev => {
                let all = Method::ALL;
                let i = all
                    .iter()
                    .position(|m| *m == self.params.method)
                    .unwrap_or(0);
                let n = all.len();
                self.params.method = if action == A::MethodNext {
                    all[(i + 1) % n]
                } else {
                    all[(i + n - 1) % n]
                };
            }
            A::HeadsNext => {
                let all = Heads::ALL;
                let i = all
                    .iter()
                    .position(|m| *m == self.params.heads)
                    .unwrap_or(0);
                self.params.heads = all[(i + 1) % all.len()];
            }
            A::NormToggle => {
                self.norm = match self.norm {
                    Normalisation::PerStep => Normalisation::PerEpisode,
                    Normalisation::PerEpisode => Normalisation::PerStep,
                }
            }
            A::BinToggle => {
                self.col_mode = match self.col_mode {
                    ColMode::Scroll => ColMode::Bin,
                    ColMode::Bin => ColMode::Scroll,
                }
            }
            A::ExpandToggle => self.expanded = !self.expanded,
            A::TargetNext => {
                let n = self.main_targets().len().max(1);
                self.compare_target = (self.compare_target + 1) % n;
            }
            A::OverlayToggle => {
                let has_patches = self
                    .episode()
                    .and_then(|e| e.tokens.as_ref())
                    .is_some_and(|t| t.patch.iter().any(|p| p.is_some()));
                if has_patches {
                    self.overlay = !self.overlay;
                } else {
                    self.say(
                        "no image-patch tokens in this episode: nothing to lay over the frames",
                    );
                }
            }
            A::LayerPrev => self.attn_layer = self.attn_layer.saturating_sub(1),
            A::LayerNext => {
                let l = self
                    .episode()
                    .and_then(|e| e.layout)
                    .map(|l| l.layers())
                    .unwrap_or(1);
                self.attn_layer = (self.attn_layer + 1).min(l.saturating_sub(1));
            }
            A::HeadPrev | A::HeadNext => {
                let h = self
                    .episode()
                    .and_then(|e| e.layout)
                    .map(|l| l.heads())
                    .unwrap_or(0);
                // The cycle: mean, 0, 1, ..., H-1, mean.
                let pos = self.attn_head.map(|x| x + 1).unwrap_or(0);
                let n = h + 1;
                let next = if action == A::HeadNext {
                    (pos + 1) % n
                } else {
                    (pos + n - 1) % n
                };
                self.attn_head = if next == 0 { None } else { Some(next - 1) };
            }
            A::Up => self.browser.selected = self.browser.selected.saturating_sub(1),
            A::Down => {
                let n = self.browser.visible.len();
                if n > 0 {
                    self.browser.selected = (self.browser.selected + 1).min(n - 1);
                }
            }
            A::Open => {
                if let Some(&i) = self.browser.visible.get(self.browser.selected) {
                    self.open(i);
                }
            }
            A::Filter => self.browser.editing = true,
            A::SuccessFilter => {
                self.browser.success = match self.browser.success {
                    SuccessFilter::All => SuccessFilter::Success,
                    SuccessFilter::Success => SuccessFilter::Failure,
                    SuccessFilter::Failure => SuccessFilter::All,
                };
                self.refilter();
            }
        }
        self.request();
    }

    fn set_step(&mut self, s: usize) {
        self.playing = false;
        self.play_anchor = None;
        self.set_step_keep_playing(s);
    }

    fn set_step_keep_playing(&mut self, s: usize) {
        self.step = s.min(self.last_step());
        self.worker.generation.fetch_add(1, Ordering::Relaxed);
        self.request();
    }

    /// Opens entry `i` in the inspect view.
    pub fn open(&mut self, i: usize) {
        if i >= self.entries.len() {
            return;
        }
        self.current = Some(i);
        self.view = View::Inspect;
        self.step = 0;
        self.jump.clear();
        self.playing = false;
        self.compare_target = 0;
        self.attn_layer = 0;
        self.attn_head = None;
        self.overlay = false;
        let ep = self.entries[i].clone();
        if !self.series.contains_key(&ep.address) {
            self.series.insert(ep.address.clone(), Vec::new());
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

    fn save(&mut self) {
        let Some(ep) = self.episode() else {
            self.say("nothing to save: open an episode first");
            return;
        };
        let targets = self.main_targets();
        let target = if self.view == View::Compare {
            self.compare_target_name()
        } else {
            targets.first().cloned()
        };
        if self.saving.is_some() {
            self.say("still saving the last view: one save at a time");
            return;
        }
        let req = SaveRequest {
            episode: ep.clone(),
            view: self.view,
            step: self.step,
            target,
            params: self.params,
            norm: self.norm,
            layer: self.attn_layer,
            head: self.attn_head,
            cache: self.worker.cache.clone(),
        };
        // Off the UI thread: the app keeps drawing and stepping while the files are written.
        let (tx, rx) = std::sync::mpsc::channel();
        let saver = self.saver.clone();
        // The name's prefix keeps the panic hook from restoring the terminal over a saver bug;
        // the panic comes back here as an error instead.
        let spawned = std::thread::Builder::new()
            .name(format!("{}save", super::worker::THREAD_PREFIX))
            .spawn(move || {
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| saver.save(&req)))
                    .unwrap_or_else(|p| {
                        Err(anyhow::anyhow!("{}", super::worker::panic_message(p)))
                    });
                let _ = tx.send(r);
            });
        match spawned {
            Ok(_) => {
                self.saving = Some(rx);
                self.say(format!("saving step {} ...", self.step));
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
        match rx.recv_timeout(timeout) {
            Ok(answer) => self.save_done(Some(answer)),
            Err(RecvTimeoutError::Timeout) => return false,
            Err(RecvTimeoutError::Disconnected) => self.save_done(None),
        }
        true
    }

    /// The answer of the save in flight, if it came: `true` when the status changed.
    fn poll_save(&mut self) -> bool {
        use std::sync::mpsc::TryRecvError;
        let Some(rx) = &self.saving else {
            return false;
        };
        match rx.try_recv() {
            Ok(answer) => self.save_done(Some(answer)),
            Err(TryRecvError::Empty) => return false,
            Err(TryRecvError::Disconnected) => self.save_done(None),
        }
        true
    }

    /// The save in flight has answered (`None`: its thread stopped without a word).
    fn save_done(&mut self, answer: Option<anyhow::Result<String>>) {
        self.saving = None;
        self.say(match answer {
            Some(Ok(m)) => format!("saved: {m}"),
            Some(Err(e)) => format!("save failed: {e:#}"),
            None => "save failed: the saving thread stopped".into(),
        });
    }

    fn reload(&mut self) {
        let idx = match self.view {
            View::Browser => self.browser.visible.get(self.browser.selected).copied(),
            _ => self.current,
        };
        let Some(idx) = idx else {
            self.say("nothing to reload");
            return;
        };
        let address = self.entries[idx].address.clone();
        match self.opener.open(&address) {
            Ok(eps) => {
                let fresh = eps
                    .iter()
                    .position(|e| e.address == address)
                    .or(if eps.is_empty() { None } else { Some(0) });
                match fresh {
                    Some(j) => {
                        let ep = eps.into_iter().nth(j);
                        if let Some(ep) = ep {
                            self.forget(&address);
                            self.entries[idx] = ep;
                            self.refilter();
                            if self.current == Some(idx) {
                                self.step = self.step.min(self.last_step());
                                let ep = self.entries[idx].clone();
                                self.series.insert(ep.address.clone(), Vec::new());
                                self.worker.send(Job::Series { ep });
                            }
                            self.say(format!("reloaded {address}"));
                        }
                    }
                    None => self.say(format!("reload: {address} holds no episode now")),
                }
            }
            Err(e) => self.say(format!("reload failed: {e:#}")),
        }
    }

    fn forget(&mut self, address: &str) {
        self.worker.cache.forget(address);
        self.worker.reloads.bump(address);
        self.timelines.retain(|k, _| k.0 != address);
        self.heat.retain(|k, _| k.0 .0 != address);
        self.shares.retain(|k, _| k.0 != address);
        self.series.remove(address);
        self.series_errors.remove(address);
        self.maps.retain(|k, _| k.0 != address);
        self.frames.retain(|k, _| k.address != address);
    }

    // ----- requests to the worker -----

    /// The timelines the current view needs.
    pub fn needed_timelines(&self) -> Vec<(String, Params)> {
        let mut out = Vec::new();
        match self.view {
            View::Inspect => {
                for t in self.main_targets() {
                    out.push((t, self.params));
                }
            }
            View::Compare => {
                if let Some(t) = self.compare_target_name() {
                    for m in Method::ALL {
                        out.push((
                            t.clone(),
                            Params {
                                method: m,
                                ..self.params
                            },
                        ));
                    }
                }
            }
            _ => {}
        }
        out
    }

    /// Asks the worker for what the current view needs and does not have.
    pub fn request(&mut self) {
        let Some(ep) = self.episode().cloned() else {
            return;
        };
        if ep.layout.is_some() {
            for (target, params) in self.needed_timelines() {
                let key = (ep.address.clone(), target.clone(), params);
                if let std::collections::hash_map::Entry::Vacant(v) = self.timelines.entry(key) {
                    v.insert(TlState::Queued);
                    self.worker.send(Job::Timeline {
                        ep: ep.clone(),
                        target,
                        params,
                    });
                }
            }
            if matches!(self.view, View::Attention | View::Grid) {
                let key = (ep.address.clone(), self.step);
                if let std::collections::hash_map::Entry::Vacant(v) = self.maps.entry(key) {
                    v.insert(MapsState::Pending);
                    self.worker.send(Job::StepMaps {
                        ep: ep.clone(),
                        step: self.step,
                    });
                }
                // Keep a few steps around the cursor.
                let step = self.step;
                let addr = ep.address.clone();
                if self.maps.len() > 24 {
                    self.maps
                        .retain(|k, _| k.0 != addr || k.1 + 8 >= step && k.1 <= step + 8);
                }
            }
        }
        if self.has_picker && matches!(self.view, View::Inspect) && !ep.cameras.is_empty() {
            let areas = self.areas();
            let gen = self.worker.generation.load(Ordering::Relaxed);
            let steps: Vec<usize> = (self.step..(self.step + 1 + PREFETCH).min(ep.steps)).collect();
            for (camera, r) in &areas.cameras {
                if r.width == 0 || r.height == 0 {
                    continue;
                }
                for &s in &steps {
                    let overlay_id = self.overlay_id(camera, s);
                    let key = FrameKey {
                        address: ep.address.clone(),
                        camera: camera.clone(),
                        step: s,
                        cols: r.width,
                        rows: r.height,
                        overlay: overlay_id,
                    };
                    if !self.frames.contains_key(&key) {
                        let overlay = if overlay_id != 0 {
                            self.overlay_for(camera, s)
                        } else {
                            None
                        };
                        self.frames.insert(key.clone(), FrameState::Pending);
                        self.worker.send(Job::Frame {
                            ep: ep.clone(),
                            key,
                            overlay,
                            generation: gen,
                        });
                    }
                }
            }
            // Drop frames far from the cursor.
            if self.frames.len() > 160 {
                let step = self.step;
                self.frames.retain(|k, v| {
                    matches!(v, FrameState::Pending)
                        || (k.step + 4 >= step && k.step <= step + 2 * PREFETCH)
                });
            }
        }
    }

    /// An id for the overlay of a camera at a step: 0 where there is none.
    pub fn overlay_id(&self, camera: &str, step: usize) -> u64 {
        if !self.overlay {
            return 0;
        }
        match self.overlay_for(camera, step) {
            None => 0,
            Some(ov) => {
                use std::hash::{Hash, Hasher};
                let mut h = std::collections::hash_map::DefaultHasher::new();
                ov.grid.hash(&mut h);
                for (rc, rgb, a) in &ov.cells {
                    rc.hash(&mut h);
                    rgb.hash(&mut h);
                    a.to_bits().hash(&mut h);
                }
                h.finish() | 1
            }
        }
    }

    /// The patch relevancy of the first main target at a step, for one camera.
    pub fn overlay_for(&self, camera: &str, step: usize) -> Option<Overlay> {
        let ep = self.episode()?;
        let tokens = ep.tokens.as_ref()?;
        let grid = tokens.patch_grid?;
        let target = self.main_targets().into_iter().next()?;
        let key = self.tl_key(&target, self.params)?;
        let TlState::Ready(tl) = self.timelines.get(&key)? else {
            return None;
        };
        let (norm, _) = analysis::normalised(tl, Normalisation::PerStep);
        if step >= norm.nrows() {
            return None;
        }
        let row = norm.row(step);
        let mut cells = Vec::new();
        for i in 0..tokens.len().min(row.len()) {
            if tokens.camera[i] == camera {
                if let Some(rc) = tokens.patch[i] {
                    let v = row[i];
                    if v.is_finite() {
                        let rgb = self.theme.ramp_rgb(v).unwrap_or((255, 64, 0));
                        cells.push((rc, rgb, (0.15 + 0.6 * v) as f32));
                    }
                }
            }
        }
        if cells.is_empty() {
            None
        } else {
            Some(Overlay { grid, cells })
        }
    }

    // ----- results -----

    /// Takes in whatever the worker has finished. Returns whether anything changed.
    pub fn pump(&mut self) -> bool {
        let mut changed = self.poll_save();
        while let Some(d) = self.worker.try_recv() {
            self.accept(d);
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
                self.accept(d);
            }
        }
    }

    fn accept(&mut self, d: Done) {
        match d {
            Done::Progress { key, done, total } => {
                if let Some(s) = self.timelines.get_mut(&key) {
                    if !matches!(s, TlState::Ready(_) | TlState::Failed(_)) {
                        *s = TlState::Computing { done, total };
                    }
                }
            }
            Done::Timeline { key, result } => match result {
                Ok(tl) => {
                    self.derive(&key, &tl);
                    self.timelines.insert(key, TlState::Ready(tl));
                    if self.overlay {
                        self.request();
                    }
                }
                Err(e) => {
                    self.timelines.insert(key, TlState::Failed(e));
                }
            },
            Done::Series {
                address,
                series,
                errors,
            } => {
                if self.entries.iter().any(|e| e.address == address) {
                    self.series.insert(address.clone(), series);
                    self.series_errors.insert(address, errors);
                }
            }
            Done::StepMaps { key, result } => {
                let state = match result {
                    Ok(m) => MapsState::Ready(m),
                    Err(e) => MapsState::Failed(e),
                };
                self.maps.insert(key, state);
            }
            Done::Skipped => {}
            Done::Frame { key, result } => match result {
                None => {
                    self.frames.remove(&key);
                    // Still wanted? Ask again.
                    if key.step >= self.step && key.step <= self.step + PREFETCH {
                        self.request();
                    }
                }
                Some(Ok(p)) => {
                    self.frames.insert(key, FrameState::Ready(p));
                }
                Some(Err(e)) => {
                    self.frames.insert(key, FrameState::Failed(e));
                }
            },
        }
    }

    /// Heatmap data and modality shares of a fresh timeline, for both normalisations and
    /// groupings, so that drawing only looks up.
    fn derive(&mut self, key: &TlKey, tl: &Arc<Timeline>) {
        let Some(ep) = self.entries.iter().find(|e| e.address == key.0) else {
            return;
        };
        let Some(tokens) = ep.tokens.as_ref() else {
            return;
        };
        let readout = analysis::readout_of(ep).filter(|_| ep.decoder_tokens.is_none());
        let n = tokens.len();
        let labels: Vec<String> = (0..n)
            .map(|i| {
                let off = tokens.step_offset.get(i).copied().unwrap_or(0);
                if off != 0 {
                    format!("{}[{off}]", tokens.label[i])
                } else {
                    tokens.label[i].clone()
                }
            })
            .collect();
        let (groups, of) = analysis::token_groups(tokens);
        let grouped_tl = analysis::group_columns(tl, &of, groups.len());
        let readout_group = readout.and_then(|r| of.get(r).copied());
        for norm in [Normalisation::PerStep, Normalisation::PerEpisode] {
            let (values, range) = analysis::normalised(tl, norm);
            let token_data = HeatData {
                labels: labels.clone(),
                readout_row: (0..n).map(|i| Some(i) == readout).collect(),
                values,
                range,
                grouped: false,
                invalid: tl.invalid.len(),
                n_tokens: ep.n_tokens.clone(),
            };
            let many = n > heatmap::GROUP_ABOVE && groups.len() < n;
            let (gvalues, grange) = analysis::normalised(&grouped_tl, norm);
            let group_data = HeatData {
                labels: groups.clone(),
                readout_row: (0..groups.len())
                    .map(|g| {
                        Some(g) == readout_group && of.iter().filter(|&&x| x == g).count() == 1
                    })
                    .collect(),
                values: gvalues,
                range: grange,
                grouped: true,
                invalid: tl.invalid.len(),
                n_tokens: None,
            };
            // Expanded shows every token; otherwise many tokens show as groups.
            let collapsed = if many { group_data } else { token_data.clone() };
            self.heat
                .insert((key.clone(), norm, true), token_data.clone());
            self.heat.insert((key.clone(), norm, false), collapsed);
        }
        let shares = analysis::modality_shares(tl, tokens, readout);
        self.shares.insert(key.clone(), shares);
    }
}
