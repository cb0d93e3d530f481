#!/usr/bin/env python3
"""The README's pictures, made from the bundled samples by attnscope itself (run through
scripts/readme-images, which builds the binary and the venv this needs).

- assets/readme/inspector.png: `attnscope print` (the inspector's screen at one step, in
  truecolor ANSI) drawn as a terminal draws it: a cell per character, DejaVu Sans Mono, the
  block elements and braille dots drawn as shapes, as a terminal font does;
- assets/readme/heatmap.png, frame-map.png: figures `attnscope export` writes for the same
  step, copied as they are.

    scripts/readme_images.py --bin target/debug/attnscope [--out assets/readme]
    scripts/readme_images.py --ansi SCREEN.ansi --png OUT.png [--cols 120 --rows 40]   # any ANSI screen

Needs Pillow and a monospace TTF (DejaVu Sans Mono, Debian's fonts-dejavu-core; `--font`).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import unicodedata
from typing import Dict, List, Optional, Tuple

from PIL import Image, ImageDraw, ImageFont

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

SAMPLE = "samples/libero_90-task20-KITCHEN_SCENE3_turn_on_the_stove-ep0.h5"
STEP = 40
COLS, ROWS = 120, 40

FG, BG = (208, 208, 208), (18, 18, 18)
# xterm's 16 colours, then the 6x6x6 cube and the grey ramp of the 256-colour palette.
BASE16 = [(0, 0, 0), (205, 0, 0), (0, 205, 0), (205, 205, 0), (0, 0, 238), (205, 0, 205), (0, 205, 205),
          (229, 229, 229), (127, 127, 127), (255, 0, 0), (0, 255, 0), (255, 255, 0), (92, 92, 255),
          (255, 0, 255), (0, 255, 255), (255, 255, 255)]


def palette256(n: int) -> Tuple[int, int, int]:
    if n < 16:
        return BASE16[n]
    if n < 232:
        n -= 16
        lv = [0, 95, 135, 175, 215, 255]
        return lv[n // 36], lv[n // 6 % 6], lv[n % 6]
    g = 8 + 10 * (n - 232)
    return g, g, g


class Cell:
    __slots__ = ("ch", "fg", "bg", "bold", "reverse")

    def __init__(self, ch=" ", fg=None, bg=None, bold=False, reverse=False):
        self.ch, self.fg, self.bg, self.bold, self.reverse = ch, fg, bg, bold, reverse


SGR = re.compile(r"\x1b\[([0-9;]*)m")
OTHER_CSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def parse(text: str, cols: int, rows: int) -> List[List[Cell]]:
    """ANSI lines (SGR colours only, as `attnscope print` and `tmux capture-pane -e` write them)
    to a grid of cells; other escape sequences are dropped."""
    grid = [[Cell() for _ in range(cols)] for _ in range(rows)]
    fg = bg = None
    bold = reverse = False
    for y, line in enumerate(text.split("\n")[:rows]):
        x, i = 0, 0
        while i < len(line):
            m = SGR.match(line, i)
            if m:
                codes = [int(c) if c else 0 for c in m.group(1).split(";")] if m.group(1) else [0]
                j = 0
                while j < len(codes):
                    c = codes[j]
                    if c == 0:
                        fg = bg = None
                        bold = reverse = False
                    elif c == 1:
                        bold = True
                    elif c == 22:
                        bold = False
                    elif c == 7:
                        reverse = True
                    elif c == 27:
                        reverse = False
                    elif c in (38, 48) and j + 1 < len(codes):
                        if codes[j + 1] == 2 and j + 4 < len(codes):
                            col = tuple(codes[j + 2:j + 5])
                            j += 4
                        elif codes[j + 1] == 5 and j + 2 < len(codes):
                            col = palette256(codes[j + 2])
                            j += 2
                        else:
                            col = None
                        if c == 38:
                            fg = col
                        else:
                            bg = col
                    elif c == 39:
                        fg = None
                    elif c == 49:
                        bg = None
                    elif 30 <= c <= 37:
                        fg = BASE16[c - 30]
                    elif 90 <= c <= 97:
                        fg = BASE16[c - 90 + 8]
                    elif 40 <= c <= 47:
                        bg = BASE16[c - 40]
                    elif 100 <= c <= 107:
                        bg = BASE16[c - 100 + 8]
                    j += 1
                i = m.end()
                continue
            m = OTHER_CSI.match(line, i)
            if m:
                i = m.end()
                continue
            ch = line[i]
            i += 1
            if ch in "\r\x1b":
                continue
            width = 2 if unicodedata.east_asian_width(ch) in ("W", "F") else 1
            if x < cols:
                grid[y][x] = Cell(ch, fg, bg, bold, reverse)
                if width == 2 and x + 1 < cols:
                    grid[y][x + 1] = Cell("", fg, bg, bold, reverse)
            x += width
    return grid


def find_font(name: str) -> str:
    """A monospace TTF by fontconfig's name (fc-match, when what it matches is monospace), else
    Debian's path for DejaVu Sans Mono."""
    try:
        out = subprocess.run(["fc-match", "-f", "%{spacing}|%{file}", name], capture_output=True,
                             text=True).stdout.strip()
        spacing, _, path = out.partition("|")
        if spacing == "100" and os.path.isfile(path):      # FC_MONO
            return path
    except OSError:
        pass
    for p in ("/usr/share/fonts/truetype/dejavu/DejaVuSansMono.ttf", "/usr/share/fonts/TTF/DejaVuSansMono.ttf"):
        if os.path.isfile(p):
            return p
    sys.exit(f"readme_images: no {name} font found: apt-get install fonts-dejavu-core, or give --font FILE.ttf")


class Renderer:
    def __init__(self, font: str, bold_font: Optional[str], fallback: str, size: int):
        self.font = ImageFont.truetype(font, size)
        self.bold = ImageFont.truetype(bold_font, size) if bold_font else self.font
        self.fallback = ImageFont.truetype(fallback, size)
        self.cw = int(round(self.font.getlength("M")))
        self.ch = int(round(size * 1.25))
        self.base = int(round(size * 0.1))
        self._has: Dict[str, bool] = {}
        self._notdef = bytes(self.font.getmask("\uffff"))

    def has(self, ch: str) -> bool:
        if ch not in self._has:
            self._has[ch] = bytes(self.font.getmask(ch)) != self._notdef
        return self._has[ch]

    def draw(self, grid: List[List[Cell]]) -> Image.Image:
        rows, cols = len(grid), len(grid[0])
        cw, chh = self.cw, self.ch
        img = Image.new("RGB", (cw * cols, chh * rows), BG)
        d = ImageDraw.Draw(img)
        for y, row in enumerate(grid):
            for x, c in enumerate(row):
                fg, bg = c.fg or FG, c.bg or BG
                if c.reverse:
                    fg, bg = bg, fg
                x0, y0, x1, y1 = x * cw, y * chh, (x + 1) * cw, (y + 1) * chh
                d.rectangle([x0, y0, x1 - 1, y1 - 1], fill=bg)
                if not c.ch or c.ch == " ":
                    continue
                if self.block(d, c.ch, x0, y0, x1, y1, fg):
                    continue
                font = (self.bold if c.bold else self.font) if self.has(c.ch) else self.fallback
                d.text((x0, y0 + self.base), c.ch, font=font, fill=fg)
        return img

    @staticmethod
    def block(d, ch: str, x0: int, y0: int, x1: int, y1: int, fg) -> bool:
        """Block elements and braille as shapes that fill the cell, as terminals draw them."""
        o = ord(ch)
        w, h = x1 - x0, y1 - y0
        if o == 0x2588:                                   # full block
            d.rectangle([x0, y0, x1 - 1, y1 - 1], fill=fg)
        elif o == 0x2580:                                 # upper half
            d.rectangle([x0, y0, x1 - 1, y0 + h // 2 - 1], fill=fg)
        elif 0x2581 <= o <= 0x2587:                       # lower eighths
            k = o - 0x2580
            d.rectangle([x0, y1 - round(h * k / 8), x1 - 1, y1 - 1], fill=fg)
        elif 0x2589 <= o <= 0x258F:                       # left eighths (7/8 .. 1/8)
            k = 0x2590 - o
            d.rectangle([x0, y0, x0 + max(1, round(w * k / 8)) - 1, y1 - 1], fill=fg)
        elif o == 0x2590:                                 # right half
            d.rectangle([x0 + w // 2, y0, x1 - 1, y1 - 1], fill=fg)
        elif o == 0x2594:                                 # upper eighth
            d.rectangle([x0, y0, x1 - 1, y0 + max(1, h // 8) - 1], fill=fg)
        elif o == 0x2595:                                 # right eighth
            d.rectangle([x1 - max(1, w // 8), y0, x1 - 1, y1 - 1], fill=fg)
        elif 0x2800 <= o <= 0x28FF:                       # braille: 2 x 4 dots
            bits = o - 0x2800
            dots = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (0, 3), (1, 3)]
            r = max(1, w // 6)
            for i, (dx, dy) in enumerate(dots):
                if bits >> i & 1:
                    cx = x0 + (2 * dx + 1) * w // 4
                    cy = y0 + (2 * dy + 1) * h // 8
                    d.ellipse([cx - r, cy - r, cx + r, cy + r], fill=fg)
        else:
            return False
        return True


def render(ansi: str, png: str, cols: int, rows: int, font: str, size: int) -> None:
    bold = font.replace("Mono.ttf", "Mono-Bold.ttf")
    fallback = os.path.join(REPO, "assets", "fonts", "DejaVuSans.ttf")
    r = Renderer(font, bold if os.path.isfile(bold) else None, fallback, size)
    img = r.draw(parse(ansi, cols, rows))
    img.save(png, optimize=True)


def run(args: List[str], **kw) -> subprocess.CompletedProcess:
    p = subprocess.run(args, capture_output=True, text=True, cwd=REPO, **kw)
    if p.returncode != 0:
        sys.exit(f"readme_images: {' '.join(args)} failed ({p.returncode}):\n{p.stderr}")
    return p


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", help="the attnscope binary")
    ap.add_argument("--out", default=os.path.join(REPO, "assets", "readme"))
    ap.add_argument("--ansi", help="render this ANSI screen instead (with --png)")
    ap.add_argument("--png")
    ap.add_argument("--cols", type=int, default=COLS)
    ap.add_argument("--rows", type=int, default=ROWS)
    ap.add_argument("--font", default=None, help="a monospace TTF (default: DejaVu Sans Mono)")
    ap.add_argument("--size", type=int, default=14, help="font size in pixels")
    a = ap.parse_args(argv)
    font = a.font or find_font("DejaVu Sans Mono")
    if a.ansi:
        if not a.png:
            ap.error("--ansi needs --png")
        with open(a.ansi, encoding="utf-8") as f:
            render(f.read(), a.png, a.cols, a.rows, font, a.size)
        print(a.png)
        return 0
    if not a.bin:
        ap.error("--bin (the attnscope binary) or --ansi")
    os.makedirs(a.out, exist_ok=True)
    env = dict(os.environ, COLORTERM="truecolor")
    env.pop("NO_COLOR", None)
    screen = run([a.bin, "print", SAMPLE, "--step", str(STEP), "--width", str(a.cols), "--height", str(a.rows),
                  "--color", "always"], env=env).stdout
    inspector = os.path.join(a.out, "inspector.png")
    render(screen, inspector, a.cols, a.rows, font, a.size)
    written = [inspector]
    with tempfile.TemporaryDirectory() as tmp:
        run([a.bin, "export", SAMPLE, "--step", str(STEP), "--out", tmp])
        for src, dst in ((f"heatmap_action_chefer_mean_step{STEP:04d}.png", "heatmap.png"),
                         (f"frame_agentview_spatial_action_step{STEP:04d}.png", "frame-map.png")):
            p = os.path.join(tmp, src)
            if not os.path.isfile(p):
                sys.exit(f"readme_images: attnscope export wrote no {src} (it wrote {sorted(os.listdir(tmp))})")
            shutil.copyfile(p, os.path.join(a.out, dst))
            written.append(os.path.join(a.out, dst))
    for p in written:
        print(f"{os.path.relpath(p, REPO)}: {os.path.getsize(p) / 1000:.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
