//! The app in a real terminal emulator that draws images: Debian's xterm started as a VT340
//! (`xterm -ti vt340`, its default settings otherwise: the window reports refused) under
//! Xvfb, its screen taken with ImageMagick's `import` and compared with the camera frame the
//! app should show. scripts/test installs xterm, xvfb, xfonts-base (a font with the
//! halfblock glyph) and imagemagick as root, as it does tmux; skipped with a message where
//! they are missing (a failure under CI) or Xvfb cannot start.
//!
//! - `--graphics auto`: xterm's device attributes list sixel while it refuses the cell-size
//!   query, and the frame must come as a sixel image: sharp (many colours in a cell, where
//!   halfblocks have two), matching the frame at the pixel level, the table's colour kept.
//! - `--graphics halfblocks` in 24-bit colour: each halfblock pixel exactly the colour the
//!   app computes (xterm's direct colour).
//! - `--graphics halfblocks --color-depth 256`: the palette colours xterm draws, and the
//!   beige table still beige: its mean G - B within 3 of the true-colour frame's (the nearest
//!   palette entry in RGB, the mapping before, made it pink).

#[path = "common/tmux.rs"]
mod tmux;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use attnscope::episode;
use attnscope::tui::{self, ColorDepth, Theme};
use image::RgbImage;
use ratatui::buffer::Buffer;
use ratatui::style::Color;

const COLS: u16 = 120;
const ROWS: u16 = 40;
/// How long the app may take to draw its frames in xterm (a deadline, not a measurement).
const DEADLINE: Duration = Duration::from_secs(60);

fn sample() -> PathBuf {
    let dir = tmux::root().join("samples");
    std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with("libero_90-task20-") && n.ends_with(".h5")
        })
        .expect("the stove sample in samples/")
}

fn runs(cmd: &str, arg: &str) -> bool {
    Command::new(cmd)
        .arg(arg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok()
}

/// Whether xterm, Xvfb and import are installed (under CI they must be: scripts/test
/// installs them).
fn available() -> bool {
    let missing: Vec<&str> = [
        ("xterm", "-version"),
        ("Xvfb", "-help"),
        ("import", "-version"),
    ]
    .into_iter()
    .filter(|(c, a)| !runs(c, a))
    .map(|(c, _)| c)
    .collect();
    assert!(
        missing.is_empty() || std::env::var_os("CI").is_none(),
        "{missing:?} not installed (scripts/test installs xterm, xvfb, xfonts-base, imagemagick)"
    );
    if !missing.is_empty() {
        eprintln!("skipping: {missing:?} not installed (apt-get install xterm xvfb xfonts-base imagemagick)");
    }
    missing.is_empty()
}

/// An X server of its own (Xvfb, on the display it picks), killed when dropped.
struct Display {
    xvfb: Child,
    name: String,
}

impl Display {
    fn start() -> Option<Display> {
        let mut xvfb = Command::new("Xvfb")
            .args([
                "-displayfd",
                "1",
                "-screen",
                "0",
                "1024x768x24",
                "-nolisten",
                "tcp",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .ok()?;
        let out = xvfb.stdout.take()?;
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = BufReader::new(out).read_line(&mut line);
            let _ = tx.send(line);
        });
        match rx.recv_timeout(Duration::from_secs(20)) {
            Ok(n) if !n.trim().is_empty() => Some(Display {
                xvfb,
                name: format!(":{}", n.trim()),
            }),
            _ => {
                let _ = xvfb.kill();
                let _ = xvfb.wait();
                None
            }
        }
    }

    /// The screen, as `import -window root` takes it.
    fn screenshot(&self, dir: &Path) -> Option<RgbImage> {
        let path = dir.join("screen.png");
        let ok = Command::new("import")
            .args(["-window", "root"])
            .arg(&path)
            .env("DISPLAY", &self.name)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            return None;
        }
        image::open(&path).ok().map(|i| i.to_rgb8())
    }
}

impl Drop for Display {
    fn drop(&mut self) {
        let _ = self.xvfb.kill();
        let _ = self.xvfb.wait();
    }
}

/// xterm running the app, killed when dropped. What xterm and the app print on stderr goes to
/// files in `logs`, so a window that never shows can say why.
struct Xterm {
    child: Child,
    display: String,
    args: Vec<String>,
    logs: PathBuf,
    /// How many times it was started, and the latest start's number among all (its logs').
    starts: u32,
    id: u32,
}

impl Xterm {
    /// `xterm -ti vt340` of COLS x ROWS at the top left, running the app on the sample with
    /// `args`, in an environment that says nothing of the terminal (TERM is xterm's own) and a
    /// UTF-8 locale (xterm draws UTF-8, the halfblock glyph, only in one).
    fn start(d: &Display, logs: &Path, args: &[&str]) -> Xterm {
        let mut x = Xterm {
            child: Command::new("true").spawn().expect("run true"),
            display: d.name.clone(),
            args: args.iter().map(|a| a.to_string()).collect(),
            logs: logs.to_path_buf(),
            starts: 0,
            id: 0,
        };
        x.spawn();
        x
    }

    fn log(&self, what: &str) -> PathBuf {
        self.logs.join(format!("{what}-{}.log", self.id))
    }

    fn spawn(&mut self) {
        static STARTS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let _ = self.child.kill();
        let _ = self.child.wait();
        self.starts += 1;
        self.id = STARTS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let xterm_log = std::fs::File::create(self.log("xterm")).expect("xterm's log");
        let mut c = Command::new("xterm");
        c.args([
            "-ti",
            "vt340",
            "-geometry",
            &format!("{COLS}x{ROWS}+0+0"),
            "-e",
            "sh",
            "-c",
            "exec \"$@\" 2>>\"$ATTNSCOPE_E2E_APP_LOG\"",
            "sh",
        ])
        .arg(tmux::bin())
        .arg("open")
        .args(&self.args)
        .arg(sample())
        .env("DISPLAY", &self.display)
        .env("ATTNSCOPE_E2E_APP_LOG", self.log("app"))
        .env("LC_ALL", "C.UTF-8")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::from(xterm_log));
        for k in [
            "COLORTERM",
            "TMUX",
            "TERM_PROGRAM",
            "STY",
            "NO_COLOR",
            "ATTNSCOPE_COLOR_DEPTH",
            "VTE_VERSION",
            "KITTY_WINDOW_ID",
            "WEZTERM_EXECUTABLE",
            "KONSOLE_VERSION",
            "WT_SESSION",
            "ALACRITTY_WINDOW_ID",
            "ITERM_SESSION_ID",
            "GHOSTTY_RESOURCES_DIR",
            "LC_TERMINAL",
        ] {
            c.env_remove(k);
        }
        self.child = c.spawn().expect("start xterm");
    }

    /// How xterm ended, if it has.
    fn exited(&mut self) -> Option<String> {
        match self.child.try_wait() {
            Ok(Some(s)) => Some(s.to_string()),
            Ok(None) => None,
            Err(e) => Some(e.to_string()),
        }
    }

    /// What xterm and the app printed on stderr at the latest start.
    fn logs(&self) -> String {
        let read = |w: &str| {
            let t = std::fs::read_to_string(self.log(w)).unwrap_or_default();
            if t.trim().is_empty() {
                "(nothing)".to_string()
            } else {
                t.trim().to_string()
            }
        };
        format!(
            "xterm's stderr: {}; the app's stderr: {}",
            read("xterm"),
            read("app")
        )
    }
}

impl Drop for Xterm {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The xterm window's geometry in the screenshot: where its first cell starts (past the X
/// window border and xterm's inner border) and its cell size. The window, at the top left, is
/// xterm's white background up to the root window's black.
fn geometry(shot: &RgbImage) -> Option<(u32, (u32, u32))> {
    let white = |x: u32, y: u32| shot.get_pixel(x, y).0 == [255, 255, 255];
    let o = (0..20.min(shot.width())).find(|&i| white(i, i))?;
    let w = (o..shot.width()).take_while(|&x| white(x, o)).count() as u32;
    let h = (o..shot.height()).take_while(|&y| white(o, y)).count() as u32;
    let (cw, ch) = (w / COLS as u32, h / ROWS as u32);
    if cw == 0 || ch == 0 {
        return None;
    }
    Some((o + (w - cw * COLS as u32) / 2, (cw, ch)))
}

/// The screen the app draws at step 0 at COLS x ROWS with halfblocks in `depth`, as the
/// library renders it (the layout is the one in xterm).
fn rendered(depth: ColorDepth) -> Buffer {
    let ep = episode::open_one(&sample().display().to_string()).unwrap();
    let theme = Theme::builtin("dark", depth).unwrap();
    tui::render_once(ep, 0, COLS, ROWS, theme, &[], Duration::from_secs(120)).unwrap()
}

/// The first camera's frame: where its picture starts (cell column and row) and its size in
/// halfblock cells, found in the rendered screen under its label (`agentview 64×64`).
fn frame_cells(buf: &Buffer, label: &str) -> (u16, u16, u16, u16) {
    let w = buf.area.width;
    let text: Vec<String> = (0..buf.area.height)
        .map(|y| (0..w).map(|x| buf[(x, y)].symbol().to_string()).collect())
        .collect();
    let (row, col) = text
        .iter()
        .enumerate()
        .find_map(|(y, l)| {
            l.find(label)
                .map(|b| (y as u16, l[..b].chars().count() as u16))
        })
        .unwrap_or_else(|| panic!("{label:?} on the rendered screen"));
    let (x0, y0) = (col, row + 1);
    let is_pixel = |x: u16, y: u16| {
        let c = &buf[(x, y)];
        matches!(c.bg, Color::Rgb(..) | Color::Indexed(_))
            && (c.symbol() == "▀" || c.symbol() == " ")
    };
    let cols = (x0..w).take_while(|&x| is_pixel(x, y0)).count() as u16;
    let rows = (y0..buf.area.height)
        .take_while(|&y| is_pixel(x0, y))
        .count() as u16;
    assert!(
        cols > 4 && rows > 2,
        "a frame under {label:?}: {cols}x{rows}"
    );
    (x0, y0, cols, rows)
}

fn rgb(c: Color) -> [f64; 3] {
    match c {
        Color::Rgb(r, g, b) => [r as f64, g as f64, b as f64],
        Color::Indexed(i) => {
            let (r, g, b) = attnscope::analysis::palette::rgb_of(i);
            [r as f64, g as f64, b as f64]
        }
        other => panic!("not a frame colour: {other:?}"),
    }
}

/// A halfblock frame's pixels as the buffer holds them: (upper, lower) per cell, row by row.
fn halfblock_pixels(buf: &Buffer, (x0, y0, cols, rows): (u16, u16, u16, u16)) -> Vec<[f64; 3]> {
    let mut out = vec![[0.0; 3]; cols as usize * rows as usize * 2];
    for j in 0..rows {
        for i in 0..cols {
            let c = &buf[(x0 + i, y0 + j)];
            let (up, low) = if c.symbol() == "▀" {
                (c.fg, c.bg)
            } else {
                (c.bg, c.bg)
            };
            let k = (2 * j as usize) * cols as usize + i as usize;
            out[k] = rgb(up);
            out[k + cols as usize] = rgb(low);
        }
    }
    out
}

/// The same pixels in the screenshot: each cell's upper and lower half sampled at its middle.
fn screen_halfblocks(
    shot: &RgbImage,
    (border, (cw, ch)): (u32, (u32, u32)),
    (x0, y0, cols, rows): (u16, u16, u16, u16),
) -> Vec<[f64; 3]> {
    let mut out = vec![[0.0; 3]; cols as usize * rows as usize * 2];
    for j in 0..rows as u32 {
        for i in 0..cols as u32 {
            let x = border + (x0 as u32 + i) * cw + cw / 2;
            let y = border + (y0 as u32 + j) * ch;
            let px = |y: u32| shot.get_pixel(x, y).0.map(|v| v as f64);
            let k = (2 * j as usize) * cols as usize + i as usize;
            out[k] = px(y + ch / 4);
            out[k + cols as usize] = px(y + ch * 3 / 4);
        }
    }
    out
}

/// Whether a true colour is the LIBERO table's (a beige around (197, 179, 159)).
fn is_table(c: &[f64; 3]) -> bool {
    let beige = [197.0, 179.0, 159.0];
    (0..3).all(|k| (c[k] - beige[k]).abs() <= 30.0) && c[0] > c[1] && c[1] > c[2]
}

/// The mean G - B of `pixels` over the positions where `truth` is the table, and how many.
fn table_gb(truth: &[[f64; 3]], pixels: &[[f64; 3]]) -> (f64, usize) {
    let (mut s, mut n) = (0.0, 0);
    for (t, p) in truth.iter().zip(pixels) {
        if is_table(t) {
            s += p[1] - p[2];
            n += 1;
        }
    }
    (s / n.max(1) as f64, n)
}

/// The mean absolute difference per channel.
fn mae(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    let s: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).abs()).sum::<f64>())
        .sum();
    s / (3 * a.len().max(1)) as f64
}

/// Takes screenshots until `ready` accepts one (the app drawn), or panics at the deadline
/// saying what xterm and the app printed. An xterm that ended before the app was drawn (it
/// did once under CI: a black screen for the whole deadline) is started once more, and said.
fn wait_for<T>(
    d: &Display,
    xterm: &mut Xterm,
    dir: &Path,
    what: &str,
    ready: impl Fn(&RgbImage) -> Option<T>,
) -> T {
    let mut start = Instant::now();
    loop {
        if let Some(status) = xterm.exited() {
            let why = format!("xterm ended ({status}); {}", xterm.logs());
            assert!(xterm.starts < 2, "{what}: {why}, at both starts");
            eprintln!("{what}: {why}; starting it again");
            xterm.spawn();
            start = Instant::now();
        }
        if let Some(shot) = d.screenshot(dir) {
            if let Some(t) = ready(&shot) {
                return t;
            }
            if start.elapsed() > DEADLINE {
                let keep = std::env::temp_dir().join(format!(
                    "attnscope-e2e-xterm-{}.png",
                    what.replace(' ', "-")
                ));
                let _ = shot.save(&keep);
                let state = xterm
                    .exited()
                    .map_or("running".into(), |s| format!("ended ({s})"));
                panic!(
                    "{what}: not on the screen after {DEADLINE:?} (the last screenshot: {}; xterm {state}; {})",
                    keep.display(),
                    xterm.logs()
                );
            }
        } else if start.elapsed() > DEADLINE {
            panic!("{what}: import took no screenshot");
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn start() -> Option<(Display, tempfile::TempDir)> {
    if !available() {
        return None;
    }
    let Some(d) = Display::start() else {
        eprintln!("skipping: Xvfb cannot start here");
        return None;
    };
    Some((d, tempfile::tempdir().unwrap()))
}

/// The frame as a sixel image at `(x, y)` of `w` x `h` pixels in the screenshot, against the
/// true frame scaled to it (nearest, as the app scales it): the mean absolute difference.
fn sixel_error(shot: &RgbImage, frame: &RgbImage, x: u32, y: u32, w: u32, h: u32) -> f64 {
    if x + w > shot.width() || y + h > shot.height() {
        return f64::INFINITY;
    }
    let (mut s, mut n) = (0.0, 0.0);
    for yy in (0..h).step_by(2) {
        for xx in (0..w).step_by(2) {
            let f = frame
                .get_pixel(xx * frame.width() / w, yy * frame.height() / h)
                .0;
            let p = shot.get_pixel(x + xx, y + yy).0;
            s += (0..3)
                .map(|k| (f[k] as f64 - p[k] as f64).abs())
                .sum::<f64>();
            n += 3.0;
        }
    }
    s / n
}

/// The case: `attnscope open` with graphics auto in a VT340 xterm with its default
/// settings, which answers the device attributes with sixel and refuses the cell-size query.
#[test]
fn xterm_vt340_default_settings_shows_sixel_frames() {
    let Some((d, dir)) = start() else { return };
    let buf = rendered(ColorDepth::TrueColor);
    let cells = frame_cells(&buf, "agentview 64×64");
    let ep = episode::open_one(&sample().display().to_string()).unwrap();
    let frame = tui::worker::frame_image(&ep.read_frame("agentview", 0).unwrap().pixels).unwrap();
    let mut xterm = Xterm::start(&d, dir.path(), &["--graphics", "auto"]);
    // The image at its cell, of the size that matches the frame best (a sixel image is
    // scaled to the panel in pixels: the size is not the halfblocks').
    let (geo, size, err, shot) = wait_for(&d, &mut xterm, dir.path(), "a sixel frame", |shot| {
        let geo @ (border, (cw, ch)) = geometry(shot)?;
        let x = border + cells.0 as u32 * cw;
        let y = border + cells.1 as u32 * ch;
        let (size, err) = (16..=400u32)
            .map(|s| {
                (
                    s,
                    sixel_error(shot, &frame, x, y, s, s * frame.height() / frame.width()),
                )
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))?;
        (err <= 12.0).then(|| (geo, size, err, shot.clone()))
    });
    let (border, (cw, ch)) = geo;
    eprintln!(
        "xterm cells {cw}x{ch}, border {border}; sixel frame {size} px wide, mean error {err:.1}"
    );
    // Sharp: the frame's cells hold many colours each (a halfblock cell has two).
    let (x, y) = (border + cells.0 as u32 * cw, border + cells.1 as u32 * ch);
    let (ncx, ncy) = (size / cw, size * frame.height() / frame.width() / ch);
    let mut many = 0;
    for j in 0..ncy {
        for i in 0..ncx {
            let mut seen = std::collections::HashSet::new();
            for yy in 0..ch {
                for xx in 0..cw {
                    seen.insert(shot.get_pixel(x + i * cw + xx, y + j * ch + yy).0);
                }
            }
            many += (seen.len() > 2) as u32;
        }
    }
    let share = many as f64 / (ncx * ncy) as f64;
    eprintln!("{share:.2} of the frame's cells hold more than two colours");
    assert!(
        share > 0.5,
        "{share:.2} of the frame's cells hold more than two colours"
    );
    // The table's colour, against the true frame scaled the same way.
    let h = size * frame.height() / frame.width();
    let mut truth = Vec::new();
    let mut seen = Vec::new();
    for yy in 0..h {
        for xx in 0..size {
            let f = frame
                .get_pixel(xx * frame.width() / size, yy * frame.height() / h)
                .0;
            truth.push(f.map(|v| v as f64));
            seen.push(shot.get_pixel(x + xx, y + yy).0.map(|v| v as f64));
        }
    }
    let (want, n) = table_gb(&truth, &truth);
    let (got, _) = table_gb(&truth, &seen);
    eprintln!("table G - B: {got:.1} on the screen, {want:.1} in the frame ({n} pixels)");
    assert!(n > 1000, "the table in the frame: {n} pixels");
    assert!(
        (got - want).abs() <= 3.0,
        "table G - B {got:.1}, frame {want:.1}"
    );
}

/// Halfblocks in xterm, in 24-bit colour and in the 256-colour palette: the pixels as the app
/// computes them, and in 256 colours the table as beige as in the true-colour frame.
#[test]
fn xterm_halfblocks_in_truecolor_and_256_colours() {
    let Some((first, dir)) = start() else { return };
    let mut display = Some(first);
    let truecolor = rendered(ColorDepth::TrueColor);
    let cells = frame_cells(&truecolor, "agentview 64×64");
    let truth = halfblock_pixels(&truecolor, cells);
    let palette = rendered(ColorDepth::Ansi256);
    assert_eq!(frame_cells(&palette, "agentview 64×64"), cells);
    let drawn256 = halfblock_pixels(&palette, cells);
    for (depth, want) in [("truecolor", &truth), ("256", &drawn256)] {
        // Each depth in an X server of its own: nothing of the first xterm is left for the second.
        let Some(d) = display.take().or_else(Display::start) else {
            eprintln!("skipping {depth}: Xvfb cannot start again");
            return;
        };
        let mut xterm = Xterm::start(
            &d,
            dir.path(),
            &["--graphics", "halfblocks", "--color-depth", depth],
        );
        // xterm draws what the app sends, to the pixel: 24-bit colour exactly, the palette as
        // xterm's default palette values.
        let (seen, err) = wait_for(
            &d,
            &mut xterm,
            dir.path(),
            &format!("halfblocks in {depth}"),
            |shot| {
                let geo = geometry(shot)?;
                let seen = screen_halfblocks(shot, geo, cells);
                let err = mae(&seen, want);
                (err <= 1.0).then_some((seen, err))
            },
        );
        eprintln!("{depth}: halfblocks off the app's colours by {err:.2} on average");
        let (want_gb, n) = table_gb(&truth, &truth);
        let (got_gb, _) = table_gb(&truth, &seen);
        eprintln!("{depth}: table G - B {got_gb:.1} on the screen, {want_gb:.1} true ({n} pixels)");
        assert!(n > 100, "the table in the frame: {n} halfblock pixels");
        assert!(
            (got_gb - want_gb).abs() <= 3.0,
            "{depth}: the table's G - B {got_gb:.1}, true colour {want_gb:.1}"
        );
        drop(xterm);
        drop(d);
    }
}
