#!/usr/bin/env python3
"""attnscope against a Python user of lerobot's LeRobotDataset on a LeRobot dataset of
LIBERO's size (benches/make_lerobot_dataset.py), both in one run, printing the ratios:

1. list: every episode with task and length, from opening the folder. attnscope: the catalog
   (what the browser and `info DIR` list), in its process (benches/lerobot_open.rs) and as the
   whole `attnscope info DIR` process. Python: LeRobotDatasetMetadata(root=...) and the
   episodes' task and length columns (imports done before the clock starts: a warm notebook).
2. first screen of an episode: attnscope: open `DIR#episode_<i>`, read its series, decode the
   first frame of both cameras. Python: LeRobotDataset(root=..., episodes=[i]) (metadata
   already loaded), its state and action columns, and ds[0] (both cameras decoded).
3. stepping with frames: every later step's frames of both cameras, in order. attnscope: the
   library's read_frame (what the app's frame worker calls; the terminal encoding is apart).
   Python: ds[t] for each step (LeRobot's own decoding: it seeks to the keyframe for every
   item), and the floor a skilled user would write instead: PyAV decoding the episode's
   frames of both files in one sequential pass.
4. summary over the whole dataset (task, length, success per episode): attnscope `summary DIR`
   (process); Python: the episodes table's columns (the same as 1).

    .venv-lerobot/bin/python benches/lerobot_dataset.py [--root DIR] [--episodes 0,850,1699]

The attnscope binaries are built first (not timed): release, or with --debug the dev profile
(dependencies at opt-level 2, attnscope's own code at 0). Times are wall time on a shared
machine: read the ratios.
"""
import argparse
import json
import os
import subprocess
import sys
import time
import types

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)


def cargo_bench_binary(release):
    cmd = ["cargo", "build", "--bench", "lerobot_open", "--message-format", "json"]
    if release:
        cmd.insert(2, "--release")
    out = subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, text=True).stdout
    for line in out.splitlines():
        m = json.loads(line)
        if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "lerobot_open" \
                and m.get("executable"):
            return m["executable"]
    sys.exit("no lerobot_open bench binary")


def timed(f, n=3):
    best = None
    out = None
    for _ in range(n):
        t = time.perf_counter()
        out = f()
        d = time.perf_counter() - t
        best = d if best is None else min(best, d)
    return best, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default="/work/data/lerobot-data/libero_size")
    ap.add_argument("--episodes", default="0,850,1699")
    ap.add_argument("--debug", action="store_true",
                    help="the dev profile (dependencies at opt-level 2, attnscope's own code at 0)"
                         " instead of release")
    ap.add_argument("--built", nargs=2, metavar=("ATTNSCOPE", "LEROBOT_OPEN"),
                    help="binaries already built (the attnscope binary and the bench's), "
                         "instead of building them")
    a = ap.parse_args()
    eps = [int(x) for x in a.episodes.split(",")]

    release = not a.debug
    if a.built:
        exe, bench = a.built
    else:
        subprocess.run(["cargo", "build", "--quiet"] + (["--release"] if release else []),
                       cwd=REPO, check=True)
        exe = os.path.join(REPO, "target", "release" if release else "debug", "attnscope")
        bench = cargo_bench_binary(release)

    # ---- attnscope ----
    rs = json.loads(subprocess.run([bench, a.root] + [str(e) for e in eps], check=True,
                                   capture_output=True, text=True).stdout)
    info_proc, _ = timed(lambda: subprocess.run([exe, "info", a.root], check=True,
                                                capture_output=True))
    summ_proc, _ = timed(lambda: subprocess.run([exe, "summary", a.root, "--format", "json"],
                                                check=True, capture_output=True))

    # ---- Python: LeRobotDataset ----
    t = time.perf_counter()
    import torchvision.io
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    import av
    import numpy as np
    imports = time.perf_counter() - t
    # Debian's torchvision 0.14 VideoReader has no `container` for lerobot to close.
    if not hasattr(torchvision.io.VideoReader, "container"):
        torchvision.io.VideoReader.container = property(
            lambda self: types.SimpleNamespace(close=lambda: None))
    repo = "attnscope/libero_size"

    def py_list():
        meta = LeRobotDatasetMetadata(repo, root=a.root)
        e = meta.episodes
        return meta, list(zip(e["episode_index"], e["tasks"], e["length"]))

    py_list_t, (meta, rows) = timed(py_list)
    assert len(rows) == rs["listed"], (len(rows), rs["listed"])

    keys = [k for k in meta.video_keys]
    results = []
    for i, r in zip(eps, rs["episodes"]):
        def first():
            ds = LeRobotDataset(repo, root=a.root, episodes=[i])
            cols = ds.hf_dataset.select_columns(["observation.state", "action"])
            _ = np.asarray(cols["observation.state"]), np.asarray(cols["action"])
            item = ds[0]
            _ = [item[k] for k in keys]
            return ds

        py_first, ds = timed(first, 1)
        n = len(ds)
        t = time.perf_counter()
        for s in range(1, n):
            item = ds[s]
            _ = [item[k] for k in keys]
        py_step = time.perf_counter() - t

        # The floor: PyAV, both files, the episode's frames in one sequential pass each.
        ep = meta.episodes[i]

        def pyav_pass():
            got = 0
            for k in keys:
                path = os.path.join(a.root, meta.get_video_file_path(i, k))
                t0, t1 = ep[f"videos/{k}/from_timestamp"], ep[f"videos/{k}/to_timestamp"]
                with av.open(path) as c:
                    st = c.streams.video[0]
                    c.seek(int(t0 / st.time_base), stream=st, backward=True)
                    for fr in c.decode(st):
                        ts = float(fr.pts * st.time_base)
                        if ts < t0 - 1e-4:
                            continue
                        if ts >= t1 - 1e-4:
                            break
                        fr.to_ndarray(format="rgb24")
                        got += 1
            return got

        pyav_t, got = timed(pyav_pass, 1)
        results.append({"episode": i, "steps": n, "attnscope_first": r["first"],
                        "python_first": py_first,
                        "attnscope_steps_per_s": r["steps_per_s"],
                        "python_steps_per_s": (n - 1) / py_step,
                        "pyav_floor_steps_per_s": (got / len(keys)) / pyav_t})

    print(f"dataset: {a.root}: {rs['listed']} episodes; attnscope built "
          f"{'release' if release else 'dev (debug)'}")
    print(f"python imports (not counted): {imports:.2f} s")
    print(f"1. list      attnscope {rs['list'] * 1e3:8.1f} ms (in process), "
          f"{info_proc * 1e3:8.1f} ms (`attnscope info DIR`) | python {py_list_t * 1e3:8.1f} ms"
          f" | python/attnscope {py_list_t / rs['list']:.1f}x (process: "
          f"{py_list_t / info_proc:.1f}x)")
    for r in results:
        print(f"2. first screen, episode {r['episode']} ({r['steps']} steps): attnscope "
              f"{r['attnscope_first'] * 1e3:7.1f} ms | python {r['python_first'] * 1e3:7.1f} ms"
              f" | {r['python_first'] / r['attnscope_first']:.1f}x")
        print(f"3. stepping, episode {r['episode']}: attnscope {r['attnscope_steps_per_s']:6.1f} "
              f"steps/s | LeRobotDataset[i] {r['python_steps_per_s']:6.1f} steps/s "
              f"({r['attnscope_steps_per_s'] / r['python_steps_per_s']:.1f}x) | PyAV sequential "
              f"floor {r['pyav_floor_steps_per_s']:6.1f} steps/s "
              f"({r['attnscope_steps_per_s'] / r['pyav_floor_steps_per_s']:.2f}x)")
    print(f"4. summary   attnscope {rs['summary'] * 1e3:8.1f} ms (in process), "
          f"{summ_proc * 1e3:8.1f} ms (`attnscope summary DIR`) | python (episodes table) "
          f"{py_list_t * 1e3:8.1f} ms | {py_list_t / summ_proc:.1f}x (process)")
    print(json.dumps({"attnscope": rs, "info_process": info_proc, "summary_process": summ_proc,
                      "python_list": py_list_t, "python": results}))


if __name__ == "__main__":
    main()
