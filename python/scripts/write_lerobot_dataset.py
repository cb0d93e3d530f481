#!/usr/bin/env python3
"""Writes a LeRobot dataset with LeRobot's own writer (LeRobotDataset.create, add_frame,
save_episode) from the scripted LIBERO demonstrations of tests/fixtures/libero_scripted/, and
beside it what was written and what LeRobot reads back, for tests/lerobot_written.rs to compare
attnscope's reading with, value by value.

    python write_lerobot_dataset.py --out DIR [--images] [--demo FILE.hdf5]

The installed lerobot decides the layout: 0.4.x writes codebase v3.0; lerobot 0.3.3 (on
PYTHONPATH before it: python/lerobot_venv.sh installs it beside 0.4.4) writes v2.1.

As LeRobot's LIBERO datasets hold them, the frames are the simulator's turned 180 degrees
(the HDF5 demonstrations hold them upside down: `[::-1, ::-1]`, as openpi's converter and
LeRobot's LIBERO wrapper do); the demonstrations' 32x32 frames are repeated 2x to 64x64
(libsvtav1 takes nothing smaller). The state is LeRobot's LIBERO state: eef position (3),
axis-angle (3), gripper (2); the action the demonstration's 7.

Writes into DIR:
  dataset/                        the LeRobot dataset
  expected.json                   {"codebase_version", "fps", "episodes": [{"task", "length",
                                   "state": [[...]], "action": [[...]]}], "cameras": [...]}
  written/<camera>/episode_<e>.rgb     the frames given to add_frame, uint8 [T, H, W, 3]
  lerobot/<camera>/episode_<e>.rgb     the frames LeRobotDataset[i] returns (its video
                                       decoder), as uint8 (round(x * 255))
"""
import argparse
import json
import os
import shutil

import h5py
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
DEMO = os.path.join(REPO, "tests", "fixtures", "libero_scripted",
                    "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5")
CAMERAS = [("observation.images.image", "agentview_rgb"),
           ("observation.images.wrist_image", "eye_in_hand_rgb")]
FPS = 10


def patch_torchvision():
    """Debian's torchvision 0.14 VideoReader (its FFmpeg-backed `video_reader`) has no
    `container`, which lerobot's decode_video_frames_torchvision closes after reading: give it
    one that closes nothing, so LeRobotDataset reads its videos here."""
    import types

    import torchvision.io

    if not hasattr(torchvision.io.VideoReader, "container"):
        torchvision.io.VideoReader.container = property(
            lambda self: types.SimpleNamespace(close=lambda: None))


def axis_angle(ori):
    """LIBERO's eef orientation is already axis-angle in the demos' ee_ori (3)."""
    return np.asarray(ori, np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--images", action="store_true", help="PNG in the Parquet, not video")
    ap.add_argument("--demo", default=DEMO)
    a = ap.parse_args()

    import inspect

    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, CODEBASE_VERSION

    patch_torchvision()
    # lerobot 0.3.3 takes the task beside the frame; 0.4 inside it.
    task_apart = "task" in inspect.signature(LeRobotDataset.add_frame).parameters

    shutil.rmtree(a.out, ignore_errors=True)
    os.makedirs(a.out)
    root = os.path.join(a.out, "dataset")
    kind = "image" if a.images else "video"
    features = {
        key: {"dtype": kind, "shape": (64, 64, 3), "names": ["height", "width", "channel"]}
        for key, _ in CAMERAS
    }
    features["observation.state"] = {
        "dtype": "float32", "shape": (8,),
        "names": {"motors": ["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3",
                             "gripper", "gripper"]}}
    features["action"] = {"dtype": "float32", "shape": (7,), "names": {"motors": [
        "x", "y", "z", "roll", "pitch", "yaw", "gripper"]}}
    ds = LeRobotDataset.create("attnscope/libero_scripted", fps=FPS, features=features,
                               root=root, robot_type="panda", use_videos=not a.images)
    f = h5py.File(a.demo, "r")
    task = json.loads(f["data"].attrs["problem_info"])["language_instruction"].strip()
    demos = sorted(f["data"].keys(), key=lambda d: int(d.split("_")[1]))
    expected = {"codebase_version": CODEBASE_VERSION, "lerobot": lerobot.__version__,
                "fps": FPS, "episodes": [], "cameras": [k for k, _ in CAMERAS]}
    written = {k: [] for k, _ in CAMERAS}
    for d in demos:
        g = f["data"][d]
        obs = g["obs"]
        n = g["actions"].shape[0]
        state = np.concatenate([obs["ee_pos"][:], axis_angle(obs["ee_ori"][:]),
                                obs["gripper_states"][:]], axis=1).astype(np.float32)
        action = g["actions"][:].astype(np.float32)
        frames = {}
        for key, name in CAMERAS:
            raw = obs[name][:]
            turned = raw[:, ::-1, ::-1]
            frames[key] = np.ascontiguousarray(turned.repeat(2, axis=1).repeat(2, axis=2))
            written[key].append(frames[key])
        for t in range(n):
            frame = {key: frames[key][t] for key, _ in CAMERAS}
            frame["observation.state"] = state[t]
            frame["action"] = action[t]
            if task_apart:
                ds.add_frame(frame, task=task)
            else:
                frame["task"] = task
                ds.add_frame(frame)
        ds.save_episode()
        expected["episodes"].append({"task": task, "length": int(n),
                                     "state": state.tolist(), "action": action.tolist()})
    if hasattr(ds, "finalize"):
        ds.finalize()
    for key, _ in CAMERAS:
        d = os.path.join(a.out, "written", key.split(".")[-1])
        os.makedirs(d)
        for e, fr in enumerate(written[key]):
            fr.tofile(os.path.join(d, f"episode_{e}.rgb"))
    # What LeRobot itself reads back (its default video backend here: PyAV).
    back = LeRobotDataset("attnscope/libero_scripted", root=root)
    start = 0
    for e, ep in enumerate(expected["episodes"]):
        for key, _ in CAMERAS:
            out = np.stack([
                (back[start + t][key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
                for t in range(ep["length"])])
            d = os.path.join(a.out, "lerobot", key.split(".")[-1])
            os.makedirs(d, exist_ok=True)
            out.tofile(os.path.join(d, f"episode_{e}.rgb"))
        start += ep["length"]
    with open(os.path.join(a.out, "expected.json"), "w") as fh:
        json.dump(expected, fh)
    print(f"wrote {root} ({CODEBASE_VERSION}, lerobot {lerobot.__version__}, {kind})")


if __name__ == "__main__":
    main()
