//! The terminal: setup, restore and the panic hook, in one place; and the graphics protocol,
//! detected once at start with a timeout.

use std::io::{self, IsTerminal, Stdout};
use std::sync::Once;

use crossterm::event::{DisableMouseCapture, EnableMouseCapture};
use crossterm::execute;
use crossterm::terminal::{
    disable_raw_mode, enable_raw_mode, EnterAlternateScreen, LeaveAlternateScreen,
};
use ratatui::backend::CrosstermBackend;
use ratatui::Terminal;
use ratatui_image::picker::cap_parser::QueryStdioOptions;
use ratatui_image::picker::{Picker, ProtocolType};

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
    /// Ask the terminal (with a timeout); halfblocks when it does not answer.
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

/// How long the terminal may take to answer the graphics query.
pub const QUERY_TIMEOUT_MS: i32 = 400;

fn protocol_name(p: ProtocolType) -> &'static str {
    match p {
        ProtocolType::Halfblocks => "halfblocks",
        ProtocolType::Sixel => "sixel",
        ProtocolType::Kitty => "kitty",
        ProtocolType::Iterm2 => "iterm2",
    }
}

/// Picks the image protocol. Must run before the event loop reads stdin. A terminal that
/// answers nothing gets halfblocks within [`QUERY_TIMEOUT_MS`].
pub fn pick_graphics(choice: Graphics) -> (Option<Picker>, String) {
    if choice == Graphics::None {
        return (None, "none".into());
    }
    if choice == Graphics::Halfblocks {
        return (Some(Picker::halfblocks()), "halfblocks".into());
    }
    let tty = io::stdin().is_terminal() && io::stdout().is_terminal();
    let queried = if tty {
        Picker::from_query_stdio_with_options(QueryStdioOptions {
            timeout_ms: QUERY_TIMEOUT_MS,
            ..Default::default()
        })
        .ok()
    } else {
        None
    };
    let mut picker = queried.unwrap_or_else(Picker::halfblocks);
    let forced = match choice {
        Graphics::Kitty => Some(ProtocolType::Kitty),
        Graphics::Sixel => Some(ProtocolType::Sixel),
        Graphics::Iterm2 => Some(ProtocolType::Iterm2),
        _ => None,
    };
    if let Some(p) = forced {
        picker.set_protocol_type(p);
    }
    let name = protocol_name(picker.protocol_type()).to_string();
    (Some(picker), name)
}

/// Leaves raw mode, the alternate screen and mouse capture; shows the cursor. Safe to call
/// more than once, and from a panic.
pub fn restore() {
    let _ = disable_raw_mode();
    let _ = execute!(
        io::stdout(),
        DisableMouseCapture,
        LeaveAlternateScreen,
        crossterm::cursor::Show
    );
}

static HOOK: Once = Once::new();

/// Restores the terminal before the previous panic hook prints the message. Panics on the
/// worker threads are caught there and come back as error messages: they neither restore the
/// terminal nor print over the screen.
pub fn install_panic_hook() {
    HOOK.call_once(|| {
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let worker = std::thread::current()
                .name()
                .is_some_and(|n| n.starts_with(crate::tui::worker::THREAD_PREFIX));
            if worker {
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
        let setup = (|| -> io::Result<Terminal<CrosstermBackend<Stdout>>> {
            let mut out = io::stdout();
            execute!(out, EnterAlternateScreen, EnableMouseCapture)?;
            let mut t = Terminal::new(CrosstermBackend::new(out))?;
            t.hide_cursor()?;
            t.clear()?;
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
