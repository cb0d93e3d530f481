//! A drawn screen as text: ANSI escapes for colour and emphasis where asked, plain characters
//! otherwise (`attnscope print`, for logs and quick looks without the app).

use ratatui::buffer::Buffer;
use ratatui::style::{Color, Modifier};

fn colour(c: Color, fg: bool) -> Option<String> {
    let base: i32 = if fg { 30 } else { 40 };
    Some(match c {
        Color::Reset => return None,
        Color::Rgb(r, g, b) => format!("{};2;{r};{g};{b}", base + 8),
        // The 16 colours as the codes every terminal reads (30-37, 90-97; 40-47, 100-107).
        Color::Indexed(i) if i < 8 => (base + i as i32).to_string(),
        Color::Indexed(i) if i < 16 => (base + 60 + i as i32 - 8).to_string(),
        Color::Indexed(i) => format!("{};5;{i}", base + 8),
        Color::Black => (base).to_string(),
        Color::Red => (base + 1).to_string(),
        Color::Green => (base + 2).to_string(),
        Color::Yellow => (base + 3).to_string(),
        Color::Blue => (base + 4).to_string(),
        Color::Magenta => (base + 5).to_string(),
        Color::Cyan => (base + 6).to_string(),
        Color::Gray => (base + 7).to_string(),
        Color::DarkGray => (base + 60).to_string(),
        Color::LightRed => (base + 61).to_string(),
        Color::LightGreen => (base + 62).to_string(),
        Color::LightYellow => (base + 63).to_string(),
        Color::LightBlue => (base + 64).to_string(),
        Color::LightMagenta => (base + 65).to_string(),
        Color::LightCyan => (base + 66).to_string(),
        Color::White => (base + 67).to_string(),
    })
}

fn sgr(fg: Color, bg: Color, m: Modifier) -> String {
    let mut parts = vec!["0".to_string()];
    if m.contains(Modifier::BOLD) {
        parts.push("1".into());
    }
    if m.contains(Modifier::DIM) {
        parts.push("2".into());
    }
    if m.contains(Modifier::ITALIC) {
        parts.push("3".into());
    }
    if m.contains(Modifier::UNDERLINED) {
        parts.push("4".into());
    }
    if m.contains(Modifier::REVERSED) {
        parts.push("7".into());
    }
    parts.extend(colour(fg, true));
    parts.extend(colour(bg, false));
    format!("\x1b[{}m", parts.join(";"))
}

/// The buffer as lines of text; with `color`, each change of style is one SGR sequence and
/// every line ends reset. Trailing blanks of a plain line are trimmed.
pub fn buffer_to_ansi(buf: &Buffer, color: bool) -> String {
    let area = buf.area;
    let mut out = String::new();
    for y in area.y..area.y + area.height {
        let mut line = String::new();
        let mut last: Option<(Color, Color, Modifier)> = None;
        let mut skip = 0usize;
        for x in area.x..area.x + area.width {
            let Some(cell) = buf.cell((x, y)) else {
                continue;
            };
            if skip > 0 {
                skip = skip.saturating_sub(1);
                continue;
            }
            let sym = cell.symbol();
            if color {
                let style = (cell.fg, cell.bg, cell.modifier);
                if last != Some(style) {
                    line.push_str(&sgr(cell.fg, cell.bg, cell.modifier));
                    last = Some(style);
                }
            }
            line.push_str(if sym.is_empty() { " " } else { sym });
            // A wide character covers the next cell.
            let w = unicode_width(sym);
            if w > 1 {
                skip = w - 1;
            }
        }
        if color {
            line.push_str("\x1b[0m");
        } else {
            line.truncate(line.trim_end().len());
        }
        out.push_str(&line);
        out.push('\n');
    }
    out
}

fn unicode_width(s: &str) -> usize {
    unicode_width::UnicodeWidthStr::width(s).max(1)
}
