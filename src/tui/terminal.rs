//! The terminal: setup, restore and the panic hook, in one place; the `--graphics` choice, and
//! the filter of answers to the start-up query that come too late (the query itself:
//! [`super::caps`]).

use std::io::{self, IsTerminal, Stdout};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Once};
use std::time::{Duration, Instant};

use crossterm::event::{DisableMouseCapture, EnableMouseCapture};
use crossterm::execute;
use crossterm::terminal::{
    disable_raw_mode, enable_raw_mode, Clear, ClearType, EnterAlternateScreen, LeaveAlternateScreen,
};
use ratatui::backend::CrosstermBackend;
use ratatui::Terminal;

/// How frames are drawn (`--graphics`).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Graphics {
    /// Ask the terminal (with a timeout): sixel, kitty or iTerm2 where it says it can,
    /// halfblocks otherwise.
    #[default]
    Auto,
    Kitty,
    Sixel,
    Iterm2,
    Halfblocks,
    /// No images.
    None,
}

impl Graphics {
    pub const ALL: [Graphics; 6] = [
        Graphics::Auto,
        Graphics::Kitty,
        Graphics::Sixel,
        Graphics::Iterm2,
        Graphics::Halfblocks,
        Graphics::None,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Graphics::Auto => "auto",
            Graphics::Kitty => "kitty",
            Graphics::Sixel => "sixel",
            Graphics::Iterm2 => "iterm2",
            Graphics::Halfblocks => "halfblocks",
            Graphics::None => "none",
        }
    }
    pub fn parse(s: &str) -> Option<Graphics> {
        Graphics::ALL.into_iter().find(|g| g.name() == s)
    }
}

/// Drops a terminal's answer that arrives after the graphics query gave up on it.
///
/// Over a slow SSH link the answer to the start-up query (kitty's `ESC _ G ... ESC \`, an OSC
/// or DCS report) can land after [`super::caps::QUERY_TIMEOUT`], in the event loop. crossterm reads its
/// `ESC _` as Alt+`_` and the rest as plain keys: `ESC _Gi=31;OK ESC \` would jump to the last
/// step (`G`), play faster (`=`), start a jump to step 31 ... For [`ReplyFilter::LATE`] after
/// a query that went unanswered (and never otherwise), this filter swallows everything from
/// Alt+`_`, Alt+`]` or Alt+`P` (APC, OSC, DCS) to the string terminator (Alt+`\`, or BEL,
/// read as Ctrl+G), for at most [`ReplyFilter::WINDOW`] and [`ReplyFilter::MAX_KEYS`] each: an
/// answer comes in one burst, and a key pressed by hand after the window reaches the app.
#[derive(Debug, Default)]
pub struct ReplyFilter {
    /// Until when a late answer may come (`None`: nothing is outstanding, every key passes).
    until: Option<Instant>,
    since: Option<Instant>,
    swallowed: usize,
}

impl ReplyFilter {
    pub const WINDOW: Duration = Duration::from_millis(300);
    pub const MAX_KEYS: usize = 4096;
    /// How long after an unanswered query its answer is still looked for.
    pub const LATE: Duration = Duration::from_secs(10);

    /// A filter for a query that went unanswered at `now` (`unanswered` false: a filter that
    /// passes everything).
    pub fn after_query(unanswered: bool, now: Instant) -> ReplyFilter {
        ReplyFilter {
            until: unanswered.then(|| now + Self::LATE),
            ..Default::default()
        }
    }

    /// Whether `k`, read at `now`, is a key for the app (`false`: part of a terminal reply).
    pub fn pass(&mut self, k: &crossterm::event::KeyEvent, now: Instant) -> bool {
        use crossterm::event::{KeyCode, KeyModifiers};
        let Some(until) = self.until else {
            return true;
        };
        let alt = k.modifiers.contains(KeyModifiers::ALT);
        if let Some(t) = self.since {
            if now.saturating_duration_since(t) <= Self::WINDOW && self.swallowed < Self::MAX_KEYS {
                self.swallowed += 1;
                let st = alt && k.code == KeyCode::Char('\\');
                let bel = k.modifiers.contains(KeyModifiers::CONTROL)
                    && matches!(k.code, KeyCode::Char('g') | KeyCode::Char('G'));
                if st || bel {
                    self.since = None;
                }
                return false;
            }
            self.since = None;
        }
        // An answer that began in time is swallowed to its end; none begins after it.
        if now > until {
            return true;
        }
        if alt
            && matches!(
                k.code,
                KeyCode::Char('_') | KeyCode::Char(']') | KeyCode::Char('P')
            )
        {
            self.since = Some(now);
            self.swallowed = 0;
            return false;
        }
        true
    }
}

/// Whether the app's terminal is set up (raw mode, the alternate screen), so that [`restore`]
/// acts once: a second `LeaveAlternateScreen` is not harmless, terminals (tmux, xterm) move
/// the cursor back to where it was saved and the shell then writes over the panic message.
static ACTIVE: AtomicBool = AtomicBool::new(false);

/// Leaves raw mode, the alternate screen and mouse capture; shows the cursor. Safe to call
/// more than once, and from a panic or after a signal: only the first call after
/// [`Tui::enter`] acts.
pub fn restore() {
    if !ACTIVE.swap(false, Ordering::SeqCst) {
        return;
    }
    let _ = disable_raw_mode();
    let _ = execute!(
        io::stdout(),
        DisableMouseCapture,
        LeaveAlternateScreen,
        crossterm::cursor::Show
    );
}

static HOOK: Once = Once::new();

/// The thread that draws: the one that installed the panic hook.
static UI_THREAD: std::sync::OnceLock<std::thread::ThreadId> = std::sync::OnceLock::new();

/// Restores the terminal before the previous panic hook prints the message, for a panic on the
/// UI thread (the one that calls this). Panics on every other thread (the workers, the saver,
/// the relevancy core's helper threads) are caught where they run and come back as error
/// messages: they neither restore the terminal nor print over the screen.
pub fn install_panic_hook() {
    let _ = UI_THREAD.set(std::thread::current().id());
    HOOK.call_once(|| {
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if UI_THREAD.get() != Some(&std::thread::current().id()) {
                return;
            }
            restore();
            prev(info);
        }));
    });
}

/// The terminal, restored when dropped (every way out of the app, panics included).
pub struct Tui {
    pub terminal: Terminal<CrosstermBackend<Stdout>>,
}

impl Tui {
    pub fn enter() -> io::Result<Tui> {
        install_panic_hook();
        enable_raw_mode()?;
        ACTIVE.store(true, Ordering::SeqCst);
        let setup = (|| -> io::Result<Terminal<CrosstermBackend<Stdout>>> {
            let mut out = io::stdout();
            // Not `Terminal::clear`: it asks the terminal where the cursor is, and one that
            // does not answer makes that fail after two seconds.
            execute!(
                out,
                EnterAlternateScreen,
                EnableMouseCapture,
                Clear(ClearType::All)
            )?;
            let mut t = Terminal::new(CrosstermBackend::new(out))?;
            t.hide_cursor()?;
            Ok(t)
        })();
        match setup {
            Ok(terminal) => Ok(Tui { terminal }),
            Err(e) => {
                restore();
                Err(e)
            }
        }
    }
}

impl Drop for Tui {
    fn drop(&mut self) {
        restore();
    }
}

/// The signals that end the app with the terminal restored: `kill` (TERM), the terminal going
/// away (HUP), and INT from outside (in raw mode ctrl-c is a key, not a signal).
pub const SIGNALS: [i32; 3] = [
    signal_hook::consts::SIGTERM,
    signal_hook::consts::SIGHUP,
    signal_hook::consts::SIGINT,
];

/// How long the event loop has to come round and restore the terminal itself after a signal
/// before [`Watch`] does it and ends the process.
pub const GRACE: Duration = Duration::from_secs(2);

/// The app was ended by a signal or by its terminal going away (reported as SIGHUP), the
/// terminal restored first. The command line exits with 128 + the signal's number, as a shell
/// reports a process killed by it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Terminated(pub i32);

impl std::fmt::Display for Terminated {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = signal_hook::low_level::signal_name(self.0).unwrap_or("a signal");
        write!(f, "terminated by {name}")
    }
}

impl std::error::Error for Terminated {}

/// Watches, on a thread of its own, for [`SIGNALS`] and for the terminal going away (a
/// hang-up: stdin stops being a terminal). The event loop asks [`Watch::caught`] each time
/// round and returns, restoring the terminal. Where it does not come round within [`GRACE`]
/// (crossterm's reader spins on the end-of-file of a hung-up terminal and never returns), or
/// at a second signal, the watch restores the terminal itself and ends the process with
/// 128 + the signal. Stops when dropped.
pub struct Watch {
    caught: Arc<AtomicUsize>,
    stop: Arc<AtomicBool>,
    handle: signal_hook::iterator::Handle,
}

impl Watch {
    pub fn start() -> io::Result<Watch> {
        let mut signals = signal_hook::iterator::Signals::new(SIGNALS)?;
        let handle = signals.handle();
        let caught = Arc::new(AtomicUsize::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (seen, stopped) = (Arc::clone(&caught), Arc::clone(&stop));
        let tty = io::stdin().is_terminal();
        let end = |sig: usize| -> ! {
            restore();
            std::process::exit(128 + sig as i32)
        };
        std::thread::Builder::new()
            .name("attnscope-watch".into())
            .spawn(move || {
                let mut since: Option<Instant> = None;
                while !stopped.load(Ordering::SeqCst) {
                    for sig in signals.pending() {
                        if since.is_some() {
                            end(sig as usize);
                        }
                        seen.store(sig as usize, Ordering::SeqCst);
                        since = Some(Instant::now());
                    }
                    if since.is_none() && tty && !io::stdin().is_terminal() {
                        seen.store(signal_hook::consts::SIGHUP as usize, Ordering::SeqCst);
                        since = Some(Instant::now());
                    }
                    if since.is_some_and(|t| t.elapsed() > GRACE) {
                        end(seen.load(Ordering::SeqCst));
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
            })?;
        Ok(Watch {
            caught,
            stop,
            handle,
        })
    }

    /// The signal seen, if any.
    pub fn caught(&self) -> Option<Terminated> {
        match self.caught.load(Ordering::SeqCst) {
            0 => None,
            sig => Some(Terminated(sig as i32)),
        }
    }
}

impl Drop for Watch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        self.handle.close();
    }
}

#[cfg(test)]
mod reply_tests {
    use super::ReplyFilter;
    use crossterm::event::{KeyCode, KeyEvent, KeyModifiers};
    use std::time::{Duration, Instant};

    fn key(c: char, m: KeyModifiers) -> KeyEvent {
        KeyEvent::new(KeyCode::Char(c), m)
    }

    /// The events crossterm makes of `ESC _ <body> ESC \`: Alt+_, the body, Alt+\.
    fn reply(intro: char, body: &str, bel: bool) -> Vec<KeyEvent> {
        let mut v = vec![key(intro, KeyModifiers::ALT)];
        v.extend(body.chars().map(|c| key(c, KeyModifiers::NONE)));
        v.push(if bel {
            key('g', KeyModifiers::CONTROL)
        } else {
            key('\\', KeyModifiers::ALT)
        });
        v
    }

    #[test]
    fn late_replies_are_swallowed_and_keys_after_them_pass() {
        let t0 = Instant::now();
        let mut f = ReplyFilter::after_query(true, t0);
        let mut events = vec![key('l', KeyModifiers::NONE)];
        events.extend(reply('_', "Gi=31;OK", false));
        events.extend(reply(']', "1337;ReportCellSize=17.0;8.0", false));
        events.extend(reply(']', "11;rgb:0000/0000/0000", true));
        events.extend(reply('P', "1+r544e=787465726d", false));
        events.push(key('G', KeyModifiers::SHIFT));
        let passed: Vec<_> = events
            .iter()
            .filter(|k| f.pass(k, t0))
            .map(|k| k.code)
            .collect();
        assert_eq!(passed, vec![KeyCode::Char('l'), KeyCode::Char('G')]);
    }

    #[test]
    fn an_unterminated_intro_stops_swallowing_after_the_window() {
        let t0 = Instant::now();
        let mut f = ReplyFilter::after_query(true, t0);
        assert!(!f.pass(&key('_', KeyModifiers::ALT), t0));
        assert!(!f.pass(
            &key('x', KeyModifiers::NONE),
            t0 + Duration::from_millis(10)
        ));
        let later = t0 + ReplyFilter::WINDOW + Duration::from_millis(1);
        assert!(f.pass(&key('l', KeyModifiers::NONE), later));
        assert!(f.pass(&key('l', KeyModifiers::NONE), later));
        // Other Alt keys are keys.
        assert!(f.pass(&key('x', KeyModifiers::ALT), later));
    }

    #[test]
    fn a_flood_is_cut_off() {
        let t0 = Instant::now();
        let mut f = ReplyFilter::after_query(true, t0);
        assert!(!f.pass(&key('_', KeyModifiers::ALT), t0));
        for _ in 0..ReplyFilter::MAX_KEYS {
            assert!(!f.pass(&key('a', KeyModifiers::NONE), t0));
        }
        assert!(f.pass(&key('a', KeyModifiers::NONE), t0));
    }

    #[test]
    fn without_an_unanswered_query_or_after_a_while_alt_keys_are_keys() {
        let t0 = Instant::now();
        for mut f in [ReplyFilter::after_query(false, t0), ReplyFilter::default()] {
            assert!(f.pass(&key('_', KeyModifiers::ALT), t0));
            assert!(f.pass(&key('G', KeyModifiers::SHIFT), t0));
        }
        let mut f = ReplyFilter::after_query(true, t0);
        let late = t0 + ReplyFilter::LATE + Duration::from_millis(1);
        assert!(f.pass(&key('_', KeyModifiers::ALT), late));
        assert!(f.pass(&key('G', KeyModifiers::SHIFT), late));
        // An answer that began inside the time is swallowed to its end.
        let mut f = ReplyFilter::after_query(true, t0);
        let edge = t0 + ReplyFilter::LATE;
        assert!(!f.pass(&key('_', KeyModifiers::ALT), edge));
        assert!(!f.pass(
            &key('G', KeyModifiers::SHIFT),
            edge + Duration::from_millis(5)
        ));
        assert!(!f.pass(
            &key('\\', KeyModifiers::ALT),
            edge + Duration::from_millis(6)
        ));
        assert!(f.pass(
            &key('l', KeyModifiers::NONE),
            edge + Duration::from_millis(7)
        ));
    }
}
