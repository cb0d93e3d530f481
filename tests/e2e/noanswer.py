"""A terminal that answers no capability query, for the tmux end-to-end tests.

    python3 noanswer.py LOG -- COMMAND [ARG...]

Runs COMMAND on a pty of its own inside the terminal it is started in (a tmux pane) and copies
bytes both ways, except that it drops every query COMMAND writes before the outer terminal
sees it: device attributes and status reports (CSI ... c / n), window reports (CSI ... t),
APC and DCS strings (the kitty graphics query), and OSC strings that ask (`?`). So nothing
ever answers, while everything else (drawing, the alternate screen, keys) passes through.
Each dropped sequence is appended to LOG, escaped, one per line, so a test can check the app
did ask. The window size follows the outer terminal. Exits with COMMAND's status.
"""

import fcntl
import os
import pty
import select
import signal
import sys
import termios
import tty

ESC = 0x1B


def write_all(fd, data):
    while data:
        data = data[os.write(fd, data) :]


def copy_winsize(src, dst):
    try:
        size = fcntl.ioctl(src, termios.TIOCGWINSZ, b"\0" * 8)
        fcntl.ioctl(dst, termios.TIOCSWINSZ, size)
    except OSError:
        pass


class Filter:
    """Drops query sequences from a byte stream that may split them across reads."""

    def __init__(self, log):
        self.pending = b""
        self.log = log

    def feed(self, data):
        buf = self.pending + data
        self.pending = b""
        out = bytearray()
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b != ESC:
                out.append(b)
                i += 1
                continue
            if i + 1 >= n:
                self.pending = buf[i:]
                break
            kind = buf[i + 1]
            if kind == ord("["):
                j = i + 2
                while j < n and not (0x40 <= buf[j] <= 0x7E):
                    j += 1
                if j >= n:
                    self.pending = buf[i:]
                    break
                seq = buf[i : j + 1]
                if buf[j] in b"cnt":
                    self.drop(seq)
                else:
                    out += seq
                i = j + 1
            elif kind in b"_P]":
                # A string: up to ST (ESC \) or, for OSC, BEL.
                j = i + 2
                end = None
                while j < n:
                    if buf[j] == 0x07 and kind == ord("]"):
                        end = j + 1
                        break
                    if buf[j] == ESC and j + 1 < n and buf[j + 1] == ord("\\"):
                        end = j + 2
                        break
                    j += 1
                if end is None:
                    self.pending = buf[i:]
                    break
                seq = buf[i:end]
                if kind != ord("]") or b"?" in seq:
                    self.drop(seq)
                else:
                    out += seq
                i = end
            else:
                out += buf[i : i + 2]
                i += 2
        return bytes(out)

    def drop(self, seq):
        with open(self.log, "a") as f:
            f.write(repr(seq)[2:-1] + "\n")


def main():
    args = sys.argv[1:]
    if len(args) < 3 or args[1] != "--":
        sys.exit("usage: noanswer.py LOG -- COMMAND [ARG...]")
    log, cmd = args[0], args[2:]
    open(log, "w").close()
    pid, master = pty.fork()
    if pid == 0:
        os.execvp(cmd[0], cmd)
    stdin, stdout = sys.stdin.fileno(), sys.stdout.fileno()
    copy_winsize(stdin, master)
    signal.signal(signal.SIGWINCH, lambda *_: copy_winsize(stdin, master))
    saved = termios.tcgetattr(stdin)
    tty.setraw(stdin)
    filt = Filter(log)
    try:
        while True:
            try:
                ready, _, _ = select.select([stdin, master], [], [])
            except InterruptedError:
                continue
            if master in ready:
                try:
                    data = os.read(master, 65536)
                except OSError:
                    data = b""
                if not data:
                    break
                write_all(stdout, filt.feed(data))
            if stdin in ready:
                data = os.read(stdin, 65536)
                if not data:
                    break
                write_all(master, data)
    finally:
        termios.tcsetattr(stdin, termios.TCSADRAIN, saved)
    _, status = os.waitpid(pid, 0)
    sys.exit(os.waitstatus_to_exitcode(status) if hasattr(os, "waitstatus_to_exitcode") else 0)


if __name__ == "__main__":
    main()
