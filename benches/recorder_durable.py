#!/usr/bin/env python3
"""What durability costs the recorder (issue 21): the cost of a recorded BAKU step with the
durable writer (HDF5 SWMR, flushed every `flush_interval` s; the default) against the writer
without it (`durable=False`: written as ep.h5.part, renamed at the end), in one run, interleaved.

    .venv-torch/bin/python benches/recorder_durable.py [--steps 60] [--reps 3] [--dir DIR]

Two measurements, each with CPU time (this process and its threads) and wall time, median over
the repetitions, and the ratio to `durable=False`:
1. a whole recorded step: the BAKU-architecture policy (attnscope_recorder.policies.baku_arch,
   128 x 128 frames, random init), its forward and the two targets' gradients, two cameras'
   frames, proprio and action logged, the step written; recorded as baku_eval records
   (`plain`), and with the replay inputs, spatial maps and FiLM (`everything`, the most a step
   writes);
2. the writer alone: the same steps' rows appended to an `EpisodeWriter` (what durability
   changes), per step.
Configurations: off (`durable=False`), on with the default interval (1 s), on with a flush after
every step (`flush_interval=0`).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "python"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from attnscope_recorder.checks import TargetWarning  # noqa: E402
from attnscope_recorder.policies import baku_arch as baku  # noqa: E402
from attnscope_recorder.writer import EpisodeWriter  # noqa: E402

CONFIGS = [("off", dict(durable=False)), ("on, 1 s", dict(durable=True, flush_interval=1.0)),
           ("on, every step", dict(durable=True, flush_interval=0.0))]


def inputs(steps, size, seed=0):
    rng = np.random.default_rng(seed)
    return [(torch.from_numpy(rng.normal(size=(1, 384)).astype(np.float32)),
             rng.integers(0, 255, (size, size, 3), dtype=np.uint8), rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
             torch.from_numpy(rng.normal(size=(1, 9)).astype(np.float32))) for _ in range(steps)]


def record(policy, steps, path, everything, kw):
    """One recorded episode; (CPU s, wall s) per step, the file's size."""
    rec = baku.recorder(policy, replay=everything, spatial=everything, film=everything)
    with rec:
        rec.begin_episode(path, tokens=baku.tokens(), frames_origin="lower", **kw)
        c0, w0 = time.process_time(), time.perf_counter()
        for lang, av, eh, pr in steps:
            with torch.no_grad():
                out = policy(lang, baku.image_to_tensor(av, "lower"), baku.image_to_tensor(eh, "lower"), pr)
            rec.log(frames={"agentview": av, "eye_in_hand": eh}, proprio=pr[0].numpy(), action=out["action"][0].numpy())
        rec.end_episode()
        c1, w1 = time.process_time(), time.perf_counter()
    return (c1 - c0) / len(steps), (w1 - w0) / len(steps), os.path.getsize(path)


def rows_of(policy, steps, everything):
    """The rows a recorder hands its writer, captured once (append's arguments)."""
    rows = []

    class Capture(EpisodeWriter):
        def append(self, *a, **k):
            rows.append((a, k))

    import attnscope_recorder.recorder as recmod

    real = recmod.EpisodeWriter
    recmod.EpisodeWriter = Capture
    try:
        with tempfile.TemporaryDirectory() as d:
            rec = baku.recorder(policy, replay=everything, spatial=everything, film=everything)
            with rec:
                w = rec.begin_episode(os.path.join(d, "x.h5"), tokens=baku.tokens(), frames_origin="lower",
                                      durable=False)
                for lang, av, eh, pr in steps:
                    with torch.no_grad():
                        out = policy(lang, baku.image_to_tensor(av, "lower"), baku.image_to_tensor(eh, "lower"), pr)
                    rec.log(frames={"agentview": av, "eye_in_hand": eh}, proprio=pr[0].numpy(),
                            action=out["action"][0].numpy())
                rec._flush()
                attrs = dict(w._attrs)
                rec.writer.abort()
                rec.writer = None
    finally:
        recmod.EpisodeWriter = real
    return rows, attrs


def write(rows, attrs, path, kw):
    w = EpisodeWriter(path, baku.tokens(), targets=["action", "action_features"], frames_origin="lower", **kw)
    for p, a in attrs.items():
        w.set_attrs(p, **a)
    c0, w0 = time.process_time(), time.perf_counter()
    for a, k in rows:
        w.append(*a, **k)
    w.close()
    c1, w1 = time.process_time(), time.perf_counter()
    return (c1 - c0) / len(rows), (w1 - w0) / len(rows), os.path.getsize(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--size", type=int, default=128, help="frame size (BAKU: 128)")
    ap.add_argument("--dir", default=None, help="where the files go (default: a temporary directory)")
    args = ap.parse_args()
    warnings.simplefilter("ignore", TargetWarning)
    torch.set_num_threads(1)
    policy = baku.build(seed=0, image_size=args.size)
    steps = inputs(args.steps, args.size)
    tmp = tempfile.TemporaryDirectory(dir=args.dir)
    fs = os.statvfs(tmp.name)
    print(f"files in {tmp.name} ({fs.f_bsize}-byte blocks); torch {torch.__version__}, 1 thread; "
          f"{args.steps} steps x {args.reps} repetitions, interleaved; load {os.getloadavg()[0]:.1f}")
    for what in ("plain", "everything"):
        everything = what == "everything"
        rows, attrs = rows_of(policy, steps, everything)
        for part, fn in (("recorded step", lambda p, kw: record(policy, steps, p, everything, kw)),
                         ("writer only", lambda p, kw: write(rows, attrs, p, kw))):
            got = {name: [] for name, _ in CONFIGS}
            for r in range(args.reps):
                for name, kw in CONFIGS:
                    p = os.path.join(tmp.name, f"{what}-{r}-{name.split(',')[0]}-{len(got[name])}.h5")
                    got[name].append(fn(p, kw))
                    os.remove(p)
            base_c = statistics.median(x[0] for x in got["off"])
            base_w = statistics.median(x[1] for x in got["off"])
            print(f"\n{what}, {part} (ms per step; ratio to off)")
            print(f"  {'durability':16s} {'CPU':>8s} {'ratio':>7s} {'wall':>8s} {'ratio':>7s} {'file':>9s}")
            for name, _ in CONFIGS:
                c = statistics.median(x[0] for x in got[name])
                w = statistics.median(x[1] for x in got[name])
                size = got[name][0][2]
                print(f"  {name:16s} {c * 1e3:8.2f} {c / base_c:6.3f}x {w * 1e3:8.2f} {w / base_w:6.3f}x "
                      f"{size / 1e6:7.2f} MB")
    print(f"\nload {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
