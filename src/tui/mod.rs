//! The terminal app. One direction: state -> layout -> widgets -> draw, and
//! `App::update(action)` the one way the state changes.
//!
//! - [`app`]: the `App`: the episodes, the caches, the worker and the dispatch; keys, typed
//!   text, digits and clicks become an [`action::Action`] (through the [`keymap`] for keys),
//!   and so do time, resizes and the answers of the [`worker`] threads and the saver
//!   (`App::pump` turns those into actions);
//! - [`screens`]: one file per screen (browser, inspect, compare, attention, pair, help), each
//!   with its own state, the actions of its section (`update`), what it needs from the worker
//!   (`needs`) and its drawing (`draw`), reading a `screens::Ctx`, never the app;
//! - [`state`]: what the screens share: the screen, the panels, the playback, the choices, and
//!   what the app holds of each episode;
//! - [`draw`]: `draw(&App, frame)`: the header, the scrubber, the key bar and the help around
//!   the screen shown; it only reads;
//! - [`layout`]: the screen's geometry from a small [`layout::Shape`] (drawing and mouse
//!   hit-testing share it); [`widgets`]: one per panel, drawn from its props;
//! - [`theme`]: `themes/*.toml` and the one place colours are converted;
//! - [`terminal`]: setup, restore, the panic hook; [`caps`]: what the terminal can show (the
//!   image protocol, the cell size, the colour depth), asked once at start, with why;
//!   [`picture`]: frames as the terminal shows them;
//! - [`snapshot`]: a buffer rendering with colours, for tests.
//!
//! The app never opens files: it receives [`Episode`]s, reloads through an [`Opener`] and
//! saves through a [`Saver`] that the command line provides, and takes every number from
//! [`crate::analysis`].

pub mod action;
pub mod app;
pub mod caps;
pub mod draw;
pub mod keymap;
pub mod layout;
pub mod picture;
pub mod screens;
pub mod snapshot;
pub mod state;
pub mod terminal;
pub mod theme;
pub mod widgets;
pub mod worker;

use std::time::Instant;

use crossterm::event::{self, Event, KeyEventKind};
use ratatui::layout::Rect;

pub use action::Action;
pub use app::{App, AppConfig};
pub use draw::draw;
pub use keymap::Keymap;
pub use state::Screen;
pub use terminal::Graphics;
pub use theme::{ColorDepth, Theme};

use crate::analysis::views::AttentionChoice;
use crate::analysis::Normalisation;
use crate::episode::Episode;
use crate::relevancy::Params;

/// Why reopening an episode (`r`) failed.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The episode readers refused what the address names now.
    #[error(transparent)]
    Episode(Box<crate::episode::EpisodeError>),
    /// There are no readers here (tests, a caller without them): the address.
    #[error("{0}: reloading is not available here")]
    Unavailable(String),
}

impl From<crate::episode::EpisodeError> for OpenError {
    fn from(e: crate::episode::EpisodeError) -> OpenError {
        OpenError::Episode(Box::new(e))
    }
}

/// Opens episodes again (`r`): the command line's episode readers, behind a trait so that the
/// app stays free of file I/O.
pub trait Opener {
    /// What `address` names now (a file, `FILE#demo_<i>`, ...).
    fn open(&self, address: &str) -> Result<Vec<Episode>, OpenError>;
}

/// An opener that refuses (tests, or a caller without readers).
pub struct NoOpener;

impl Opener for NoOpener {
    fn open(&self, address: &str) -> Result<Vec<Episode>, OpenError> {
        Err(OpenError::Unavailable(address.to_string()))
    }
}

impl<F: Fn(&str) -> Result<Vec<Episode>, OpenError>> Opener for F {
    fn open(&self, address: &str) -> Result<Vec<Episode>, OpenError> {
        self(address)
    }
}

/// Why saving the screen (`s`) failed; the status line says it after `save failed: `.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SaveError {
    /// No saver here.
    #[error("saving is not available in this build")]
    Unavailable,
    /// The export refused or failed: its message.
    #[error("{0}")]
    Export(String),
    /// The saver panicked: the panic's message.
    #[error("{0}")]
    Panicked(String),
    /// The saving thread could not start, or stopped without a word.
    #[error("{0}")]
    Thread(String),
}

/// What `s` asks to save: the current screen, as the export module renders it. Owned, for the
/// saver runs on a thread of its own while the app goes on.
#[derive(Debug, Clone)]
pub struct SaveRequest {
    pub episode: Episode,
    pub screen: Screen,
    pub step: usize,
    /// The target shown (the focused heatmap's; the compared one in the comparison screen).
    pub target: Option<String>,
    pub params: Params,
    pub norm: Normalisation,
    /// The attention screen's layer (resolved) and head.
    pub attention: AttentionChoice,
    /// The app's timelines: what is on screen is not computed again for the files.
    pub cache: std::sync::Arc<crate::analysis::Cache>,
}

/// Saves the current screen (`s`): filled by the command line with the export module. Returns a
/// short message for the status line (e.g. the files written). Called off the UI thread.
pub trait Saver: Send + Sync {
    fn save(&self, req: &SaveRequest) -> Result<String, SaveError>;
}

/// A saver that says saving is not wired up.
pub struct NoSaver;

impl Saver for NoSaver {
    fn save(&self, _req: &SaveRequest) -> Result<String, SaveError> {
        Err(SaveError::Unavailable)
    }
}

/// How the app looks and reads keys: resolved by the caller (the command line reads the theme
/// and keymap files; the app reads none).
#[derive(Debug, Clone)]
pub struct TuiOptions {
    /// For the colour depth [`TuiOptions::terminal`] decided.
    pub theme: Theme,
    pub keymap: Keymap,
    /// What [`caps::detect`] decided (before the theme was resolved for its colour depth).
    pub terminal: caps::Detected,
    /// What was asked for and did not open: (path, why), for the browser and the status line.
    pub unreadable: Vec<(String, String)>,
}

/// How long quitting waits for a save in flight.
const SAVE_GRACE: std::time::Duration = std::time::Duration::from_secs(30);

/// Runs the app over `episodes` (one opens straight into the inspector, more start in the
/// browser) until the user quits. The terminal is restored on every way out, panics included;
/// SIGTERM, SIGHUP, SIGINT and a hang-up restore it and return [`terminal::Terminated`]
/// (see [`terminal::Watch`]).
pub fn run(
    episodes: Vec<Episode>,
    opener: Box<dyn Opener>,
    saver: Box<dyn Saver>,
    opts: TuiOptions,
) -> anyhow::Result<()> {
    let TuiOptions {
        theme,
        keymap,
        terminal: detected,
        unreadable,
    } = opts;
    draw::arm_test_panic(std::env::var_os(draw::TEST_PANIC_VAR).is_some_and(|v| v == "draw"));
    let watch = terminal::Watch::start()?;
    let caps::Detected {
        picker,
        report,
        unanswered,
    } = detected;
    let mut replies = terminal::ReplyFilter::after_query(unanswered, Instant::now());
    let mut tui = terminal::Tui::enter()?;
    let size = tui.terminal.size()?;
    let mut app = App::new(
        episodes,
        AppConfig {
            theme,
            keymap,
            picker,
            graphics: report,
            opener,
            saver,
            unreadable,
        },
        Rect::new(0, 0, size.width, size.height),
    );
    app.update(Action::Resize(size.width, size.height));
    let mut dirty = true;
    loop {
        if let Some(sig) = watch.caught() {
            drop(tui);
            return Err(sig.into());
        }
        if app.pump() {
            dirty = true;
        }
        app.update(Action::Tick(Instant::now()));
        if app.take_redraw() {
            dirty = true;
        }
        if dirty {
            tui.terminal.draw(|f| draw(&app, f))?;
            dirty = false;
        }
        if app.should_quit() {
            if app.saving() {
                // Quitting does not cut a save's files off half written (the status line
                // says so).
                tui.terminal.draw(|f| draw(&app, f))?;
                app.wait_save(SAVE_GRACE);
            }
            break;
        }
        if event::poll(app.idle_timeout())? {
            match event::read()? {
                Event::Key(k)
                    if k.kind != KeyEventKind::Release && replies.pass(&k, Instant::now()) =>
                {
                    app.on_key(k)
                }
                Event::Mouse(m) => app.on_mouse(m),
                Event::Resize(w, h) => {
                    app.update(Action::Resize(w, h));
                    tui.terminal.autoresize()?;
                }
                _ => {}
            }
            dirty = true;
        } else if app.playing() || app.pending_jobs() > 0 || app.status().is_some() {
            dirty = true;
        }
    }
    drop(tui);
    Ok(())
}

/// The inspector's screen for one episode at one step, drawn once into a buffer without a
/// terminal (`attnscope print`): the same state, widgets and numbers as the app, frames as
/// halfblocks. `actions` are applied first (the parameters and target chosen, as
/// [`Action::SetParams`] and [`Action::Focus`]); then the step is jumped to as the app's own
/// digits and Enter do. Waits up to `timeout` for the timelines and frames.
pub fn render_once(
    episode: Episode,
    step: usize,
    width: u16,
    height: u16,
    theme: Theme,
    actions: &[Action],
    timeout: std::time::Duration,
) -> anyhow::Result<ratatui::buffer::Buffer> {
    let mut app = App::new(
        vec![episode],
        AppConfig {
            theme,
            keymap: Keymap::default(),
            picker: Some(ratatui_image::picker::Picker::halfblocks()),
            graphics: "halfblocks".into(),
            opener: Box::new(NoOpener),
            saver: Box::new(NoSaver),
            unreadable: Vec::new(),
        },
        Rect::new(0, 0, width, height),
    );
    app.update(Action::Resize(width, height));
    for a in actions {
        app.update(a.clone());
    }
    for c in step.to_string().bytes() {
        app.update(Action::Digit(c - b'0'));
    }
    app.update(Action::JumpCommit);
    if !app.settle(timeout) {
        anyhow::bail!("the timelines were not computed within {timeout:?}");
    }
    let mut buf = ratatui::buffer::Buffer::empty(Rect::new(0, 0, width, height));
    draw::draw_buffer(&app, buf.area, &mut buf);
    Ok(buf)
}
