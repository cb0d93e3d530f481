//! `attnscope print`: the inspector's screen at one step, once.

use std::io::IsTerminal;

use attnscope::episode;
use attnscope::export::ansi::buffer_to_ansi;
use attnscope::relevancy::Heads;
use attnscope::tui::{self, Action, ColorDepth};

use super::args::{ColorArg, PrintArgs};
use super::open::theme;
use super::{out, target_of, unreadable, usage, Failure};

pub fn run(a: &PrintArgs) -> Result<u8, Failure> {
    let ep = episode::open_one(&a.file)?;
    if a.step >= ep.steps.max(1) {
        return Err(usage(format!(
            "{}: step {} out of range (valid: 0..={})",
            ep.address,
            a.step,
            ep.steps.saturating_sub(1)
        )));
    }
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
    let depth = if color {
        ColorDepth::from_vars(None, std::env::var("COLORTERM").ok().as_deref())
    } else {
        ColorDepth::None
    };
    // The app's own actions pick the method, the heads and the target, as keys would.
    let mut actions = Vec::new();
    let method = super::args::method_of(&ep, &a.method)?;
    let all = attnscope::analysis::methods(&ep);
    let to = all.iter().position(|x| *x == method).unwrap_or(0);
    actions.extend(std::iter::repeat_n(Action::MethodNext, to));
    let heads = Heads::ALL.iter().position(|x| *x == a.heads).unwrap_or(0);
    actions.extend(std::iter::repeat_n(Action::HeadsNext, heads));
    if let Some(t) = target_of(&ep, a.target.as_deref())? {
        let i = attnscope::analysis::main_targets(&ep)
            .iter()
            .position(|x| *x == t);
        match i {
            Some(i) => actions.push(Action::Focus(tui::state::Panel::Heatmap(i))),
            None => {
                return Err(usage(format!(
                    "{}: --target {t}: the screen shows the main targets ({})",
                    ep.address,
                    attnscope::analysis::main_targets(&ep).join(", ")
                )))
            }
        }
    }
    let buf = tui::render_once(
        ep,
        a.step,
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
