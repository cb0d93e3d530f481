//! The app: what is open (the episodes, the one shown, the screen), the state the screens
//! share ([`Playback`], [`Choice`]), each screen's own state (`screens`), the caches of what
//! the worker computed, the worker and the saver; and `update(action)`, the one way any of it
//! changes. Keys and clicks become actions here ([`App::action_for_key`],
//! [`App::action_for_mouse`]); time, resizes and the threads' answers arrive as actions
//! ([`App::pump`]); `update` applies what is the app's (steps, playback, the relevancy
//! parameters, which screen, opening, saving, reloading) and hands each screen the actions of
//! its own section. After each, the app asks the screen shown what it needs
//! ([`screens::Need`]) and sends the worker what it does not hold. Drawing
//! ([`super::draw`]) only reads, through the accessors.
//!
//! Here: the `App`, its construction and its read-only accessors; [`input`]: keys and clicks
//! into actions, and what is available now; [`update`]: `update(action)`; [`jobs`]: the
//! worker's and the saver's requests and answers.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossterm::event::{KeyCode, KeyEvent, KeyModifiers, MouseButton, MouseEvent, MouseEventKind};
use ratatui::layout::Rect;
use ratatui_image::picker::Picker;

use super::action::{Action, Answer};
use super::caps::Report;
use super::keymap::{Keymap, Section};
use super::layout::{self, Areas};
use super::screens::{
    self, attention::Attention, browser::Browser, compare::Compare, help::Help, inspect::Inspect,
    pair::Pair, Ctx, Effect, Need,
};
use super::state::*;
use super::theme::Theme;
use super::worker::{Done, Job, OverlaySpec, Worker};
use super::{Opener, SaveError, SaveRequest, Saver};
use crate::analysis::views::{self, Heatmap, Rows, ShareLines, StackInfo};
use crate::analysis::{self, Normalisation, Timeline};
use crate::episode::{Episode, FaithAxis};
use crate::relevancy::{Heads, Params};

pub use super::screens::inspect::PREFETCH;

mod input;
mod jobs;
mod readout;
mod sinks;
mod update;

/// What a save's thread that stopped without a word says.
const STOPPED: &str = "the saving thread stopped";

/// How long a message stays on the status line.
const STATUS_FOR: Duration = Duration::from_secs(6);

/// How often the open episode's file is checked for changes.
const WATCH_EVERY: Duration = Duration::from_secs(2);

/// How often a recording still being written is checked for new steps (FORMAT.md, "Recordings
/// that stopped"): a `stat` of its file; read again when it changed.
const FOLLOW_EVERY: Duration = Duration::from_millis(500);

/// How often the writer of a followed recording whose file has not changed is looked for (is
/// its process still there?).
const WRITER_EVERY: Duration = Duration::from_secs(5);

/// How often the browser's other recordings still being written are looked at (a `stat` each;
/// one whose file changed is read again: its step count, its mark).
const LISTED_EVERY: Duration = Duration::from_secs(2);

/// Everything the app needs besides the episodes.
pub struct AppConfig {
    pub theme: Theme,
    pub keymap: Keymap,
    /// Encodes frames; `None` shows no images.
    pub picker: Option<Picker>,
    /// The graphics in use (`halfblocks`, `kitty`, ..., `none`), the cell size and the colour
    /// depth, each with why (a bare name converts: `"halfblocks".into()`).
    pub graphics: Report,
    pub opener: Box<dyn Opener>,
    pub saver: Box<dyn Saver>,
    /// What was asked for and did not open: (path, why). The browser lists them.
    pub unreadable: Vec<(String, String)>,
}

/// The status line's message.
#[derive(Debug, Clone, Default)]
struct Status {
    text: Option<String>,
    at: Option<Instant>,
    /// The open file changed on disk: said until reloaded (it does not expire).
    stale: bool,
}

/// The app.
pub struct App {
    entries: Vec<Episode>,
    /// Files that did not open: (path, why).
    unreadable: Vec<(String, String)>,
    current: Option<usize>,
    screen: Screen,
    playback: Playback,
    choice: Choice,
    // The screens' own state.
    browser: Browser,
    inspect: Inspect,
    compare: Compare,
    attention: Attention,
    pair: Pair,
    help: Help,
    status: Status,
    area: Rect,
    theme: Theme,
    keymap: Keymap,
    graphics: Report,
    has_picker: bool,
    should_quit: bool,
    /// Per episode, by address.
    caches: HashMap<String, EpisodeCache>,
    /// The faithfulness strategy and measure picked with `S` / `D` (`None`: the file's).
    faith_pick: (Option<String>, Option<String>),
    worker: Worker,
    opener: Box<dyn Opener>,
    saver: Arc<dyn Saver>,
    /// The save in flight (`s`): its answer, from the saving thread.
    saving: Option<std::sync::mpsc::Receiver<Result<String, SaveError>>>,
    /// When the open file was last checked.
    watched_at: Option<Instant>,
    /// When the followed recording's file was last checked, and its writer looked for.
    followed_at: Option<Instant>,
    writer_at: Option<Instant>,
    /// When the browser's other live recordings were last looked at, and each one's file as
    /// seen then (by address).
    listed_at: Option<Instant>,
    listed: HashMap<String, Option<crate::episode::Stamp>>,
    /// Something the screen shows changed without an action of the user's or an answer of a
    /// thread (a listed recording read again): drawn at the next turn of the loop.
    redraw: bool,
}

impl App {
    /// An app over `entries`: one entry opens straight into it, more start in the browser.
    pub fn new(entries: Vec<Episode>, cfg: AppConfig, area: Rect) -> App {
        let has_picker = cfg.picker.is_some();
        let worker = Worker::start(cfg.picker, cfg.theme.depth);
        let single = entries.len() == 1;
        let mut app = App {
            browser: Browser::new(&entries),
            entries,
            unreadable: cfg.unreadable,
            current: None,
            screen: Screen::Browser,
            playback: Playback {
                step: 0,
                jump: String::new(),
                playing: false,
                rate: 3,
                anchor: None,
            },
            choice: Choice::default(),
            inspect: Inspect::default(),
            compare: Compare::default(),
            attention: Attention::default(),
            pair: Pair::default(),
            help: Help::default(),
            status: Status::default(),
            area,
            theme: cfg.theme,
            keymap: cfg.keymap,
            graphics: cfg.graphics,
            has_picker,
            should_quit: false,
            caches: HashMap::new(),
            faith_pick: (None, None),
            worker,
            opener: cfg.opener,
            saver: Arc::from(cfg.saver),
            saving: None,
            watched_at: None,
            followed_at: None,
            writer_at: None,
            listed_at: None,
            listed: HashMap::new(),
            redraw: false,
        };
        if single {
            app.open(0);
        }
        if !app.unreadable.is_empty() {
            let n = app.unreadable.len();
            let (path, why) = &app.unreadable[0];
            let msg = if n == 1 {
                format!("did not open {path}: {why}")
            } else {
                format!("{n} files did not open (b: the browser lists them); {path}: {why}")
            };
            app.say(msg);
        }
        app
    }

    // ----- what is open (read-only from outside) -----

    /// Every entry, in the order given.
    pub fn entries(&self) -> &[Episode] {
        &self.entries
    }

    /// What was asked for and did not open: (path, why).
    pub fn unreadable(&self) -> &[(String, String)] {
        &self.unreadable
    }

    /// The open entry (an index into [`App::entries`]).
    pub fn current(&self) -> Option<usize> {
        self.current
    }

    pub fn episode(&self) -> Option<&Episode> {
        self.current.and_then(|i| self.entries.get(i))
    }

    /// The cache of the open episode.
    pub fn cache(&self) -> Option<&EpisodeCache> {
        self.caches.get(&self.episode()?.address)
    }

    /// What the screens read of the open episode (`None` while nothing is open).
    pub fn ctx(&self) -> Option<Ctx<'_>> {
        let episode = self.episode()?;
        Some(Ctx {
            episode,
            cache: self.caches.get(&episode.address),
            step: self.playback.step,
            choice: &self.choice,
            theme: &self.theme,
        })
    }

    /// The same of the paired episode.
    pub fn pair_ctx(&self) -> Option<Ctx<'_>> {
        let b = self.pair_episode()?;
        Some(self.ctx()?.of(b, self.caches.get(&b.address)))
    }

    /// The screen shown: the browser while nothing is open.
    pub fn screen(&self) -> Screen {
        if self.episode().is_none() {
            Screen::Browser
        } else {
            self.screen
        }
    }

    pub fn step(&self) -> usize {
        self.playback.step
    }

    pub fn playback(&self) -> &Playback {
        &self.playback
    }

    /// Whether playback is running.
    pub fn playing(&self) -> bool {
        self.playback.playing
    }

    /// What the user chose: the relevancy parameters, normalisation, columns, rows, focus.
    pub fn choice(&self) -> &Choice {
        &self.choice
    }

    /// The focused panel.
    pub fn focus(&self) -> Panel {
        self.choice.focus
    }

    pub fn browser(&self) -> &Browser {
        &self.browser
    }

    pub fn inspect(&self) -> &Inspect {
        &self.inspect
    }

    pub fn compare(&self) -> &Compare {
        &self.compare
    }

    pub fn attention(&self) -> &Attention {
        &self.attention
    }

    pub fn help(&self) -> &Help {
        &self.help
    }

    /// The pair screen's state.
    pub fn pair_screen(&self) -> &Pair {
        &self.pair
    }

    /// The entry paired with the open one (the pair screen).
    pub fn pair(&self) -> Option<usize> {
        self.pair.with
    }

    /// The paired episode.
    pub fn pair_episode(&self) -> Option<&Episode> {
        self.pair.with.and_then(|i| self.entries.get(i))
    }

    /// What the status line says.
    pub fn status(&self) -> Option<&str> {
        self.status.text.as_deref()
    }

    /// Whether the user asked to quit.
    pub fn should_quit(&self) -> bool {
        self.should_quit
    }

    /// The terminal's size.
    pub fn area(&self) -> Rect {
        self.area
    }

    pub fn theme(&self) -> &Theme {
        &self.theme
    }

    pub fn keymap(&self) -> &Keymap {
        &self.keymap
    }

    /// The graphics in use (`halfblocks`, `kitty`, ..., `none`).
    pub fn graphics(&self) -> &str {
        &self.graphics.graphics
    }

    /// What was decided about the terminal, and why.
    pub fn terminal(&self) -> &Report {
        &self.graphics
    }

    pub fn has_graphics(&self) -> bool {
        self.has_picker
    }

    /// The last valid step (0 for an empty episode): of the open episode, or on the pair
    /// screen of the longer of the two.
    pub fn last_step(&self) -> usize {
        let steps = self.episode().map_or(0, |e| e.steps);
        let steps = match self.pair_episode() {
            Some(b) if self.screen() == Screen::Pair => steps.max(b.steps),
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

    /// The target the share plot, the overlay and the scrubber follow: the focused heatmap's.
    pub fn focused_target(&self) -> Option<String> {
        self.ctx()?.focused_target()
    }

    /// The state of a timeline of the open episode.
    pub fn timeline_state(&self, target: &str, params: Params) -> Option<&TimelineState> {
        self.cache()?.timelines.get(&(target.to_string(), params))
    }

    /// The ready timeline of a target with the chosen parameters.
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

    /// The heatmap of a timeline of the open episode, for the chosen normalisation and rows.
    pub fn heatmap(&self, target: &str, params: Params) -> Option<&Heatmap> {
        self.ctx()?.heatmap(target, params)
    }

    /// A heatmap of the paired episode.
    pub fn pair_heatmap(&self, target: &str, params: Params) -> Option<&Heatmap> {
        self.pair_ctx()?.heatmap(target, params)
    }

    pub fn shares_of(&self, target: &str, params: Params) -> Option<&ShareLines> {
        self.ctx()?.shares(target, params)
    }

    /// The stack the attention screens show.
    pub fn stack(&self) -> Option<StackInfo> {
        self.attention.stack_info(self.episode()?)
    }

    /// The attention layer shown, resolved (the choice may count from the end).
    pub fn attention_layer(&self) -> usize {
        self.episode().map_or(0, |ep| self.attention.layer(ep))
    }

    /// The first row shown of a panel's list.
    pub fn scroll_of(&self, panel: Panel) -> usize {
        self.choice.scroll_of(panel)
    }

    /// What the overlay lays over the frames now (`None` while it is off).
    pub fn overlay_source(&self) -> Option<views::OverlaySource> {
        self.inspect.overlay_source(self.episode()?)
    }

    /// What the frame jobs lay over the frames now ([`Inspect::overlay_spec`]).
    pub fn overlay_spec(&self) -> Option<OverlaySpec> {
        self.inspect.overlay_spec(&self.ctx()?)
    }

    /// An id for the overlay laid over the frames now: 0 where there is none.
    pub fn overlay_id(&self) -> u64 {
        self.overlay_spec().map(|o| o.id()).unwrap_or(0)
    }

    /// The state of a camera's frame at the cursor, at the size the layout gives it.
    pub fn frame_state(&self, camera: &str, cols: u16, rows: u16) -> Option<&FrameState> {
        let ctx = self.ctx()?;
        let key = self.inspect.frame_key(&ctx, camera, cols, rows);
        ctx.cache?.frames.get(&key)
    }

    /// The rectangles of the screen shown.
    pub fn areas(&self) -> Areas {
        layout::compute(&self.shape(), self.area)
    }

    /// What the layout needs to know of what is shown now.
    pub fn shape(&self) -> layout::Shape {
        let screen = self.screen();
        let Some(ctx) = self.ctx() else {
            return layout::Shape {
                screen,
                heat_rows: 1,
                ..Default::default()
            };
        };
        let ep = ctx.episode;
        layout::Shape {
            screen,
            attention: ep.layout.is_some(),
            cameras: ep.cameras.iter().map(|c| c.name.clone()).collect(),
            overlay_row: !views::overlay::sources(ep).is_empty(),
            targets: ctx.main_targets().len(),
            heat_rows: ctx.rows().count(ep),
            methods: analysis::methods(ep).len(),
            faith: screen == Screen::Compare && self.compare.faith_available(&ctx),
            faith_alone: self.compare.faith_alone,
        }
    }
}
