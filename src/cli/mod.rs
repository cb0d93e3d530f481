//! The commands: each in a module of its own, over the library's typed reports. Each builds
//! one request from its flags ([`request`]), resolved against the episode once by the
//! library's request layer (`analysis::request`, which the export uses too), and takes every
//! step, target and map from it. Only this module (with `main.rs`) prints results or sets the
//! exit code.
//!
//! Exit codes: 0 success, 1 unreadable input, 2 a wrong command line (an unknown target,
//! method or step included).

pub mod args;
mod diff;
mod export;
mod faithfulness;
mod info;
mod open;
mod print;
mod relevancy;
mod request;
mod sinks;
mod summary;

use std::io::Write;

use attnscope::analysis::AnalysisError;
use attnscope::episode::{catalog, Episode, EpisodeError};
use attnscope::export::ExportError;

use args::{Cli, Command};

/// A failure and its exit code.
pub struct Failure {
    pub code: u8,
    pub message: String,
}

impl From<EpisodeError> for Failure {
    fn from(e: EpisodeError) -> Self {
        Failure {
            code: if e.is_usage() { 2 } else { 1 },
            message: e.to_string(),
        }
    }
}

impl From<AnalysisError> for Failure {
    fn from(e: AnalysisError) -> Self {
        match e {
            AnalysisError::Episode(e) => e.into(),
            other => Failure {
                code: 1,
                message: other.to_string(),
            },
        }
    }
}

impl From<ExportError> for Failure {
    fn from(e: ExportError) -> Self {
        match e {
            ExportError::Analysis(a) => (*a).into(),
            ExportError::Usage(r) | ExportError::Unmet(r) => r.into(),
            other => Failure {
                code: if other.is_usage() { 2 } else { 1 },
                message: other.to_string(),
            },
        }
    }
}

/// A wrong command line (exit 2).
pub fn usage(message: impl Into<String>) -> Failure {
    Failure {
        code: 2,
        message: message.into(),
    }
}

/// `--strategy` / `--measure`: makes them the episode's faithfulness defaults (what every
/// view of its numbers reads). An episode without an evaluation is left as it is (`Ok(false)`);
/// one without the strategy or measure asked for is an error naming what it has.
pub fn choose_faith(
    ep: &mut Episode,
    strategy: Option<&str>,
    measure: Option<&str>,
) -> Result<bool, String> {
    let address = ep.address.clone();
    let Some(f) = ep.faithfulness.as_mut() else {
        return Ok(false);
    };
    for (axis, v) in [
        (attnscope::episode::FaithAxis::Strategy, strategy),
        (attnscope::episode::FaithAxis::Measure, measure),
    ] {
        if let Some(v) = v {
            f.choose(axis, v).map_err(|e| format!("{address}: {e}"))?;
        }
    }
    Ok(true)
}

/// Unreadable input (exit 1).
pub fn unreadable(message: impl Into<String>) -> Failure {
    Failure {
        code: 1,
        message: message.into(),
    }
}

/// Runs a parsed command line; the exit code on success.
pub fn run(cli: Cli) -> Result<u8, Failure> {
    match cli.command {
        Some(Command::Info(a)) => info::run(&a),
        Some(Command::Relevancy(a)) => relevancy::run(&a),
        Some(Command::Export(a)) => export::run(&a),
        Some(Command::Summary(a)) => summary::run(&a),
        Some(Command::Faithfulness(a)) => faithfulness::run(&a),
        Some(Command::Diff(a)) => diff::run(&a),
        Some(Command::Open(a)) => open::run(&a.paths, &a.ui),
        Some(Command::Demo(a)) => open::demo(&a),
        Some(Command::Print(a)) => print::run(&a),
        Some(Command::Sinks(a)) => sinks::run(&a),
        None if !cli.open.paths.is_empty() => open::run(&cli.open.paths, &cli.open.ui),
        None => Err(usage(
            "no command or file given: try `attnscope demo`, `attnscope FILE...` or `attnscope --help`",
        )),
    }
}

/// Writes to stdout; a closed pipe (`| head`) is not an error worth a panic.
pub fn out(s: &str) {
    let mut o = std::io::stdout().lock();
    let _ = o.write_all(s.as_bytes());
}

/// A line on stderr, prefixed `attnscope: `.
pub fn warn(s: &str) {
    let _ = writeln!(std::io::stderr(), "attnscope: {s}");
}

/// Every episode under `paths`, and the messages of what did not open.
pub fn expand(paths: &[String]) -> (Vec<Episode>, Vec<String>) {
    let (episodes, failed) = expand_failed(paths);
    let errors = failed
        .into_iter()
        .map(|(path, why)| format!("{path}: {why}"))
        .collect();
    (episodes, errors)
}

/// Every episode under `paths`, and what did not open: (path, why).
pub fn expand_failed(paths: &[String]) -> (Vec<Episode>, Vec<(String, String)>) {
    let mut episodes = Vec::new();
    let mut failed = Vec::new();
    for e in catalog::expand(paths) {
        match e.result {
            Ok(eps) => episodes.extend(eps),
            Err(err) => {
                let path = e.path.display().to_string();
                let msg = err.to_string();
                // The messages name their file first; the path is said once.
                let why = msg
                    .strip_prefix(&format!("{path}: "))
                    .map(str::to_string)
                    .unwrap_or(msg);
                failed.push((path, why));
            }
        }
    }
    (episodes, failed)
}

/// A progress bar on stderr, drawn only when stderr is a terminal, and only once the work has
/// taken [`Bar::DELAY`]: quick commands print nothing.
pub struct Bar {
    on: bool,
    last: String,
    start: std::time::Instant,
}

impl Bar {
    pub const DELAY: std::time::Duration = std::time::Duration::from_secs(1);

    pub fn new(on: bool) -> Self {
        Bar {
            on,
            last: String::new(),
            start: std::time::Instant::now(),
        }
    }
    /// A bar that draws where stderr is a terminal.
    pub fn stderr() -> Self {
        use std::io::IsTerminal;
        Bar::new(std::io::stderr().is_terminal())
    }
    pub fn show(&mut self, what: &str, done: usize, total: usize) {
        if !self.on || total == 0 || self.start.elapsed() < Self::DELAY {
            return;
        }
        let w = 30;
        let filled = done * w / total;
        let line = format!(
            "\r{what:<28} [{}{}] {done}/{total}",
            "#".repeat(filled),
            " ".repeat(w - filled)
        );
        if line != self.last {
            let _ = write!(std::io::stderr(), "{line}");
            self.last = line;
        }
    }
    pub fn done(&self) {
        if self.on && !self.last.is_empty() {
            let _ = writeln!(std::io::stderr());
        }
    }
}
