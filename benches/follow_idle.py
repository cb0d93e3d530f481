#!/usr/bin/env python3
"""What following a live recording costs the inspector while nothing is written (issue 21): the
CPU time of `attnscope open` on a file a writer holds open and does not extend (followed: a
`stat` every 0.5 s, the writer's process looked for every 5 s), against the same binary on a
finished file (not followed), and the browser over a folder of three idle live files and a
finished one (each live entry looked at every 2 s), each in a tmux pane of its own for
`--seconds`, measured from /proc/<pid>/stat (user + system, the process and its threads) after a
warm-up.

    .venv/bin/python benches/follow_idle.py [--bin target/release/attnscope] [--seconds 30]

Needs tmux, NumPy and h5py (the writer is tests/fixtures/live_writer.py: the recorder's own
durable writer).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        rest = f.read().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / TICK  # utime, stime


def tmux(sock: str, *args: str) -> str:
    return subprocess.run(["tmux", "-L", sock, "-f", "/dev/null", *args], capture_output=True, text=True,
                          check=True).stdout


def measure(binary: str, path: str, seconds: float, name: str) -> float:
    sock = f"follow-idle-{name}-{os.getpid()}"
    what = "" if os.path.isdir(path) else "open "
    tmux(sock, "new-session", "-d", "-s", "b", "-x", "120", "-y", "40",
         f"exec '{binary}' {what}--graphics none '{path}'")
    try:
        pid = int(tmux(sock, "display-message", "-p", "-t", "b", "#{pane_pid}").strip())
        deadline = time.time() + 60
        while not any(w in tmux(sock, "capture-pane", "-p", "-t", "b") for w in (" step ", "episodes in")):
            if time.time() > deadline:
                raise SystemExit(f"{name}: the inspector did not show the file")
            time.sleep(0.1)
        time.sleep(8)  # the status line's message gone, the worker idle
        c0, t0 = cpu_seconds(pid), time.time()
        time.sleep(seconds)
        c1, t1 = cpu_seconds(pid), time.time()
        return (c1 - c0) / (t1 - t0)
    finally:
        subprocess.run(["tmux", "-L", sock, "kill-server"], capture_output=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "attnscope"))
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        folder = os.path.join(d, "folder")
        os.makedirs(folder)
        live, done = os.path.join(folder, "live0.h5"), os.path.join(folder, "done.h5")
        writer = os.path.join(ROOT, "tests", "fixtures", "live_writer.py")
        writers = []
        for i in range(3):
            w = subprocess.Popen([sys.executable, writer, os.path.join(folder, f"live{i}.h5")], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True)
            w.stdin.write("steps 20\n")
            w.stdin.flush()
            assert w.stdout.readline().strip() == "flushed 20"
            writers.append(w)
        subprocess.run([sys.executable, writer, done, "--every", "0", "--steps", "20"], check=True,
                       stdout=subprocess.DEVNULL)
        rows = []
        for r in range(args.reps):
            for name, path in (("followed (live, idle)", live), ("finished (not followed)", done),
                               ("browser (3 idle live)", folder)):
                rows.append((name, measure(args.bin, path, args.seconds, f"{r}{len(rows)}")))
        for w in writers:
            w.stdin.write("close\n")
            w.stdin.flush()
            w.wait()
    for name, share in rows:
        print(f"{name:<26} {100 * share:.2f}% of a core over {args.seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
