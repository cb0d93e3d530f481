"""A file the recorder writes opens in `attnscope info` and `attnscope relevancy`, and the Rust
relevancy equals the Chefer relevancy computed here from the same tensors.

The binary: $ATTNSCOPE_BIN, else <repo>/target/debug/attnscope or <repo>/target/release/attnscope.
Without one the tests skip, unless ATTNSCOPE_REQUIRE_BIN=1 (CI), where they fail.
"""

from __future__ import annotations

import glob
import json
import os
import subprocess

import h5py
import numpy as np
import pytest

from attnscope_recorder.relevancy import readout_row

from test_format import LABELS, record

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def find_bin():
    env = os.environ.get("ATTNSCOPE_BIN")
    if env:
        if not os.access(env, os.X_OK):
            pytest.fail(f"ATTNSCOPE_BIN={env} is not an executable file")
        return env
    for kind in ("debug", "release"):
        p = os.path.join(REPO, "target", kind, "attnscope")
        if os.access(p, os.X_OK):
            return p
    msg = (f"no attnscope binary: set ATTNSCOPE_BIN or build {REPO}/target/debug/attnscope "
           "(cargo build)")
    if os.environ.get("ATTNSCOPE_REQUIRE_BIN") == "1":
        pytest.fail(msg + "; ATTNSCOPE_REQUIRE_BIN=1 says it must be there")
    pytest.skip(msg)


def run_json(args):
    p = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, f"{' '.join(args)} exited {p.returncode}:\n{p.stderr}"
    try:
        return json.loads(p.stdout)
    except json.JSONDecodeError as e:
        raise AssertionError(f"{' '.join(args)} printed no JSON ({e}):\n{p.stdout[:2000]}")


def _names(xs):
    """A list of names, or of objects with a `name` (or `label`)."""
    out = []
    for x in xs:
        if isinstance(x, dict):
            out.append(x.get("name", x.get("label")))
        else:
            out.append(x)
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The same episode (same seed) as HDF5 and as a pickle."""
    d = tmp_path_factory.mktemp("cli")
    record(d / "ep.h5", steps=5)
    record(d / "ep.pkl", steps=5)
    return str(d / "ep.h5"), str(d / "ep.pkl")


@pytest.fixture(params=["hdf5", "pickle"])
def episode(request, recorded):
    """(the file the CLI opens, its HDF5 twin that h5py reads)."""
    h5, pkl = recorded
    return (h5, h5) if request.param == "hdf5" else (pkl, h5)


def check_info(binary, path, ref=None):
    info = run_json([binary, "info", path, "--json"])
    assert isinstance(info, list) and len(info) == 1, info
    e = info[0]
    with h5py.File(ref or path, "r") as f:
        if "steps/attn/self" in f:
            T, L, H, N, _ = f["steps/attn/self"].shape
            targets = f["steps/grad"].attrs["targets"]
        else:  # a reduced recording without full tensors (FORMAT.md: /steps/reduced)
            r = f["steps/reduced"]
            T, L, H, N = len(f["steps/t"]), int(r.attrs["layers"]), int(r.attrs["heads"]), int(r.attrs["tokens"])
            targets = r.attrs["targets"]
        labels = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/label"][()]]
        targets = [x.decode() if isinstance(x, bytes) else x for x in targets]
        cams = sorted(f["frames"].keys()) if "frames" in f else []
        success = bool(f["steps/success"][()].any()) if "steps/success" in f else None
        task = f["meta"].attrs.get("task_name")
        lang = f["meta"].attrs.get("language_instruction")
    assert os.path.samefile(e["path"], path)
    assert e["kind"]
    assert e["steps"] == T
    toks = e["tokens"]
    assert (toks == N) if isinstance(toks, int) else (_names(toks) == labels), toks
    assert e["layers"] == L and e["heads"] == H
    assert _names(e["targets"]) == targets
    assert sorted(_names(e["cameras"])) == cams
    assert "series" in e
    assert e["success"] == success
    assert e["task_name"] == task and e["language_instruction"] == lang
    assert e["file_size"] == os.path.getsize(path)
    return e


def check_relevancy(binary, path, target=None, ref=None):
    args = [binary, "relevancy", path, "--json"]
    if target is not None:
        args += ["--target", target]
    out = run_json(args)
    assert out["method"] == "chefer", out["method"]
    assert out["heads"] == "mean", out["heads"]
    with h5py.File(ref or path, "r") as f:
        labels = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/label"][()]]
        readout = int(f["tokens"].attrs["readout"])
        tgt = out["target"]
        if target is not None:
            assert tgt == target
        assert out["tokens"] == labels and out["readout"] == readout
        if "steps/attn/self" not in f:
            # A reduced recording: the row is the stored Chefer-mean row of start layer 0,
            # which the recorder computed with the same core (float32), its own entry 0 as
            # readout_row sets it.
            rows = f[f"steps/reduced/readout/{readout}/{tgt}/chefer_mean"]
            k = list(rows.attrs["index"]).index(0)
            assert [s["step"] for s in out["steps"]] == list(range(rows.shape[0]))
            for s in out["steps"]:
                want = rows[s["step"], k].astype(np.float64)
                want[readout] = 0.0
                got = np.asarray(s["row"], dtype=np.float64)
                assert got.shape == want.shape
                np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7 * np.abs(want).max(),
                                           err_msg=f"{path} step {s['step']} target {tgt}")
            return out
        a = f["steps/attn/self"]
        g = f[f"steps/grad/{tgt}/self"]
        assert [s["step"] for s in out["steps"]] == list(range(a.shape[0]))
        for s in out["steps"]:
            want = readout_row(a[s["step"]], g[s["step"]], readout)
            got = np.asarray(s["row"], dtype=np.float64)
            assert got.shape == want.shape
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12,
                                       err_msg=f"{path} step {s['step']} target {tgt}")
    return out


def test_info(episode):
    path, ref = episode
    check_info(find_bin(), path, ref)


def test_relevancy_equals_python_chefer(episode):
    path, ref = episode
    b = find_bin()
    out = check_relevancy(b, path, ref=ref)
    assert out["tokens"] == LABELS
    # The other target too, where the CLI takes --target.
    help_text = subprocess.run([b, "relevancy", "--help"], capture_output=True, text=True).stdout
    if "--target" in help_text:
        other = "action_features" if out["target"] == "action" else "action"
        check_relevancy(b, path, other, ref=ref)


def test_samples_open():
    samples = sorted(glob.glob(os.path.join(REPO, "samples", "*.h5")))
    if not samples:
        pytest.skip("no samples/*.h5 in the checkout")
    b = find_bin()
    for p in samples:
        check_info(b, p)
        check_relevancy(b, p)


def test_pickle_names_and_per_camera_origin_read_as_the_hdf5_twin(tmp_path):
    """The pickle writer's dataset dicts ({"data", "names"}, {"data", "origin"}): the CLI reads
    them as it reads the HDF5 twin's attributes; the frames exported from both are the same
    files, and a lower-origin camera holding the same stored frame comes out flipped."""
    from attnscope_recorder import EpisodeWriter

    b = find_bin()
    paths = {}
    for ext in ("h5", "pkl"):
        rng = np.random.default_rng(0)
        w = EpisodeWriter(tmp_path / f"ep.{ext}",
                          tokens=dict(label=["lang", "up", "gl", "proprio", "action"], camera=["", "up", "gl", "", ""],
                                      modality=["lang", "image", "image", "proprio", "action"]),
                          targets=["action"], names={"proprio": ["p0", "p1"]},
                          frames_origin={"up": "upper", "gl": "lower"})
        img = np.zeros((8, 8, 3), np.uint8)
        img[0] = 255
        for t in range(2):
            a = rng.random((1, 2, 5, 5)).astype(np.float32)
            a /= a.sum(-1, keepdims=True)
            w.append({"self": a}, {"action": {"self": rng.normal(size=a.shape)}},
                     series={"proprio": rng.normal(size=2)}, frames={"up": img, "gl": img}, targets={"action": float(t)})
        w.close()
        paths[ext] = str(tmp_path / f"ep.{ext}")
    out = {}
    for ext, p in paths.items():
        d = tmp_path / f"export_{ext}"
        r = subprocess.run([b, "export", p, "--step", "0", "--out", str(d)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        out[ext] = {c: (d / f"frame_{c}_step0000.png").read_bytes() for c in ("up", "gl")}
    assert out["pkl"] == out["h5"]
    assert out["h5"]["up"] != out["h5"]["gl"]
    check_info(b, paths["pkl"], paths["h5"])


def test_files_with_replay_spatial_film_and_faithfulness_read_as_before(tmp_path):
    """The additive groups (steps/inputs, steps/spatial, steps/film, /faithfulness): a reader that
    does not know them reads the file as before; the HDF5 file and its pickle twin (no
    faithfulness) give `attnscope info` and the Python Chefer rows, as any file."""
    import torch

    from attnscope_recorder.faithfulness import evaluate
    from attnscope_recorder.policies import baku_arch as baku

    b = find_bin()
    torch.manual_seed(0)
    policy = baku.build(seed=0, image_size=32)
    paths = []
    for ext in ("h5", "pkl"):
        rng = np.random.default_rng(0)
        torch.manual_seed(1)
        p = tmp_path / f"ep.{ext}"
        with baku.recorder(policy, replay=True, spatial=True, film=True) as rec:
            rec.begin_episode(str(p), tokens=baku.tokens(), frames_origin="lower")
            for _ in range(3):
                av, eh = (rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(2))
                with torch.no_grad():
                    policy(torch.randn(1, 384), baku.image_to_tensor(av, "lower"), baku.image_to_tensor(eh, "lower"),
                           torch.randn(1, 9))
                rec.log(frames={"agentview": av, "eye_in_hand": eh})
            rec.end_episode()
        paths.append(str(p))
    evaluate(paths[0], baku.recorder(policy, replay=True))
    with h5py.File(paths[0], "r") as f:
        assert "faithfulness" in f and "steps/spatial" in f and "steps/film" in f and "steps/inputs" in f
    check_info(b, paths[0])
    check_relevancy(b, paths[0])
    check_info(b, paths[1], paths[0])
    check_relevancy(b, paths[1], ref=paths[0])
