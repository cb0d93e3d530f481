"""Faithfulness by replay and knockout (issue 14): replay equality, the knockout against an
independent masked-softmax forward, batched == unbatched, the measures on models built to have a
known answer, the areas and Shapley values against plain NumPy and itertools, and the messages."""

from __future__ import annotations

import itertools
import math
import os

import h5py
import numpy as np
import pytest
import torch

from attnscope_recorder import Recorder, relevancy as ref
from attnscope_recorder.faithfulness import FaithfulnessError, KEYS, evaluate
from attnscope_recorder.faithfulness import main as faith_main
from attnscope_recorder.policies import baku_arch as baku
from attnscope_recorder.replay import InputReader, Replayer, ReplayError

from faith_models import TARGETS as FTARGETS, disagreeing_policy, nano_knockout_forward, one_token_policy
from models import TARGETS, NanoPolicy

torch.set_num_threads(1)

N5 = dict(label=["lang", "agentview", "eye_in_hand", "proprio", "action"],
          modality=["lang", "image", "image", "proprio", "action"], readout=4, mask="causal")


def nano_recorder(policy, **kw):
    return Recorder(policy, "blocks.*.attn", TARGETS, replay=True, action=lambda out: out["action"][0], **kw)


def record_nano(path, steps=3, seed=0, policy=None):
    torch.manual_seed(seed)
    policy = policy or NanoPolicy().eval()
    rec = nano_recorder(policy)
    xs = []
    with rec:
        rec.begin_episode(str(path), tokens=N5)
        for _ in range(steps):
            x = torch.randn(1, 5, 6)
            xs.append(x)
            with torch.no_grad():
                out = policy(x)
            rec.log(action=out["action"][0].numpy())
        rec.end_episode()
    return policy, rec, xs


def record_fixed(path, policy, x, steps=2, n=None):
    n = n or x.shape[1]
    labels = [f"t{i}" for i in range(n - 1)] + ["action"]
    rec = Recorder(policy, "attn", FTARGETS, replay=True, action=lambda out: out["action"][0])
    with rec:
        rec.begin_episode(str(path), tokens=dict(label=labels, readout=n - 1, mask="none"))
        for _ in range(steps):
            with torch.no_grad():
                policy(x)
        rec.end_episode()
    return Recorder(policy, "attn", FTARGETS, replay=True, action=lambda out: out["action"][0])


def test_replay_inputs_on_file_and_replay_reproduces_the_recording(tmp_path):
    p = tmp_path / "ep.h5"
    policy, rec, xs = record_nano(p, steps=3)
    with h5py.File(p, "r") as f:
        g = f["steps/inputs"]
        assert g.attrs["module"] == ""
        assert list(g.attrs["args"]) == ["x"]
        assert g["x"].dtype == np.float32 and g["x"].shape == (3, 1, 5, 6)
        for t, x in enumerate(xs):
            np.testing.assert_array_equal(g["x"][t], x.numpy())
        reader = InputReader(f)
        recorded = {t: f[f"steps/target/{t}"][()] for t in ("action", "action_features")}
        with Replayer(nano_recorder(policy)) as R:
            for t in range(3):
                o = R.run(reader.step(t))
                for name, v in recorded.items():
                    assert abs(o.values[name][0] - v[t]) <= 1e-6 * abs(v[t]), (name, t)
                np.testing.assert_allclose(o.action[0], reader.action(t), rtol=1e-6, atol=1e-9)
    summary = evaluate(str(p), nano_recorder(policy))
    with h5py.File(p, "r") as f:
        g = f["faithfulness"]
        assert g.attrs["replay"] == "passed"
        for t in ("action", "action_features"):
            assert 0 <= g.attrs[f"replay_target_{t}"] <= 1e-6
        assert g.attrs["replay_action"] <= 1e-6
        assert list(g.attrs["methods"]) == [k for k, _, _ in KEYS] + ["shapley"]
        assert g["k"].shape == (3, 5) and (g["k"][()] == np.arange(5)).all()
        for t in ("action", "action_features"):
            for key in list(g.attrs["methods"]):
                for c in ("deletion", "insertion", "deletion_action", "insertion_action"):
                    d = g[f"{t}/{key}/{c}"][()]
                    assert d.shape == (3, 5) and np.isfinite(d).all() and (d[:, 0] == 0).all()
            assert set(g[t].attrs["ranking"]) == {k for k, _, _ in KEYS}
    assert set(summary) == {"action", "action_features"}


def test_knockout_equals_a_masked_softmax_forward_and_batched_equals_unbatched(tmp_path):
    """Every subset of the 4 removable tokens, replayed through the recorder's hooks in one batch
    and one at a time, against NanoPolicy written out with -inf logits at the removed keys."""
    p = tmp_path / "ep.h5"
    policy, rec, xs = record_nano(p, steps=2)
    subsets = [np.array([bool(m >> j & 1) for j in range(4)] + [False]) for m in range(16)]
    with h5py.File(p, "r") as f, Replayer(nano_recorder(policy)) as R:
        reader = InputReader(f)
        for t in range(2):
            inp = reader.step(t)
            batched = R.run(inp, np.stack(subsets))
            for i, rem in enumerate(subsets):
                one = R.run(inp, rem[None])
                for name in ("action", "action_features"):
                    assert abs(batched.values[name][i] - one.values[name][0]) <= 1e-6 * max(1e-6, abs(one.values[name][0]))
                with torch.no_grad():
                    want = nano_knockout_forward(policy, xs[t], torch.from_numpy(rem))
                np.testing.assert_allclose(one.action[0], want["action"][0].numpy(), rtol=1e-5, atol=1e-6)
                np.testing.assert_allclose(one.values["action"][0], float(0.5 * want["action"][0].pow(2).sum()),
                                           rtol=1e-5, atol=1e-7)
            # Token 0 knocked out leaves its own causal row without keys: counted, never NaN.
            o = R.run(inp, np.array([[True, False, False, False, False]]))
            assert o.zero_removed == 3 * 4 and o.zero_kept == 0
            assert all(np.isfinite(v).all() for v in o.values.values())


def test_areas_curves_and_shapley_against_plain_numpy(tmp_path):
    p = tmp_path / "ep.h5"
    policy, rec, xs = record_nano(p, steps=2)
    evaluate(str(p), nano_recorder(policy))

    def y(t, removed, what):
        with torch.no_grad():
            out = nano_knockout_forward(policy, xs[t], torch.tensor(list(removed) + [False]))
        return (float(0.5 * out["action"][0].pow(2).sum()) if what == "target" else out["action"][0].numpy().astype(np.float64))

    with h5py.File(p, "r") as f:
        g = f["faithfulness"]
        k = g["k"][()]
        for t in range(2):
            ks = k[t][k[t] >= 0]
            m = int(g["n_removable"][t])
            assert m == 4 and list(ks) == [0, 1, 2, 3, 4]
            row = ref.episode_rows(str(p), "action", method="chefer", heads="mean")[t][:4]
            order = sorted(range(4), key=lambda j: (-row[j], j))
            np.testing.assert_array_equal(g["action/chefer_mean/order"][t][:4], order)
            y0, a0 = y(t, [False] * 4, "target"), y(t, [False] * 4, "action")
            dele, dele_a = [], []
            for kk in ks:
                rem = [j in order[:kk] for j in range(4)]
                dele.append(abs(y(t, rem, "target") - y0) / abs(y0))
                dele_a.append(np.linalg.norm(y(t, rem, "action") - a0) / np.linalg.norm(a0))
            np.testing.assert_allclose(g["action/chefer_mean/deletion"][t], dele, rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(g["action/chefer_mean/deletion_action"][t], dele_a, rtol=1e-4, atol=1e-6)
            x = ks / m
            trapz = getattr(np, "trapezoid", None) or np.trapz
            for key in [kk for kk, _, _ in KEYS] + ["shapley"]:
                for c in ("deletion", "insertion"):
                    np.testing.assert_allclose(g[f"action/{key}/{c}_area"][t], trapz(g[f"action/{key}/{c}"][t], x), rtol=1e-6)
                np.testing.assert_allclose(g[f"action/{key}/gap"][t],
                                           g[f"action/{key}/deletion_area"][t] - g[f"action/{key}/insertion_area"][t], atol=1e-6)
            # Shapley by the definition, every coalition, from the independent forward.
            v = {S: y(t, [j not in S for j in range(4)], "target") for r in range(5) for S in itertools.combinations(range(4), r)}
            phi = np.zeros(4)
            for j in range(4):
                for S, val in v.items():
                    if j in S:
                        continue
                    S2 = tuple(sorted(S + (j,)))
                    phi[j] += math.factorial(len(S)) * math.factorial(4 - len(S) - 1) / math.factorial(4) * (v[S2] - val)
            np.testing.assert_allclose(g["action/shapley/values"][t][:4], phi, rtol=1e-4, atol=1e-7)
            assert g["action/shapley/values"][t][4] == 0 and g["action/shapley/exact"][t] == 1
            np.testing.assert_allclose(phi.sum(), y0 - v[()], rtol=1e-5)
            # The random baseline: 16 orders; its area is the mean of theirs.
            assert g["action/random/area_std"][t] >= 0
            assert g["action/random/deletion_mean"][t][0] == 0


def test_sampled_shapley_agrees_with_exact_within_its_stated_error(tmp_path):
    p = tmp_path / "ep.h5"
    policy, rec, xs = record_nano(p, steps=2)
    evaluate(str(p), nano_recorder(policy), methods=["raw"])
    with h5py.File(p, "r") as f:
        exact = f["faithfulness/action/shapley/values"][()]
    evaluate(str(p), nano_recorder(policy), methods=["raw"], exact_max_tokens=0, shapley_permutations=400)
    with h5py.File(p, "r") as f:
        g = f["faithfulness/action/shapley"]
        assert (g["exact"][()] == 0).all() and f["faithfulness"].attrs["shapley_permutations"] == 400
        est, se = g["values"][()], g["stderr"][()]
    assert (se[:, :4] > 0).all() and (se[:, 4] == 0).all()
    assert (np.abs(est - exact) <= 4 * se + 1e-9).all(), (est, exact, se)
    # Efficiency holds for every permutation, so for their mean: sum phi = y(all) - y(none).
    np.testing.assert_allclose(est.sum(1), exact.sum(1), rtol=1e-4)


def test_a_model_whose_output_depends_on_one_token(tmp_path):
    policy, x = one_token_policy(n=6, j=2)
    p = tmp_path / "one.h5"
    rec = record_fixed(p, policy, x, steps=2)
    summary = evaluate(str(p), rec)
    good = [k for k, _, _ in KEYS]
    with h5py.File(p, "r") as f:
        g = f["faithfulness/action"]
        for t in range(2):
            phi = g["shapley/values"][t]
            assert abs(phi[2]) > 0 and np.abs(np.delete(phi, 2)).max() <= 1e-6 * abs(phi[2])
            for key in good:
                assert g[f"{key}/order"][t][0] == 2, key
                assert g[f"{key}/top1"][t] == 1.0, key
                # Token 2 first: the whole deviation at k = 1; last in the insertion order.
                dele = g[f"{key}/deletion"][t]
                np.testing.assert_allclose(dele[1:], dele[-1], rtol=1e-5)
                ins = g[f"{key}/insertion"][t]
                assert np.allclose(ins[:-1], 0, atol=1e-6) and ins[-1] > 0
            assert g["shapley/top1"][t] == 1.0
    s = summary["action"]
    for key in good:
        assert s[key]["gap"] == pytest.approx(s["shapley"]["gap"], rel=1e-5)
        assert s[key]["deletion_area"] > s["random"]["area_mean"] + s["random"]["area_std"], key
    assert s["random"]["area_std"] > 0


def test_a_model_where_attention_and_gradient_disagree(tmp_path):
    policy, x = disagreeing_policy()
    p = tmp_path / "dis.h5"
    rec = record_fixed(p, policy, x, steps=1)
    evaluate(str(p), rec)
    raw = ref.episode_rows(str(p), "action", method="raw")[0]
    chefer = ref.episode_rows(str(p), "action", method="chefer")[0]
    assert int(np.argmax(raw[:4])) == 1 and int(np.argmax(chefer[:4])) == 3   # they disagree
    with h5py.File(p, "r") as f:
        g = f["faithfulness/action"]
        phi = np.abs(g["shapley/values"][0][:4])
        assert int(np.argmax(phi)) == 3                                          # the truth: token 3
        assert g["chefer_mean/top1"][0] == 1.0 and g["raw/top1"][0] == 0.0
        assert g["chefer_mean/spearman"][0] > 0.9 > g["raw/spearman"][0]
        assert g["chefer_mean"].attrs["top1"] == 1.0 and g["raw"].attrs["top1"] == 0.0


def test_the_bundled_policy_command_line_and_a_rerun_replaces_the_group(tmp_path, capsys):
    torch.manual_seed(0)
    policy = baku.build(seed=0, image_size=32)
    p = tmp_path / "b.h5"
    rng = np.random.default_rng(0)
    with baku.recorder(policy, replay=True) as rec:
        rec.begin_episode(str(p), tokens=baku.tokens())
        for _ in range(2):
            with torch.no_grad():
                policy(torch.randn(1, 384), torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32), torch.randn(1, 9))
            rec.log(frames={"agentview": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)})
        rec.end_episode()
    with h5py.File(p, "r") as f:
        assert f["steps/inputs/obs_tokens"].shape == (2, 1, 4, 512) and f["steps/inputs"].attrs["module"] == "actor"
    assert faith_main([str(p), "--policy", "baku-arch", "--seed", "0", "--json"]) == 0
    size1 = os.path.getsize(p)
    assert faith_main([str(p), "--policy", "baku-arch", "--seed", "0"]) == 0
    # The group is replaced, not added again (the rewritten file may be smaller: the recorder's
    # SWMR file keeps some free space that a copy leaves out).
    assert os.path.getsize(p) < size1 + 4096
    with h5py.File(p, "r") as f:
        assert f["faithfulness"].attrs["module"] == "actor"
        assert f["faithfulness/action/chefer_mean/deletion"].shape == (2, 5)
    # Another seed is another policy: refused, the difference named, the file untouched.
    before = open(p, "rb").read()
    assert faith_main([str(p), "--policy", "baku-arch", "--seed", "1"]) == 1
    err = capsys.readouterr().err
    assert "differs from the recording at step 0" in err and "relative difference" in err
    assert open(p, "rb").read() == before


def test_messages(tmp_path):
    from test_format import record

    p = tmp_path / "plain.h5"
    record(p, steps=2)
    torch.manual_seed(0)
    with pytest.raises(ReplayError, match=r"no replay inputs \(steps/inputs\): record the episode with "
                                          r"Recorder\(\.\.\., replay=True\)"):
        evaluate(str(p), nano_recorder(NanoPolicy().eval()))
    q = tmp_path / "ep.h5"
    policy, rec, xs = record_nano(q, steps=1)
    torch.manual_seed(5)
    with pytest.raises(FaithfulnessError, match=r"target 'action' recorded .* replayed .*relative difference"):
        evaluate(str(q), nano_recorder(NanoPolicy().eval()))
    with pytest.raises(FaithfulnessError, match="not a policy faithfulness knows"):
        evaluate(str(q), NanoPolicy())
    with pytest.raises(FaithfulnessError, match="method 'bogus'"):
        evaluate(str(q), nano_recorder(policy), methods=["bogus"])
    r = nano_recorder(policy)
    with r, pytest.raises(ReplayError, match="leave the with block"):
        Replayer(r)
    with pytest.raises(FaithfulnessError, match="no such file"):
        evaluate(str(tmp_path / "none.h5"), nano_recorder(policy))


@pytest.mark.parametrize("kind", ["hdf5", "pickle"])
def test_replay_inputs_of_a_growing_window(tmp_path, kind):
    """A step's inputs of another size than the first's (a history window that fills up): stored
    from index 0, zeros past the step's extent, `_shape_<name>` per step; HDF5 and pickle alike;
    and the faithfulness of the HDF5 file over each step's present tokens."""
    import pickle

    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    rec = nano_recorder(policy, token_positions=lambda n: list(range(5 - n, 5)))
    p = tmp_path / ("ep.h5" if kind == "hdf5" else "ep.pkl")
    xs = [torch.randn(1, n, 6) for n in (3, 4, 5, 5)]
    with rec:
        rec.begin_episode(str(p), tokens=N5)
        for x in xs:
            with torch.no_grad():
                policy(x)
        rec.end_episode()
    if kind == "hdf5":
        with h5py.File(p, "r") as f:
            x, shapes, mask = f["steps/inputs/x"][()], f["steps/inputs/_shape_x"][()], f["steps/token_mask"][()]
    else:
        with open(p, "rb") as fh:
            tree = pickle.load(fh)
        x, shapes, mask = tree["steps"]["inputs"]["x"], tree["steps"]["inputs"]["_shape_x"], tree["steps"]["token_mask"]
        assert list(tree["steps"]["inputs"]["args"]) == ["x"]
    assert x.shape == (4, 1, 5, 6)
    np.testing.assert_array_equal(shapes, [[1, 3, 6], [1, 4, 6], [1, 5, 6], [1, 5, 6]])
    for t, xt in enumerate(xs):
        n = xt.shape[1]
        np.testing.assert_array_equal(x[t, :, :n], xt.numpy())
        assert (x[t, :, n:] == 0).all()
    if kind == "hdf5":
        evaluate(str(p), nano_recorder(policy, token_positions=lambda n: list(range(5 - n, 5))))
        with h5py.File(p, "r") as f:
            g = f["faithfulness"]
            np.testing.assert_array_equal(g["n_removable"][()], mask.sum(1) - 1)
            assert list(g["k"][0]) == [0, 1, 2, -1, -1]
            assert set(g["action/raw/order"][0][:2]) == {2, 3} and g["action/raw/order"][0][2] == -1
            assert (g["action/shapley/values"][0][:2] == 0).all()
