#!/usr/bin/env python3
"""Issue 22's benchmarks at π0 size, each against its floor or target in one run (the machine is
shared and noisy: read the ratios). Episodes from benches/make_pi0_episode.py.

    pi0.py full FILE [--steps 1,2] [--reps 5] [--bin target/release/attnscope]
        The readout row of one step from the full tensors (`attnscope relevancy FILE --step S
        --json`, the whole process: open, read, compute, print) against one h5py read of the
        same step's attention and gradient (`f[...][s]` of each, timed alone in a warm
        process: the floor, what a user's script cannot go below), alternated, best of
        --reps each; and the process's peak memory (max RSS) against the step's bytes.
        Targets (issue 22): <= 1.5x the read, <= 1.5x the bytes.
    pi0.py size FILE
        Bytes per step of a reduced episode (the file's size over its steps, and per dataset
        group), and 300 steps of it against 1 GB.
    pi0.py open FILE [--reps 5] [--bin ...]
        Open + first screen: `attnscope print FILE --width 200 --height 60 --color always`
        (the inspector's screen rendered once, timelines of both heatmaps included), the whole
        process, best of --reps. Target: <= 1 s.
    pi0.py summary DIR [--reps 3] [--bin ...]
        `attnscope summary DIR --format json` over the reduced episodes of DIR (e.g. 20 made by
        benches/make_pi0_reduced_set.py), the whole process, against h5py + NumPy computing the
        same shares from the stored rows (checked equal) and against the floor (h5py reading
        the tokens and the one dataset of each file).

Run the episode maker first, e.g. (about 10 s a step here, resumable):
    .venv/bin/python benches/make_pi0_episode.py /work/data/pi0-read/pi0_full4.h5 --steps 4 --full all
    .venv/bin/python benches/make_pi0_episode.py /work/data/pi0-read/pi0_reduced300.h5 --steps 300
"""
import argparse
import os
import resource
import subprocess
import sys
import time


# Starts a command and reports its wall time, peak RSS and CPU time. It runs in a small
# process of its own: a child's peak RSS (ru_maxrss) counts the memory of the process it was
# forked from, and this script holds a whole step after an h5py read (a child forked from it
# directly reports this script's 450 MB as its own peak).
LAUNCH = """
import os, subprocess, sys, time
t = time.perf_counter()
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
_, status, ru = os.wait4(p.pid, 0)
wall = time.perf_counter() - t
err = p.stderr.read().decode()
if os.waitstatus_to_exitcode(status) != 0:
    sys.exit(err)
print(wall, ru.ru_maxrss * 1024, ru.ru_utime + ru.ru_stime)
"""


def run(cmd):
    """Wall time, peak RSS (bytes) and CPU time (user + system, s) of one process."""
    p = subprocess.run([sys.executable, "-c", LAUNCH] + cmd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed: {p.stderr}")
    wall, rss, c = p.stdout.split()
    return float(wall), int(rss), float(c)


def cpu():
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


# One h5py read of a step in a fresh process (after import and open): wall and CPU seconds.
FRESH = """
import resource, sys, time
import h5py
f = h5py.File(sys.argv[1], "r")
k, target = int(sys.argv[2]), sys.argv[3]
a, g = f["steps/attn/self"], f[f"steps/grad/{target}/self"]
ru = resource.getrusage(resource.RUSAGE_SELF)
c, t = ru.ru_utime + ru.ru_stime, time.perf_counter()
x = a[k]
y = g[k]
w = time.perf_counter() - t
ru = resource.getrusage(resource.RUSAGE_SELF)
print(w, ru.ru_utime + ru.ru_stime - c)
"""


def full(a):
    import h5py
    import numpy as np
    f = h5py.File(a.file, "r")
    st = f["steps"]
    targets = list(st["grad"].attrs.get("targets", sorted(st["grad"])))
    target = targets[0]
    kept = list(st["kept"][()]) if "kept" in st else list(range(st["attn/self"].shape[0]))
    steps = [int(s) for s in a.steps.split(",")] if a.steps else kept[:2]
    attn, grad = st["attn/self"], st[f"grad/{target}/self"]
    step_bytes = int(np.prod(attn.shape[1:])) * attn.dtype.itemsize * 2
    print(f"{a.file}: attention {attn.dtype} {attn.shape[1:]}, chunks {attn.chunks}, "
          f"compression {attn.compression}; one step's attention + {target} gradient = "
          f"{step_bytes / 1e6:.1f} MB")
    print("wall: best of the reps; CPU: user + system time, best of the reps (what the load on a "
          "shared machine changes least)")
    print(f"{'step':>5} {'h5py read wall/CPU (s)':>23} {'attnscope row wall/CPU (s)':>27} "
          f"{'ratio wall':>10} {'ratio CPU':>10} {'peak RSS (MB)':>14} {'RSS/step':>9}")
    for s in steps:
        k = kept.index(s)
        # The read in a process of its own, as attnscope's is: its first read faults in fresh
        # memory (a warm process reuses the pages of the read before).
        fresh = []
        for _ in range(a.reps):
            out = subprocess.run([sys.executable, "-c", FRESH, a.file, str(k), target],
                                 capture_output=True, text=True, check=True).stdout.split()
            fresh.append((float(out[0]), float(out[1])))
        fr, fc = min(fresh)
        # The floor: the step's stored bytes (its chunks, where they are unfiltered) read
        # into fresh memory with one pread each, no HDF5.
        spans = chunk_spans(attn, k) + chunk_spans(grad, k)
        reads, rcpu, rows, wcpu, rss, floor, fcpu = [], [], [], [], [], [], []
        fd = os.open(a.file, os.O_RDONLY)
        for _ in range(a.reps):
            c, t = cpu(), time.perf_counter()
            x = attn[k]
            y = grad[k]
            reads.append(time.perf_counter() - t)
            rcpu.append(cpu() - c)
            del x, y
            if spans:
                c, t = cpu(), time.perf_counter()
                buf = np.empty(sum(n for _, n in spans), dtype=np.uint8)
                at = 0
                for off, n in spans:
                    got = os.preadv(fd, [memoryview(buf)[at:at + n]], off)
                    assert got == n
                    at += n
                floor.append(time.perf_counter() - t)
                fcpu.append(cpu() - c)
                del buf
            w, m, c = run([a.bin, "relevancy", a.file, "--step", str(s), "--target", target, "--json"])
            rows.append(w)
            wcpu.append(c)
            rss.append(m)
        os.close(fd)
        r, w, rc, wc = min(reads), min(rows), min(rcpu), min(wcpu)
        print(f"{s:>5} {r:>11.3f} / {rc:>9.3f} {w:>13.3f} / {wc:>11.3f} {w / r:>9.2f}x {wc / rc:>9.2f}x "
              f"{max(rss) / 1e6:>14.0f} {max(rss) / step_bytes:>8.2f}x   (one h5py read, warm process)")
        print(f"{'':>5} {fr:>11.3f} / {fc:>9.3f} {'':>27} {w / fr:>9.2f}x {wc / fc:>9.2f}x"
              f"{'':>25}(h5py's first read in a fresh process)")
        if floor:
            flw, flc = min(floor), min(fcpu)
            print(f"{'':>5} {flw:>11.3f} / {flc:>9.3f} {'':>27} {w / flw:>9.2f}x {wc / flc:>9.2f}x"
                  f"{'':>25}(the floor: the chunks' bytes, one pread each, warm process)")
    print("targets: row <= 1.5x the read; peak memory <= 1.5x the step's bytes")


def chunk_spans(ds, k):
    """(offset, size) of each stored chunk of entry k of a [T, ...] dataset, where every chunk is
    unfiltered (their bytes are the values); [] otherwise."""
    if ds.chunks is None or ds.compression is not None or ds.shuffle:
        return []
    spans = []
    for i in range(ds.id.get_num_chunks()):
        info = ds.id.get_chunk_info(i)
        if info.chunk_offset[0] <= k < info.chunk_offset[0] + ds.chunks[0]:
            spans.append((info.byte_offset, info.size))
    return sorted(spans)


def size(a):
    import h5py
    f = h5py.File(a.file, "r")
    T = f["steps/t"].shape[0]
    total = os.path.getsize(a.file)
    groups = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            key = "/".join(name.split("/")[:2])
            if name.startswith("steps/reduced/readout/"):
                parts = name.split("/")
                key = "steps/reduced/readout/" + ("main" if int(parts[3]) == f["steps/reduced"].attrs["readout"] else "extra")
            groups[key] = groups.get(key, 0) + obj.id.get_storage_size()
    f.visititems(visit)
    print(f"{a.file}: {T} steps, {total / 1e6:.1f} MB, {total / T / 1e6:.3f} MB per step; "
          f"300 steps: {300 * total / T / 1e9:.3f} GB (target <= 1 GB)")
    for k, v in sorted(groups.items(), key=lambda kv: -kv[1]):
        print(f"  {k:<40} {v / T / 1e3:>10.1f} KB per step")


def open_(a):
    times = []
    for _ in range(a.reps):
        w, m, _ = run([a.bin, "print", a.file, "--width", "200", "--height", "60", "--color", "always"])
        times.append((w, m))
    w, m = min(times)
    print(f"open + first screen (attnscope print, 200x60): best {w:.3f} s of {a.reps} "
          f"(all: {', '.join(f'{t:.2f}' for t, _ in times)}), peak {m / 1e6:.0f} MB; target <= 1 s")


def numpy_summary(paths, compute=True):
    """What a user writes with h5py and NumPy for `summary`'s numbers on reduced files: per file
    the stored Chefer rows of the main readout at start layer 0 (one bulk read of
    steps/reduced/readout/<r>/<target>/chefer_mean), the readout's entry zeroed, each input
    group's share per step (the inspector's groups), its mean and last. `compute=False`: the
    reads alone (the floor: open, tokens, the one dataset)."""
    import h5py
    import numpy as np
    out = []
    for p in paths:
        with h5py.File(p, "r") as f:
            lab = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/label"][()]]
            mod = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/modality"][()]]
            cam = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/camera"][()]]
            r = int(f["steps/reduced"].attrs["readout"])
            t = f["steps/reduced"].attrs["targets"][0]
            t = t.decode() if isinstance(t, bytes) else t
            rows = f[f"steps/reduced/readout/{r}/{t}/chefer_mean"][:, 0, :]
        if not compute:
            out.append(rows.shape)
            continue
        names, of = [], []
        count = {}
        for i in range(len(lab)):
            count[(mod[i], cam[i])] = count.get((mod[i], cam[i]), 0) + 1
        for i in range(len(lab)):
            # The inspector's groups: a camera's patches, a modality's tokens; a token alone (or
            # of no modality) by its label.
            alone = count[(mod[i], cam[i])] == 1 or mod[i] == "other"
            key = lab[i] if alone else (cam[i] if cam[i] else mod[i])
            if key not in names:
                names.append(key)
            of.append(names.index(key))
        of = np.array(of)
        x = rows.astype(np.float64)
        x[:, r] = 0.0
        sums = np.stack([x[:, of == k].sum(axis=1) for k in range(len(names))], axis=1)
        shares = sums / sums.sum(axis=1, keepdims=True)
        out.append((names, shares.mean(axis=0), shares[-1]))
    return out


def summary(a):
    import json
    import numpy as np
    paths = sorted(os.path.join(a.file, p) for p in os.listdir(a.file) if p.endswith(".h5"))
    n = len(paths)
    times, np_times, floor_times = [], [], []
    for _ in range(a.reps):
        times.append(run([a.bin, "summary", a.file, "--format", "json"]))
        c, t = cpu(), time.perf_counter()
        mine = numpy_summary(paths)
        np_times.append((time.perf_counter() - t, cpu() - c))
        c, t = cpu(), time.perf_counter()
        numpy_summary(paths, compute=False)
        floor_times.append((time.perf_counter() - t, cpu() - c))
    # The same numbers both ways (float32 rows summed in float64: to 1e-6).
    got = json.loads(subprocess.run([a.bin, "summary", a.file, "--format", "json"], capture_output=True,
                                    text=True, check=True).stdout)["episodes"]
    for e, (names, mean, final) in zip(sorted(got, key=lambda e: e["path"]), mine):
        g = e["targets"][0]
        assert g["groups"] == names, (g["groups"], names)
        assert np.allclose(g["mean_share"], mean, atol=1e-6) and np.allclose(g["final_share"], final, atol=1e-6)
    w = min(x[0] for x in times)
    wc = min(x[2] for x in times)
    m = max(x[1] for x in times)
    nw, nc = min(x[0] for x in np_times), min(x[1] for x in np_times)
    fw, fc = min(x[0] for x in floor_times), min(x[1] for x in floor_times)
    print(f"summary of {n} reduced episodes ({a.file}), best of {a.reps}; the numbers checked equal (1e-6)")
    print(f"  attnscope summary --format json (whole process): {w:.3f} s wall, {wc:.3f} s CPU, peak {m / 1e6:.0f} MB")
    print(f"  h5py + NumPy, bulk read of the stored rows, vectorised shares (in a warm process): "
          f"{nw:.3f} s wall, {nc:.3f} s CPU: attnscope {nw / w:.2f}x as fast (CPU {nc / wc:.2f}x)")
    print(f"  the floor, h5py opening each file and reading the tokens and the one dataset: {fw:.3f} s wall, "
          f"{fc:.3f} s CPU: attnscope at {w / fw:.2f}x the floor (CPU {wc / fc:.2f}x)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["full", "size", "open", "summary"])
    ap.add_argument("file")
    ap.add_argument("--steps", default="")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--bin", default=os.path.join(os.path.dirname(__file__), "..", "target", "release", "attnscope"))
    a = ap.parse_args()
    {"full": full, "size": size, "open": open_, "summary": summary}[a.what](a)


if __name__ == "__main__":
    main()
