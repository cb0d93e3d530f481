"""Files the recorder writes open with h5py and follow FORMAT.md, version 1."""

from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest
import torch

from attnscope_recorder import EpisodeWriter, FormatError, Recorder

from models import TARGETS, NanoPolicy

torch.set_num_threads(1)

LABELS = ["lang", "agentview", "eye_in_hand", "proprio", "action"]
TOKENS = dict(
    label=LABELS,
    modality=["lang", "image", "image", "proprio", "action"],
    camera=["", "agentview", "eye_in_hand", "", ""],
    readout=4,
    mask="causal",
)
PROPRIO = [f"joint_{i}" for i in range(7)] + ["gripper_0", "gripper_1"]
ACTION = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]


def record(path, steps=4, kind=None):
    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    rng = np.random.default_rng(0)
    rec = Recorder(
        policy,
        "blocks.*.attn",
        TARGETS,
        series={
            "action_chunk": lambda out: out["action"][0].repeat(3, 1),
            "action_features": lambda out: out["features"][0],
        },
    )
    with rec:
        rec.begin_episode(
            str(path),
            tokens=TOKENS,
            meta={"env_name": "Test", "task_name": "t", "suite": "s", "agent": "NanoGPT",
                  "language_instruction": "do it", "task_id": 3, "seed": 0, "checkpoint": "none: random init, seed 0"},
            names={"proprio": PROPRIO, "action": ACTION},
            frames_origin="lower",
            kind=kind,
        )
        for t in range(steps):
            with torch.no_grad():
                out = policy(torch.randn(1, 5, 6))
            rec.log(
                frames={"agentview": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                        "eye_in_hand": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)},
                proprio=rng.normal(size=9),
                action=out["action"][0].numpy(),
                reward=float(t == steps - 1),
                success=t == steps - 1,
            )
        rec.end_episode()
    return rec


def _strs(x):
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(x).tolist()]


def check_episode(path):
    """Every required dataset and attr of FORMAT.md, shapes, one step per chunk, gzip."""
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "attnscope.episode"
        assert int(f.attrs["format_version"]) == 1
        assert isinstance(f.attrs["format_version"], (np.integer, int))
        # /tokens
        labels = _strs(f["tokens/label"][()])
        n = len(labels)
        assert _strs(f["tokens/modality"][()]) and all(
            m in ("lang", "image", "proprio", "action", "other") for m in _strs(f["tokens/modality"][()])
        )
        cams = _strs(f["tokens/camera"][()])
        assert len(cams) == n
        readout = int(f["tokens"].attrs["readout"])
        assert 0 <= readout < n
        assert f["tokens"].attrs["mask"] in ("causal", "none")
        # /steps
        attn = f["steps/attn/self"]
        T, L, H, N, N2 = attn.shape
        assert N == N2 == n
        per_step = [attn]
        targets = _strs(f["steps/grad"].attrs["targets"])
        assert targets[:2] == ["action", "action_features"]
        for t in targets:
            g = f[f"steps/grad/{t}/self"]
            assert g.shape == attn.shape
            assert isinstance(f[f"steps/grad/{t}"].attrs["description"], str)
            per_step.append(g)
        for name in ("t", "proprio", "action", "action_chunk", "action_features", "reward", "success"):
            per_step.append(f[f"steps/{name}"])
        assert f["steps/proprio"].shape[1] == len(_strs(f["steps/proprio"].attrs["names"]))
        assert f["steps/action"].shape[1] == len(_strs(f["steps/action"].attrs["names"]))
        assert f["steps/action_chunk"].ndim == 3 and f["steps/action_chunk"].shape[2] == f["steps/action"].shape[1]
        assert f["steps/success"].dtype in (np.uint8, np.bool_)
        t = f["steps/t"][()]
        assert t.dtype.kind in "iu" and np.all(np.diff(t) > 0), "steps/t: increasing integers"
        # /frames: a dataset per camera the tokens name
        for cam in {c for c in cams if c}:
            fr = f[f"frames/{cam}"]
            assert fr.dtype == np.uint8 and fr.ndim == 4 and fr.shape[3] == 3
            assert fr.attrs["origin"] in ("upper", "lower")
            per_step.append(fr)
        for ds in per_step:
            assert ds.shape[0] == T, f"{ds.name}: T={ds.shape[0]}, attn has {T}"
            assert ds.chunks is not None and ds.chunks[0] == 1, f"{ds.name}: chunks {ds.chunks}"
            assert ds.chunks[1:] == ds.shape[1:], f"{ds.name}: one whole step per chunk, got {ds.chunks}"
            assert ds.compression == "gzip", f"{ds.name}: compression {ds.compression}"
            assert ds.shuffle, f"{ds.name}: no shuffle filter"
        # /meta
        for k in ("env_name", "task_name", "suite", "agent", "language_instruction", "checkpoint", "recorder"):
            assert isinstance(f["meta"].attrs[k], str), k
        for k in ("task_id", "seed"):
            assert isinstance(f["meta"].attrs[k], (np.integer, int)), k
        return T, L, H, N


def test_hdf5_follows_format(tmp_path):
    p = tmp_path / "ep.h5"
    rec = record(p, steps=4)
    T, L, H, N = check_episode(p)
    assert (T, L, H, N) == (4, 3, 4, 5)
    with h5py.File(p, "r") as f:
        # The last step on file is the last step recorded.
        np.testing.assert_array_equal(f["steps/attn/self"][-1], rec.last["attn"]["self"])
        np.testing.assert_array_equal(f["steps/grad/action/self"][-1], rec.last["grad"]["action"]["self"])
        assert list(f["steps/success"][()]) == [0, 0, 0, 1]
        assert list(f["steps/t"][()]) == [0, 1, 2, 3]
        # Rows of post-softmax attention sum to one; causal: nothing above the diagonal.
        a = f["steps/attn/self"][()]
        np.testing.assert_allclose(a.sum(-1), 1.0, atol=1e-5)
        assert np.all(np.triu(a, 1) == 0)
        assert f["frames"].attrs["origin"] == "lower"
    assert not (tmp_path / "ep.h5.part").exists()


def test_check_episode_catches_a_bad_file(tmp_path):
    p = tmp_path / "ep.h5"
    record(p, steps=2)
    with h5py.File(p, "a") as f:
        names = f["steps/action"].attrs["names"]
        del f["steps/action"]
        f.create_dataset("steps/action", data=np.zeros((2, 7), np.float32))  # contiguous, no gzip
        f["steps/action"].attrs["names"] = names
    with pytest.raises(AssertionError, match="steps/action: chunks"):
        check_episode(p)


def test_pickle_has_the_same_tree(tmp_path):
    record(tmp_path / "ep.h5", steps=3)
    record(tmp_path / "ep.pkl", steps=3)
    with open(tmp_path / "ep.pkl", "rb") as fh:
        tree = pickle.load(fh)
    assert tree["format"] == "attnscope.episode" and tree["format_version"] == 1
    assert tree["tokens"]["label"] == LABELS and tree["tokens"]["readout"] == 4
    assert tree["steps"]["grad"]["targets"] == ["action", "action_features"]
    assert isinstance(tree["steps"]["grad"]["action"]["description"], str)
    with h5py.File(tmp_path / "ep.h5", "r") as f:
        np.testing.assert_array_equal(tree["steps"]["attn"]["self"], f["steps/attn/self"][()])
        np.testing.assert_array_equal(tree["steps"]["grad"]["action"]["self"], f["steps/grad/action/self"][()])
        np.testing.assert_array_equal(tree["frames"]["agentview"], f["frames/agentview"][()])
        for k, v in f["meta"].attrs.items():
            assert tree["meta"][k] == v
    assert tree["frames"]["origin"] == "lower"


def test_writer_refuses_ragged_steps(tmp_path):
    w = EpisodeWriter(tmp_path / "x.h5", tokens=["a", "b"], targets=["t"])
    a = np.full((1, 1, 2, 2), 0.5, np.float32)
    w.append({"self": a}, {"t": {"self": a}}, series={"reward": 0.0})
    with pytest.raises(FormatError, match="missing"):
        w.append({"self": a}, {"t": {"self": a}})
    with pytest.raises(FormatError, match="shape"):
        w.append({"self": np.zeros((1, 1, 3, 3))}, {"t": {"self": np.zeros((1, 1, 3, 3))}}, series={"reward": 0.0})
    w.abort()
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.part").exists()
    with pytest.raises(FormatError, match="readout"):
        EpisodeWriter(tmp_path / "y.h5", tokens=dict(label=["a"], readout=3))


def test_committed_samples_follow_format():
    import glob
    import os

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    paths = sorted(glob.glob(os.path.join(repo, "samples", "*.h5")))
    if not paths:
        pytest.skip("no samples/*.h5 in the checkout")
    tasks = set()
    outcomes = {}  # task -> the outcomes of the trained policy's samples of it
    untrained = 0
    total = 0
    for p in paths:
        with h5py.File(p, "r") as f:
            reduced = "steps/reduced" in f
        if reduced:
            # The π0-shaped sample: a reduced recording (FORMAT.md "Reduced steps") of 867
            # tokens, 18 layers, 8 heads, no full tensors kept.
            with h5py.File(p, "r") as f:
                r = f["steps/reduced"].attrs
                assert (int(r["layers"]), int(r["heads"]), int(r["tokens"])) == (18, 8, 867), p
                assert "steps/attn" not in f and f["steps/reduced/received"].shape[0] >= 10, p
                assert f["meta"].attrs["suite"] == "libero_90" and f["meta"].attrs["checkpoint"]
            total += os.path.getsize(p)
            continue
        T, L, H, N = check_episode(p)
        # A rollout ends at its success (the trained policy's stove episode: 82 steps).
        assert (L, H, N) == (8, 4, 5) and T >= 50, (p, T, L, H, N)
        with h5py.File(p, "r") as f:
            assert f["meta"].attrs["suite"] == "libero_90"
            assert f["meta"].attrs["task_name"].startswith("KITCHEN_SCENE")
            assert f["meta"].attrs["checkpoint"]
            tasks.add(f["meta"].attrs["task_name"])
            if str(f["meta"].attrs["checkpoint"]).startswith("none"):
                untrained += 1
            else:
                outcomes.setdefault(str(f["meta"].attrs["task_name"]), set()).add(
                    bool(np.asarray(f["steps/success"]).any()))
        total += os.path.getsize(p)
    assert len(paths) >= 3 and len(tasks) >= 2
    # The trained policy's samples show a success and a failure of the same task; the untrained
    # policy's contrast is among them.
    assert any(o == {True, False} for o in outcomes.values()), outcomes
    assert untrained >= 1
    assert total < 40e6, f"samples/ holds {total / 1e6:.1f} MB"


def test_pickle_writes_names_and_per_camera_origin(tmp_path):
    """A dataset with attributes is a dict {"data": array, <attr>: ...} in the pickle
    (FORMAT.md): the series' names and, where cameras differ, each camera's origin."""
    w = EpisodeWriter(tmp_path / "x.pkl", tokens=["a", "b"], targets=["t"],
                      names={"proprio": ["p0", "p1", "p2"]}, frames_origin={"cam_up": "upper", "cam_gl": "lower"})
    a = np.full((1, 1, 2, 2), 0.5, np.float32)
    img = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    for _ in range(2):
        w.append({"self": a}, {"t": {"self": a}}, series={"proprio": np.arange(3.0)},
                 frames={"cam_up": img, "cam_gl": img})
    w.close()
    with open(tmp_path / "x.pkl", "rb") as fh:
        tree = pickle.load(fh)
    pro = tree["steps"]["proprio"]
    assert pro["names"] == ["p0", "p1", "p2"] and pro["data"].shape == (2, 3)
    assert tree["frames"]["cam_up"]["origin"] == "upper" and tree["frames"]["cam_gl"]["origin"] == "lower"
    np.testing.assert_array_equal(tree["frames"]["cam_gl"]["data"][1], img)
    assert "origin" not in tree["frames"]              # no origin for every camera: each has its own
    # The HDF5 twin has the same as attributes.
    w = EpisodeWriter(tmp_path / "x.h5", tokens=["a", "b"], targets=["t"],
                      names={"proprio": ["p0", "p1", "p2"]}, frames_origin={"cam_up": "upper", "cam_gl": "lower"})
    w.append({"self": a}, {"t": {"self": a}}, series={"proprio": np.arange(3.0)}, frames={"cam_up": img, "cam_gl": img})
    w.close()
    with h5py.File(tmp_path / "x.h5", "r") as f:
        assert _strs(f["steps/proprio"].attrs["names"]) == ["p0", "p1", "p2"]
        assert f["frames/cam_gl"].attrs["origin"] == "lower" and f["frames/cam_up"].attrs["origin"] == "upper"


@pytest.mark.parametrize("kind", ["hdf5", "pickle"])
def test_token_mask_places_a_short_step(tmp_path, kind):
    """A step with k of the N tokens: its attention and gradients at `positions`, zeros in the
    other rows and columns, and steps/token_mask."""
    p = tmp_path / ("x.h5" if kind == "hdf5" else "x.pkl")
    w = EpisodeWriter(p, tokens=["lang", "o[-1]", "a[-1]", "o", "a"], targets=["t"], token_mask=True)
    rng = np.random.default_rng(0)
    short = rng.random((2, 3, 3, 3)).astype(np.float32)
    full = rng.random((2, 3, 5, 5)).astype(np.float32)
    w.append({"self": short}, {"t": {"self": 2 * short}}, positions=[0, 3, 4], targets={"t": 1.0})
    w.append({"self": full}, {"t": {"self": 2 * full}}, targets={"t": 2.0})
    with pytest.raises(FormatError, match="outside the 5 tokens"):
        w.append({"self": short}, {"t": {"self": short}}, positions=[0, 3, 5], targets={"t": 1.0})
    w.close()
    if kind == "hdf5":
        with h5py.File(p, "r") as f:
            attn, grad, mask = f["steps/attn/self"][()], f["steps/grad/t/self"][()], f["steps/token_mask"][()]
            assert f["steps/token_mask"].dtype == np.uint8
    else:
        with open(p, "rb") as fh:
            tree = pickle.load(fh)
        attn, grad, mask = tree["steps"]["attn"]["self"], tree["steps"]["grad"]["t"]["self"], tree["steps"]["token_mask"]
    assert mask.tolist() == [[1, 0, 0, 1, 1], [1, 1, 1, 1, 1]]
    idx = np.array([0, 3, 4])
    np.testing.assert_array_equal(attn[0][:, :, idx[:, None], idx[None, :]], short)
    np.testing.assert_array_equal(grad[0][:, :, idx[:, None], idx[None, :]], 2 * short)
    assert not attn[0][:, :, [1, 2], :].any() and not attn[0][:, :, :, [1, 2]].any()
    np.testing.assert_array_equal(attn[1], full)
    with pytest.raises(FormatError, match="without token_mask"):
        EpisodeWriter(tmp_path / "y.h5", tokens=["a", "b"], targets=["t"]).append(
            {"self": short[:, :, :2, :2]}, {"t": {"self": short[:, :, :2, :2]}}, positions=[0, 1])


@pytest.mark.parametrize("kind", ["hdf5", "pickle"])
def test_encoder_decoder_tokens_written(tmp_path, kind):
    """An encoder-decoder step (ACT's layout) with `Tokens(decoder=...)`: /tokens/decoder holds
    the queries' labels and readout, in HDF5 and in the pickle; a step whose decoder or cross
    shape does not match the queries, or an encoder-decoder step without them, is refused."""
    from attnscope_recorder.writer import Tokens

    rng = np.random.default_rng(0)
    n, q = 5, 3
    step = {"encoder": rng.random((2, 2, n, n)), "decoder": rng.random((1, 2, q, q)),
            "cross": rng.random((1, 2, q, n))}
    tok = Tokens(label=[f"e{i}" for i in range(n)], decoder={"label": ["a0", "a1", "a2"], "readout": 1})
    p = tmp_path / ("ep.h5" if kind == "hdf5" else "ep.pkl")
    w = EpisodeWriter(str(p), tok, targets=["action"], kind=kind)
    w.append(step, {"action": step})
    w.close()
    if kind == "hdf5":
        with h5py.File(p, "r") as f:
            assert [x.decode() for x in f["tokens/decoder/label"][()]] == ["a0", "a1", "a2"]
            assert f["tokens/decoder"].attrs["readout"] == 1
            assert f["steps/attn/cross"].shape == (1, 1, 2, q, n)
    else:
        with open(p, "rb") as fh:
            tree = pickle.load(fh)
        assert tree["tokens"]["decoder"] == {"label": ["a0", "a1", "a2"], "readout": 1}
    bad = dict(step, cross=rng.random((1, 2, q + 1, n)))
    w = EpisodeWriter(str(tmp_path / "bad.h5"), tok, targets=["action"], durable=False)
    with pytest.raises(FormatError, match="3 decoder queries"):
        w.append(bad, {"action": bad})
    w.stop()
    w = EpisodeWriter(str(tmp_path / "bad2.h5"), [f"e{i}" for i in range(n)], targets=["action"], durable=False)
    with pytest.raises(FormatError, match="decoder queries' labels"):
        w.append(step, {"action": step})
    w.stop()
    with pytest.raises(FormatError, match="readout 3 is outside"):
        Tokens(label=["e0"], decoder={"label": ["a0", "a1", "a2"], "readout": 3})
