//! `attnscope open` and `attnscope demo`: the inspector.

use attnscope::episode::{self, Episode};
use attnscope::export::{self, ExportOptions};
use attnscope::tui::{
    self, ColorDepth, Keymap, OpenError, SaveError, SaveRequest, Saver, Theme, TuiOptions,
};

use super::args::{DemoArgs, UiArgs};
use super::{expand_failed, unreadable, usage, warn, Failure};

/// Where the bundled sample episodes are: `$ATTNSCOPE_SAMPLES`, `samples/` beside the
/// checkout the binary was built in, or `samples/` in the current directory.
fn samples_dir() -> Option<std::path::PathBuf> {
    let mut candidates = Vec::new();
    if let Some(p) = std::env::var_os("ATTNSCOPE_SAMPLES") {
        candidates.push(std::path::PathBuf::from(p));
    }
    candidates.push(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("samples"));
    if let Ok(exe) = std::env::current_exe() {
        // target/<profile>/attnscope -> the checkout.
        if let Some(root) = exe.ancestors().nth(3) {
            candidates.push(root.join("samples"));
        }
    }
    candidates.push(std::path::PathBuf::from("samples"));
    candidates.into_iter().find(|p| p.is_dir())
}

pub fn demo(a: &DemoArgs) -> Result<u8, Failure> {
    let dir = samples_dir().ok_or_else(|| {
        unreadable(
            "the sample episodes are not where this build expects them (samples/ of the \
             checkout): set ATTNSCOPE_SAMPLES to their directory",
        )
    })?;
    run(&[dir.to_string_lossy().into_owned()], &a.ui)
}

/// The app's `s`: the export module's files for the current step, into `--out`.
struct ExportSaver {
    out: std::path::PathBuf,
}

impl Saver for ExportSaver {
    fn save(&self, req: &SaveRequest) -> Result<String, SaveError> {
        let opts = ExportOptions {
            params: req.params,
            target: req.target.clone(),
            attention: req.attention,
            norm: req.norm,
            ..Default::default()
        };
        let mut not_exported = Vec::new();
        let files = export::export_steps(
            &req.episode,
            &req.cache,
            &opts,
            &[req.step],
            &self.out,
            &mut |p| {
                if let export::Progress::NotExported { what, why, .. } = p {
                    not_exported.push(format!("{what}: {why}"));
                }
            },
        )
        .map_err(|e| SaveError::Export(e.to_string()))?;
        let mut said = format!("{} files in {}", files.len(), self.out.display());
        if !not_exported.is_empty() {
            said += &format!("; not exported: {}", not_exported.join("; "));
        }
        Ok(said)
    }
}

/// The theme by name or file, for the terminal's colour depth.
pub fn theme(name: &str, depth: ColorDepth) -> Result<Theme, Failure> {
    Theme::resolve(name, depth).map_err(usage)
}

/// The variable that sets the colour depth, for a terminal whose depth is detected wrong.
pub const DEPTH_VAR: &str = "ATTNSCOPE_COLOR_DEPTH";

/// A colour depth configured outside the command line, and where: `ATTNSCOPE_COLOR_DEPTH`
/// (`auto` or empty: none), else the theme file's `color_depth`.
pub fn depth_setting(theme: &Theme) -> Result<Option<(ColorDepth, String)>, Failure> {
    if let Ok(v) = std::env::var(DEPTH_VAR) {
        if !v.trim().is_empty() && v.trim() != "auto" {
            let d = ColorDepth::parse(&v).ok_or_else(|| {
                usage(format!(
                    "{DEPTH_VAR}={v:?}: expected auto, truecolor, 256, 16 or none"
                ))
            })?;
            return Ok(Some((d, format!("{DEPTH_VAR}={v}"))));
        }
    }
    Ok(theme
        .color_depth
        .map(|d| (d, format!("the theme's color_depth = \"{}\"", d.name()))))
}

/// The default keymap with a keymap file's overrides.
fn keymap(path: Option<&std::path::Path>) -> Result<Keymap, Failure> {
    let Some(p) = path else {
        return Ok(Keymap::default());
    };
    let text = std::fs::read_to_string(p)
        .map_err(|e| usage(format!("{}: cannot read the keymap: {e}", p.display())))?;
    Keymap::with_overrides(&text, &p.display().to_string()).map_err(|e| usage(e.to_string()))
}

pub fn run(paths: &[String], ui: &UiArgs) -> Result<u8, Failure> {
    // The theme read once to check it and for its colour depth, again below for the depth
    // decided.
    let setting = depth_setting(&theme(&ui.theme, ColorDepth::TrueColor)?)?;
    let keymap = keymap(ui.keymap.as_deref())?;
    let (mut episodes, failed) = expand_failed(paths);
    for (path, why) in &failed {
        warn(&format!("{path}: {why}"));
    }
    if episodes.is_empty() {
        return Err(unreadable(format!(
            "nothing to open in {}",
            paths.join(" ")
        )));
    }
    if let Some(r) = &ui.readout {
        // One episode: a readout it does not have is an error; several: each that has it.
        let one = episodes.len() == 1;
        for ep in episodes.iter_mut() {
            if let Err(e) = attnscope::analysis::set_readout(ep, r) {
                if one {
                    return Err(usage(e));
                }
                warn(&format!("{}: {e}: its own readout is shown", ep.address));
            }
        }
    }
    // Asked of the terminal before the app reads its input.
    let detected = tui::caps::detect(&tui::caps::Options {
        graphics: ui.graphics,
        depth: ui.color_depth,
        depth_setting: setting,
        cell: ui.cell_size,
    });
    let opts = TuiOptions {
        theme: theme(&ui.theme, detected.report.depth)?,
        keymap,
        terminal: detected,
        unreadable: failed,
    };
    let opener = |address: &str| -> Result<Vec<Episode>, OpenError> { Ok(episode::open(address)?) };
    tui::run(
        episodes,
        Box::new(opener),
        Box::new(ExportSaver {
            out: ui.out.clone(),
        }),
        opts,
    )
    .map_err(|e| Failure {
        // Ended by a signal (the terminal restored): the status a shell gives a killed process.
        code: match e.downcast_ref::<tui::terminal::Terminated>() {
            Some(t) => (128 + t.0) as u8,
            None => 1,
        },
        message: format!("{e:#}"),
    })?;
    Ok(0)
}
