#!/usr/bin/env python3
"""Makes a LeRobot dataset of LIBERO's size for benches/lerobot_dataset.py: codebase v3.0,
1,700 episodes (LIBERO's 1,693), about 161 frames each (273,465 / 1,693), two cameras at
256x256 as AV1 video (LeRobot's default: libsvtav1, g 2, crf 30), 10 fps, state 8 and
action 7 as LIBERO's, all by LeRobot's own code (lerobot 0.4.4 in python/lerobot_venv.sh's
venv):

1. `--base` distinct episodes (default 10) written by LeRobotDataset.create / add_frame /
   save_episode: frames from the scripted LIBERO demonstrations (tests/fixtures/
   libero_scripted, 32x32) turned 180 degrees as LeRobot's LIBERO datasets hold them, scaled
   to 256x256 and given a moving texture so that an AV1 frame costs about what LIBERO's does
   (lerobot/libero: 1.9 GB over 2 x 273,465 frames, 3.5 KB a frame; this one's is printed);
2. that base repeated until 1,700 episodes in v3's packing, as LeRobot's aggregate_datasets
   lays it out (`replicate`: MP4s joined by stream copy into files of up to 200 MB, the rows
   and the episode index re-indexed). Encoding all 547,000 frames with LeRobot's writer would
   take hours on two shared cores (the base's 1,492 frames took 756 s here under load), and
   aggregate_datasets remuxes the growing MP4 for every source (quadratic: 12 s a source by
   the 23rd of 170, growing).

Resumes: a finished step is not done again.  Keep the output out of git (/work/data/...).

    .venv-lerobot/bin/python benches/make_lerobot_dataset.py --out /work/data/lerobot-data/libero_size
"""
import argparse
import json
import os
import shutil
import sys
import time

import h5py
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
DEMO = os.path.join(REPO, "tests", "fixtures", "libero_scripted",
                    "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5")
SIZE = 256
FPS = 10
CAMERAS = [("observation.images.image", "agentview_rgb"),
           ("observation.images.image2", "eye_in_hand_rgb")]


def upscale(img, k):
    """Bilinear k-times upscaling of [H, W, 3] uint8."""
    h, w, _ = img.shape
    ys = (np.arange(h * k) + 0.5) / k - 0.5
    xs = (np.arange(w * k) + 0.5) / k - 0.5
    y0 = np.clip(np.floor(ys).astype(int), 0, h - 1)
    x0 = np.clip(np.floor(xs).astype(int), 0, w - 1)
    y1 = np.clip(y0 + 1, 0, h - 1)
    x1 = np.clip(x0 + 1, 0, w - 1)
    fy = np.clip(ys - y0, 0, 1)[:, None, None]
    fx = np.clip(xs - x0, 0, 1)[None, :, None]
    f = img.astype(np.float32)
    top = f[y0][:, x0] * (1 - fx) + f[y0][:, x1] * fx
    bot = f[y1][:, x0] * (1 - fx) + f[y1][:, x1] * fx
    return top * (1 - fy) + bot * fy


def base(out, n_eps, texture_amp):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if os.path.exists(os.path.join(out, "meta", "info.json")):
        info = json.load(open(os.path.join(out, "meta", "info.json")))
        if info.get("total_episodes") == n_eps:
            print(f"base: {out} has its {n_eps} episodes", flush=True)
            return
    shutil.rmtree(out, ignore_errors=True)
    features = {k: {"dtype": "video", "shape": (SIZE, SIZE, 3),
                    "names": ["height", "width", "channel"]} for k, _ in CAMERAS}
    features["observation.state"] = {"dtype": "float32", "shape": (8,), "names": {"motors": [
        "x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper", "gripper"]}}
    features["action"] = {"dtype": "float32", "shape": (7,), "names": {"motors": [
        "x", "y", "z", "roll", "pitch", "yaw", "gripper"]}}
    ds = LeRobotDataset.create("attnscope/libero_size_base", fps=FPS, features=features,
                               root=out, robot_type="panda", use_videos=True)
    f = h5py.File(DEMO, "r")
    task = json.loads(f["data"].attrs["problem_info"])["language_instruction"].strip()
    demos = [f["data"][d] for d in sorted(f["data"].keys())]
    rng = np.random.default_rng(0)
    texture = rng.normal(0, 1, (SIZE * 2, SIZE * 2, 3)).astype(np.float32)
    t0 = time.time()
    for e in range(n_eps):
        g = demos[e % len(demos)]
        n_src = g["actions"].shape[0]
        length = int(rng.integers(100, 223))  # LIBERO's lengths: mean about 161
        frames = {k: g["obs"][name][:][:, ::-1, ::-1] for k, name in CAMERAS}
        state = np.concatenate([g["obs"]["ee_pos"][:], g["obs"]["ee_ori"][:],
                                g["obs"]["gripper_states"][:]], axis=1).astype(np.float32)
        action = g["actions"][:].astype(np.float32)
        for t in range(length):
            s = min(t * n_src // length, n_src - 1)
            frame = {}
            for ci, (k, _) in enumerate(CAMERAS):
                img = upscale(frames[k][s], SIZE // frames[k].shape[1])
                dx, dy = (t + 7 * e + 31 * ci) % SIZE, (2 * t + 13 * e) % SIZE
                img += texture_amp * texture[dy:dy + SIZE, dx:dx + SIZE]
                frame[k] = np.clip(img, 0, 255).astype(np.uint8)
            frame["observation.state"] = state[s] + np.float32(0.001 * e)
            frame["action"] = action[s]
            frame["task"] = f"{task} (variant {e % 40})"
            ds.add_frame(frame)
        ds.save_episode()
        print(f"base: episode {e + 1}/{n_eps} ({length} frames), {time.time() - t0:.0f} s",
              flush=True)
    ds.finalize()


def aggregate(base_root, out, n_eps, n_base):
    from lerobot.datasets.aggregate import aggregate_datasets

    info_p = os.path.join(out, "meta", "info.json")
    if os.path.exists(info_p) and json.load(open(info_p)).get("total_episodes") == n_eps:
        print(f"aggregate: {out} has its {n_eps} episodes", flush=True)
        return
    shutil.rmtree(out, ignore_errors=True)
    copies = -(-n_eps // n_base)
    t0 = time.time()
    aggregate_datasets(["attnscope/libero_size_base"] * copies, "attnscope/libero_size",
                       roots=[base_root] * copies, aggr_root=out)
    print(f"aggregate: {copies} copies of {n_base} episodes in {time.time() - t0:.0f} s",
          flush=True)


def replicate(base_root, out, n_eps, n_base, video_mb=200):
    """The base repeated until n_eps episodes, in v3's packing, as LeRobot's aggregate_datasets
    lays it out: MP4s joined by stream copy (ffmpeg's concat demuxer, moov first) into files of
    up to `video_mb` MB, the data rows and the episode index re-indexed (episode_index, index,
    dataset_from/to_index, the video file and from/to_timestamp). aggregate_datasets does the
    same but remuxes the growing file for every source dataset: 170 sources took 12 s each by
    the 23rd here, growing, so it is not used for the 1,700."""
    import subprocess
    import tempfile

    import pyarrow as pa
    import pyarrow.parquet as pq

    info_p = os.path.join(out, "meta", "info.json")
    if os.path.exists(info_p) and json.load(open(info_p)).get("total_episodes") == n_eps:
        print(f"replicate: {out} has its {n_eps} episodes", flush=True)
        return
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.time()
    copies = n_eps // n_base
    info = json.load(open(os.path.join(base_root, "meta", "info.json")))
    keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    eps = pq.read_table(os.path.join(base_root, "meta", "episodes", "chunk-000", "file-000.parquet"))
    data = pq.read_table(os.path.join(base_root, "data", "chunk-000", "file-000.parquet"))
    base_frames = data.num_rows
    # Video: per camera, as many copies a file as fit in video_mb.
    place = {}  # (key, copy) -> (file_index, time offset of the copy in that file)
    for k in keys:
        src = os.path.join(base_root, "videos", k, "chunk-000", "file-000.mp4")
        per_file = max(1, int(video_mb * 1e6 // os.path.getsize(src)))
        dur = float(eps[f"videos/{k}/to_timestamp"].to_pylist()[-1])
        d = os.path.join(out, "videos", k, "chunk-000")
        os.makedirs(d)
        for fi, c0 in enumerate(range(0, copies, per_file)):
            n = min(per_file, copies - c0)
            with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as f:
                f.write("".join(f"file '{src}'\n" for _ in range(n)))
                lst = f.name
            subprocess.run(["ffmpeg", "-loglevel", "error", "-y", "-f", "concat", "-safe", "0",
                            "-i", lst, "-c", "copy", "-movflags", "faststart",
                            os.path.join(d, f"file-{fi:03d}.mp4")], check=True)
            os.unlink(lst)
            for j in range(n):
                place[(k, c0 + j)] = (fi, j * dur)
        print(f"replicate: {k}: {copies} copies in {fi + 1} files, {time.time() - t0:.0f} s",
              flush=True)
    # Data: one file, a row group per episode (as LeRobot's writer appends them).
    os.makedirs(os.path.join(out, "data", "chunk-000"))
    ep_col = data["episode_index"].to_numpy()
    w = pq.ParquetWriter(os.path.join(out, "data", "chunk-000", "file-000.parquet"), data.schema)
    for c in range(copies):
        t = data.set_column(data.schema.get_field_index("episode_index"), "episode_index",
                            pa.array(ep_col + c * n_base, pa.int64()))
        t = t.set_column(t.schema.get_field_index("index"), "index",
                         pa.array(data["index"].to_numpy() + c * base_frames, pa.int64()))
        for e in range(n_base):
            w.write_table(t.filter(pa.array(ep_col == e)))
    w.close()
    # The episode index.
    cols = {n: [] for n in eps.schema.names}
    base_cols = eps.to_pydict()
    for c in range(copies):
        for e in range(n_base):
            for n in eps.schema.names:
                v = base_cols[n][e]
                if n == "episode_index":
                    v = v + c * n_base
                elif n in ("dataset_from_index", "dataset_to_index"):
                    v = v + c * base_frames
                for k in keys:
                    fi, off = place[(k, c)]
                    if n == f"videos/{k}/file_index":
                        v = fi
                    elif n in (f"videos/{k}/from_timestamp", f"videos/{k}/to_timestamp"):
                        v = base_cols[n][e] + off
                cols[n].append(v)
    os.makedirs(os.path.join(out, "meta", "episodes", "chunk-000"))
    pq.write_table(pa.table(cols, schema=eps.schema),
                   os.path.join(out, "meta", "episodes", "chunk-000", "file-000.parquet"))
    for f in ("tasks.parquet", "stats.json"):
        shutil.copy(os.path.join(base_root, "meta", f), os.path.join(out, "meta", f))
    info["total_episodes"] = copies * n_base
    info["total_frames"] = copies * base_frames
    info["splits"] = {"train": f"0:{copies * n_base}"}
    with open(info_p, "w") as f:
        json.dump(info, f, indent=4)
    print(f"replicate: {copies} copies of {n_base} episodes in {time.time() - t0:.0f} s",
          flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/work/data/lerobot-data/libero_size")
    ap.add_argument("--episodes", type=int, default=1700)
    ap.add_argument("--base", type=int, default=10)
    ap.add_argument("--texture", type=float, default=7.0,
                    help="amplitude of the moving texture (sets the AV1 bytes a frame)")
    a = ap.parse_args()
    if a.episodes % a.base:
        sys.exit("--episodes must be a multiple of --base")
    base_root = a.out + "_base"
    base(base_root, a.base, a.texture)
    replicate(base_root, a.out, a.episodes, a.base)
    info = json.load(open(os.path.join(a.out, "meta", "info.json")))
    vbytes = 0
    for dp, _, fs in os.walk(os.path.join(a.out, "videos")):
        vbytes += sum(os.path.getsize(os.path.join(dp, x)) for x in fs)
    frames = info["total_frames"]
    print(f"{a.out}: {info['total_episodes']} episodes, {frames} frames, video "
          f"{vbytes / 1e9:.2f} GB = {vbytes / (2 * frames) / 1e3:.2f} KB a frame "
          f"(lerobot/libero: 3.5 KB)")


if __name__ == "__main__":
    main()
