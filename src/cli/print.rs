//! `attnscope print`: the inspector's screen at one step, once.

use std::io::IsTerminal;

use attnscope::analysis::request::{MapAsked, Request, Steps, TargetRule};
use attnscope::episode;
use attnscope::export::ansi::buffer_to_ansi;
use attnscope::relevancy::Params;
use attnscope::tui::{self, Action, ColorDepth};

use super::args::{ColorArg, PrintArgs};
use super::open::{depth_setting, theme};
use super::{out, unreadable, Failure};

pub fn run(a: &PrintArgs) -> Result<u8, Failure> {
    let mut ep = episode::open_one(&a.file)?;
    if let Some(r) = &a.readout {
        attnscope::analysis::set_readout(&mut ep, r).map_err(super::usage)?;
    }
    let r = Request {
        steps: Steps::Cursor(a.step),
        target: a.target.clone(),
        target_rule: TargetRule::Main,
        map: Some(MapAsked {
            method: a.method.clone(),
            heads: a.heads,
            ..MapAsked::default()
        }),
        ..Request::default()
    }
    .resolve(&ep)?;
    let tty = std::io::stdout().is_terminal();
    let no_color = std::env::var("NO_COLOR").is_ok_and(|v| !v.is_empty());
    let color = match a.color {
        ColorArg::Always => true,
        ColorArg::Never => false,
        ColorArg::Auto => tty && !no_color,
    };
    let (tw, th) = if tty {
        crossterm::terminal::size().unwrap_or((160, 48))
    } else {
        (160, 48)
    };
    let width = a.width.unwrap_or(tw).clamp(20, 1000);
    let height = a.height.unwrap_or(th).clamp(10, 1000);
    // The terminal is not asked (the output may go to a file, and an answer after print
    // ends would land in the shell): the flag, the settings, tmux's client, the environment.
    let depth = if color {
        let setting = depth_setting(&theme(&a.theme, ColorDepth::TrueColor)?)?;
        // `--color always` writes colours whatever NO_COLOR says.
        tui::caps::depth_from_env(a.color_depth, setting, false).0
    } else {
        ColorDepth::None
    };
    // The app's own actions set the method, the heads and the target.
    let mut actions = Vec::new();
    if r.params != Params::default() {
        actions.push(Action::SetParams(r.params));
    }
    if a.sinks_out {
        actions.push(Action::SinksToggle);
    }
    let main = attnscope::analysis::main_targets(&ep);
    if let Some(i) = r.target.and_then(|t| main.iter().position(|x| *x == t)) {
        actions.push(Action::Focus(tui::state::Panel::Heatmap(i)));
    }
    let buf = tui::render_once(
        ep,
        r.steps[0],
        width,
        height,
        theme(&a.theme, depth)?,
        &actions,
        std::time::Duration::from_secs(120),
    )
    .map_err(|e| unreadable(format!("{e:#}")))?;
    out(&buffer_to_ansi(&buf, color));
    Ok(0)
}
