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
from attnscope_recorder.faithfulness import ATTRIBUTIONS, FaithfulnessError, KEYS, evaluate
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
        assert g.attrs["replay"] == "passed" and g.attrs["format_version"] == 2
        for t in ("action", "action_features"):
            assert 0 <= g.attrs[f"replay_target_{t}"] <= 1e-6
        assert g.attrs["replay_action"] <= 1e-6
        keys = [k for k, _, _ in KEYS] + ATTRIBUTIONS + ["shapley"]
        assert list(g.attrs["methods"]) == keys
        assert list(g.attrs["strategies"]) == ["knockout", "mean_token"]
        assert list(g.attrs["measures"]) == ["action_spread", "target_spread", "target_relative", "action_relative"]
        assert g["k"].shape == (3, 5) and (g["k"][()] == np.arange(5)).all()
        for st in ("knockout", "mean_token"):
            for t in ("action", "action_features"):
                for q in ("target", "action"):
                    d = g[f"{st}/{t}/curves_{q}"][()]
                    assert d.shape == (3, len(keys), 2, 5) and np.isfinite(d).all() and (d[..., 0] == 0).all()
                for meas in g.attrs["measures"]:
                    a = g[f"{st}/{t}/measures/{meas}"].attrs
                    assert set(a["ranking"]) == set(keys) - {"shapley"}
                    assert len(a["gap"]) == len(keys)
    assert set(summary) == {"knockout", "mean_token"}
    assert set(summary["knockout"]) == {"action", "action_features"}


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


def _trapz(y, x):
    trapz = getattr(np, "trapezoid", None) or np.trapz
    return trapz(y, x)


def test_areas_curves_and_shapley_against_plain_numpy(tmp_path):
    """The knockout's curves against NanoPolicy written out with -inf logits (no hooks), every
    measure's means against the trapezoid of the stored curves times the measure's factor, and
    the Shapley values against the definition over every coalition."""
    p = tmp_path / "ep.h5"
    policy, rec, xs = record_nano(p, steps=2)
    evaluate(str(p), nano_recorder(policy))

    def y(t, removed, what):
        with torch.no_grad():
            out = nano_knockout_forward(policy, xs[t], torch.tensor(list(removed) + [False]))
        return (float(0.5 * out["action"][0].pow(2).sum()) if what == "target" else out["action"][0].numpy().astype(np.float64))

    with h5py.File(p, "r") as f:
        g = f["faithfulness"]
        keys = list(g.attrs["methods"])
        ci = keys.index("chefer_mean")
        k = g["k"][()]
        d = g["knockout/action"]
        for t in range(2):
            ks = k[t][k[t] >= 0]
            m = int(g["n_removable"][t])
            assert m == 4 and list(ks) == [0, 1, 2, 3, 4]
            row = ref.episode_rows(str(p), "action", method="chefer", heads="mean")[t][:4]
            order = sorted(range(4), key=lambda j: (-row[j], j))
            np.testing.assert_array_equal(d["order"][t, ci, :4], order)
            assert d["ties"][t, ci] == 0
            y0, a0 = y(t, [False] * 4, "target"), y(t, [False] * 4, "action")
            assert g["y0/action"][t] == pytest.approx(y0, rel=1e-5)
            np.testing.assert_allclose(g["a0"][t], a0, rtol=1e-5, atol=1e-7)
            dele, dele_a = [], []
            for kk in ks:
                rem = [j in order[:kk] for j in range(4)]
                dele.append(abs(y(t, rem, "target") - y0))
                dele_a.append(np.linalg.norm(y(t, rem, "action") - a0))
            np.testing.assert_allclose(d["curves_target"][t, ci, 0], dele, rtol=1e-4, atol=1e-7)
            np.testing.assert_allclose(d["curves_action"][t, ci, 0], dele_a, rtol=1e-4, atol=1e-7)
            # Shapley by the definition, every coalition, from the independent forward.
            v = {S: y(t, [j not in S for j in range(4)], "target") for r in range(5) for S in itertools.combinations(range(4), r)}
            phi = np.zeros(4)
            for j in range(4):
                for S, val in v.items():
                    if j in S:
                        continue
                    S2 = tuple(sorted(S + (j,)))
                    phi[j] += math.factorial(len(S)) * math.factorial(4 - len(S) - 1) / math.factorial(4) * (v[S2] - val)
            np.testing.assert_allclose(d["shapley_values"][t][:4], phi, rtol=1e-4, atol=1e-7)
            assert d["shapley_values"][t][4] == 0 and d["shapley_exact"][t] == 1
            np.testing.assert_allclose(phi.sum(), y0 - v[()], rtol=1e-5)
            # The random baseline's mean curve: exact (every subset of each size).
            for kk in ks:
                want = np.mean([abs(v[tuple(sorted(set(range(4)) - set(S)))] - y0)
                                for S in itertools.combinations(range(4), kk)])
                assert d["random_target"][t, 0, kk] == pytest.approx(want, rel=1e-4, abs=1e-7)
        # Every measure's means: the trapezoid of the curves over x = k / M, times its factor.
        x = np.arange(5) / 4
        a = g["a0"][()]
        for t_ in ("action", "action_features"):
            y0s = g[f"y0/{t_}"][()]
            for meas, (q, kind) in {"action_spread": ("action", "spread"), "target_spread": ("target", "spread"),
                                    "target_relative": ("target", "relative"),
                                    "action_relative": ("action", "relative")}.items():
                c = g[f"knockout/{t_}/curves_{q}"][()].astype(np.float64)
                base = a if q == "action" else y0s[:, None]
                if kind == "relative":
                    fac = 1.0 / np.linalg.norm(base, axis=1)
                else:
                    sd = np.sqrt(((base - base.mean(0)) ** 2).sum(1).mean())
                    fac = np.full(2, 1.0 / sd)
                    assert g[f"knockout/{t_}/measures/{meas}"].attrs["scale"] == pytest.approx(sd, rel=1e-9)
                dl = np.array([[_trapz(c[s, p_, 0] * fac[s], x) for p_ in range(len(keys))] for s in range(2)])
                il = np.array([[_trapz(c[s, p_, 1] * fac[s], x) for p_ in range(len(keys))] for s in range(2)])
                at = g[f"knockout/{t_}/measures/{meas}"].attrs
                np.testing.assert_allclose(at["deletion_area"], dl.mean(0), rtol=1e-5, atol=1e-9)
                np.testing.assert_allclose(at["gap"], (dl - il).mean(0), rtol=1e-5, atol=1e-9)
                gaps = {kk: at["gap"][i] for i, kk in enumerate(keys) if kk != "shapley"}
                assert list(at["ranking"]) == sorted(gaps, key=lambda kk: (-gaps[kk], keys.index(kk)))


def test_sampled_shapley_agrees_with_exact_within_its_stated_error(tmp_path):
    p = tmp_path / "ep.h5"
    policy, rec, xs = record_nano(p, steps=2)
    evaluate(str(p), nano_recorder(policy), methods=["raw"], strategies=["knockout"])
    dev = ["deviation_shapley_target", "deviation_shapley_action"]
    with h5py.File(p, "r") as f:
        exact = f["faithfulness/knockout/action/shapley_values"][()]
        exact_dev = {k: f[f"faithfulness/knockout/action/{k}"][()] for k in dev}
    evaluate(str(p), nano_recorder(policy), methods=["raw"], exact_max_tokens=0, shapley_permutations=400,
             strategies=["knockout"])
    with h5py.File(p, "r") as f:
        g = f["faithfulness/knockout/action"]
        assert (g["shapley_exact"][()] == 0).all() and f["faithfulness"].attrs["shapley_permutations"] == 400
        est, se = g["shapley_values"][()], g["shapley_stderr"][()]
        # The deviations' Shapley values by the same permutations, within their stated error too.
        for k in dev:
            e, s_ = g[k][()], g[k.replace("shapley_", "shapley_stderr_")][()]
            assert (s_[:, :4] > 0).all() and (s_[:, 4] == 0).all()
            assert (np.abs(e - exact_dev[k]) <= 4 * s_ + 1e-9).all(), (k, e, exact_dev[k], s_)
            np.testing.assert_allclose(e.sum(1), exact_dev[k].sum(1), rtol=1e-4)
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
        keys = list(f["faithfulness"].attrs["methods"])
        # Both steps are the same input: the episode's mean of every token is the token itself,
        # so replacing it by its mean moves nothing (a constant token carries nothing the
        # episode's other steps do not).
        assert np.abs(f["faithfulness/mean_token/action/shapley_values"][()]).max() == 0.0
        for st in ["knockout"]:
            g = f[f"faithfulness/{st}/action"]
            for t in range(2):
                phi = g["shapley_values"][t]
                assert abs(phi[2]) > 0 and np.abs(np.delete(phi, 2)).max() <= 1e-6 * abs(phi[2])
                for key in good + ["ig"]:
                    i = keys.index(key)
                    assert g["order"][t, i, 0] == 2, key
                    assert g["top1"][t, i] == 1.0, key
                    # Token 2 first: the whole change at k = 1; last in the insertion order.
                    dele = g["curves_target"][t, i, 0]
                    np.testing.assert_allclose(dele[1:], dele[-1], rtol=1e-5)
                    ins = g["curves_target"][t, i, 1]
                    assert np.allclose(ins[:-1], 0, atol=1e-6) and ins[-1] > 0
                assert g["top1"][t, keys.index("shapley")] == 1.0
    for st in ["knockout"]:
        s = summary[st]["action"]["target_spread"]
        for key in good:
            assert s[key]["gap"] == pytest.approx(s["shapley"]["gap"], rel=1e-5), (st, key)
            assert s[key]["deletion_area"] > s["random"]["area_mean"] + s["random"]["area_std"], (st, key)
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
        keys = list(f["faithfulness"].attrs["methods"])
        c, r = keys.index("chefer_mean"), keys.index("raw")
        g = f["faithfulness/knockout/action"]
        phi = np.abs(g["shapley_values"][0][:4])
        assert int(np.argmax(phi)) == 3                                          # the truth: token 3
        assert g["top1"][0, c] == 1.0 and g["top1"][0, r] == 0.0
        assert g["spearman"][0, c] > 0.9 > g["spearman"][0, r]
        a = g["measures/action_spread"].attrs
        assert a["top1"][c] == 1.0 and a["top1"][r] == 0.0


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
        assert f["faithfulness/knockout/action/curves_action"].shape[0] == 2
        assert list(f["attribution"].attrs["methods"]) == ["attnlrp", "cp-lrp", "ig"]
    # Attributes in dense storage (more than 8) holding variable-length strings, as a LIBERO
    # rollout's meta has: HDF5 before 1.14.4 segfaulted copying them (writer.copy_object).
    with h5py.File(p, "r+") as f:
        for i in range(12):
            f["meta"].attrs[f"extra_{i:02d}"] = f"words {i} " * i
        f["meta"].attrs["names"] = np.array(["a", "bb", "ccc"], dtype=h5py.string_dtype())
        f["steps/inputs/obs_tokens"].attrs.update({f"note_{i}": f"n{i}" for i in range(10)})
        meta_before = {k: (f["meta"].attrs.get_id(k).dtype, np.asarray(f["meta"].attrs[k]).tolist()) for k in f["meta"].attrs}
    assert faith_main([str(p), "--policy", "baku-arch", "--seed", "0"]) == 0
    with h5py.File(p, "r") as f:
        assert {k: (f["meta"].attrs.get_id(k).dtype, np.asarray(f["meta"].attrs[k]).tolist()) for k in f["meta"].attrs} == meta_before
        assert f["steps/inputs/obs_tokens"].attrs["note_9"] == "n9" and "faithfulness" in f
    # Another seed is another policy: refused, the difference named, the file untouched.
    before = open(p, "rb").read()
    assert faith_main([str(p), "--policy", "baku-arch", "--seed", "1"]) == 1
    err = capsys.readouterr().err
    assert "differs from the recording at step 0" in err and "relative difference" in err
    assert open(p, "rb").read() == before


def test_every_nth_step_from_the_command_line(tmp_path):
    """--every N evaluates steps 0, N, 2N, ...: the others' rows stay empty (k -1) and the
    episode's means are over the steps evaluated."""
    torch.manual_seed(0)
    policy = baku.build(seed=0, image_size=32)
    p = tmp_path / "e.h5"
    rng = np.random.default_rng(0)
    with baku.recorder(policy, replay=True) as rec:
        rec.begin_episode(str(p), tokens=baku.tokens())
        for _ in range(3):
            with torch.no_grad():
                policy(torch.randn(1, 384), torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32), torch.randn(1, 9))
            rec.log(frames={"agentview": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)})
        rec.end_episode()
    assert faith_main([str(p), "--policy", "baku-arch", "--seed", "0", "--every", "2", "--strategies", "knockout"]) == 0
    with h5py.File(p, "r") as f:
        g = f["faithfulness"]
        assert g.attrs["steps_evaluated"] == 2
        k = g["k"][()]
        assert (k[1] == -1).all() and (k[0] >= 0).any() and (k[2] >= 0).any()
    with pytest.raises(SystemExit):
        faith_main([str(p), "--every", "0"])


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
            r = list(g.attrs["methods"]).index("raw")
            for st in g.attrs["strategies"]:
                assert set(g[f"{st}/action/order"][0, r, :2]) == {2, 3} and g[f"{st}/action/order"][0, r, 2] == -1
                assert (g[f"{st}/action/shapley_values"][0][:2] == 0).all()


def test_mean_token_removal_equals_a_forward_on_the_mean_vectors(tmp_path):
    """mean_token: the removed tokens' vectors at the token input (NanoPolicy's own input x)
    replaced by the episode's mean of each, against a plain forward of the policy on an x built
    by hand; the readout is never replaced."""
    p = tmp_path / "ep.h5"
    policy, rec, xs = record_nano(p, steps=3)
    evaluate(str(p), nano_recorder(policy), methods=["raw"], strategies=["mean_token"])
    mean = torch.cat(xs).mean(0)                                             # [5, 6]
    with h5py.File(p, "r") as f:
        g = f["faithfulness"]
        assert g.attrs["token_input"] == ""                                  # the model itself
        d = g["mean_token/action"]
        r = list(g.attrs["methods"]).index("raw")
        for t in range(3):
            order = list(d["order"][t, r, :4])
            with torch.no_grad():
                y0 = float(0.5 * policy(xs[t])["action"][0].pow(2).sum())
            for kk in range(5):
                x = xs[t].clone()
                for j in order[:kk]:
                    x[0, j] = mean[j]
                with torch.no_grad():
                    y = float(0.5 * policy(x)["action"][0].pow(2).sum())
                assert d["curves_target"][t, r, 0, kk] == pytest.approx(abs(y - y0), rel=1e-3, abs=1e-6 * abs(y0))


def test_ties_are_averaged_over_every_consistent_order(tmp_path):
    """A row with ties (raw attention of a model whose readout attends uniformly): the stored
    curve is the mean over every order of the tied tokens, computed here by enumerating them
    against the independent forward; the gap's range is the least and largest of those orders'
    gaps; ties are counted."""
    n, d = 5, 4
    logits = torch.zeros(1, n, n)                      # uniform attention: raw's row ties all 4
    from faith_models import FixedPolicy

    pol = FixedPolicy(logits, d)
    g_ = torch.Generator().manual_seed(3)
    with torch.no_grad():
        pol.head.weight.copy_(torch.randn(pol.head.weight.shape, generator=g_))
    x = torch.randn(1, n, d, generator=g_)
    pol = pol.eval()
    p = tmp_path / "tie.h5"
    rec = record_fixed(p, pol, x, steps=1)
    evaluate(str(p), rec, methods=["raw"], strategies=["knockout"])

    def y(removed):
        with torch.no_grad():
            keep = torch.tensor([not r for r in removed] + [True])
            att = torch.softmax(logits[0, -1].masked_fill(~keep, float("-inf")), -1)
            z = x[0, -1] + att @ x[0]
            return float(0.5 * pol.head(z).pow(2).sum())

    y0 = y([False] * 4)
    orders = list(itertools.permutations(range(4)))
    curves = np.array([[abs(y([j in o[:k] for j in range(4)]) - y0) for k in range(5)] for o in orders])
    ins = np.array([[abs(y([j in o[::-1][:k] for j in range(4)]) - y0) for k in range(5)] for o in orders])
    xk = np.arange(5) / 4
    gaps = [_trapz(a, xk) - _trapz(b, xk) for a, b in zip(curves, ins)]
    with h5py.File(p, "r") as f:
        dd = f["faithfulness/knockout/action"]
        r = list(f["faithfulness"].attrs["methods"]).index("raw")
        assert dd["ties"][0, r] == 4
        np.testing.assert_allclose(dd["curves_target"][0, r, 0], curves.mean(0), rtol=1e-4, atol=1e-8)
        np.testing.assert_allclose(dd["curves_target"][0, r, 1], ins.mean(0), rtol=1e-4, atol=1e-8)
        np.testing.assert_allclose(dd["curves_se_target"][0, r], 0.0)
        lo, hi = dd["gap_range_target"][0, r]
        assert lo == pytest.approx(min(gaps), rel=1e-4, abs=1e-8) and hi == pytest.approx(max(gaps), rel=1e-4, abs=1e-8)
        assert lo < hi
        a = dd["measures/target_spread"].attrs
        assert a["tie_steps"][r] == 1


def test_integrated_gradients_on_a_model_whose_answer_is_known(tmp_path):
    """A model linear in its token vectors (fixed attention, linear head), target 0.5 ||a||^2: the
    target is a quadratic form of x, so with the zero baseline IG_j = 0.5 sum_d x_jd dy/dx_jd
    exactly (Gauss-Legendre integrates the linear gradient path exactly), and IG sums to y(x)."""
    from faith_models import FixedPolicy

    n, d = 5, 4
    g_ = torch.Generator().manual_seed(4)
    logits = torch.randn(2, n, n, generator=g_)
    pol = FixedPolicy(logits, d)
    with torch.no_grad():
        pol.head.weight.copy_(torch.randn(pol.head.weight.shape, generator=g_))
    pol = pol.eval()
    x = torch.randn(1, n, d, generator=g_)
    p = tmp_path / "lin.h5"
    rec = record_fixed(p, pol, x, steps=1)
    evaluate(str(p), rec, methods=["ig"], strategies=["knockout"])
    xx = x.clone().requires_grad_(True)
    yv = 0.5 * pol(xx)["action"][0].pow(2).sum()
    (gx,) = torch.autograd.grad(yv, xx)
    want = 0.5 * (x * gx).sum(-1)[0].numpy()
    with h5py.File(p, "r") as f:
        ig = f["attribution/ig/action"][0]
        assert f["attribution/ig"].attrs["baseline"] == "zero" and f["attribution/ig"].attrs["steps"] == 50
        np.testing.assert_allclose(ig, want, rtol=1e-4, atol=1e-7)
        assert ig.sum() == pytest.approx(float(yv), rel=1e-4)
        assert f["attribution/ig/action"].attrs["completeness_error"] < 1e-4
        # The map the ordering used is |IG| with the readout's entry at 0.
        r = list(f["faithfulness"].attrs["methods"]).index("ig")
        m = int(f["faithfulness/n_removable"][0])
        order = list(f["faithfulness/knockout/action/order"][0, r, :m])
        assert order == sorted(range(4), key=lambda j: (-abs(want[j]), j))


def test_the_shapley_row_orders_by_the_shapley_values_of_the_deviation_it_measures(tmp_path):
    """A model whose answer is known by enumeration: one attention layer in which the readout
    attends uniformly to three tokens (t0 = (-2, -2), t1 = (-1, -1), t2 = (1, 2)) and the action is
    the attention output, a = the mean of the kept tokens (0 with all removed). The target is
    0.5 ||a||^2, the action curve measures ||a_k - a_0||. Ordered by |phi| of the target the tokens
    are t0, t2, t1, and that order's gap by the action's change is below random (-0.23); the
    Shapley values of the deviation itself order t1, t0, t2, which is the best of the 6 orders
    (+0.35). The `shapley` row of each quantity's curves must follow the Shapley values of the
    deviation that curve measures (computed here from the definition and an independent forward);
    its `order` row stays the target's |phi| order (the reference Spearman and top-1 use)."""
    from faith_models import FixedPolicy

    n, d = 4, 2
    logits = torch.zeros(1, n, n)
    logits[0, n - 1, n - 1] = -30.0                      # the readout attends to t0, t1, t2 alike
    pol = FixedPolicy(logits, d, a=2)
    with torch.no_grad():
        pol.head.weight.copy_(torch.eye(2))
    pol = pol.eval()
    vec = np.array([[-2.0, -2.0], [-1.0, -1.0], [1.0, 2.0]])
    x = torch.zeros(1, n, d)
    x[0, :3] = torch.tensor(vec, dtype=torch.float32)
    p = tmp_path / "dev.h5"
    rec = record_fixed(p, pol, x, steps=1)
    evaluate(str(p), rec, methods=["raw"], strategies=["knockout"])

    def a(kept):                                         # the model written out: the kept tokens' mean
        return vec[sorted(kept)].mean(0) if kept else np.zeros(2)

    everyone = {0, 1, 2}
    a0 = a(everyone)
    y = {q: (lambda R: abs(0.5 * a(everyone - R) @ a(everyone - R) - 0.5 * a0 @ a0)) if q == "target"
         else (lambda R: float(np.linalg.norm(a(everyone - R) - a0))) for q in ("target", "action")}

    def shapley(v):                                      # v(kept), every coalition
        phi = np.zeros(3)
        for j in range(3):
            for r in range(3):
                for K in itertools.combinations(sorted(everyone - {j}), r):
                    w = math.factorial(r) * math.factorial(3 - r - 1) / math.factorial(3)
                    phi[j] += w * (v(set(K) | {j}) - v(set(K)))
        return phi

    def gap(o, dev):
        xk = np.arange(4) / 3
        dl = [dev(set(o[:k])) for k in range(4)]
        il = [dev(set(o[::-1][:k])) for k in range(4)]
        return _trapz(dl, xk) - _trapz(il, xk)

    phi_y = shapley(lambda K: 0.5 * a(K) @ a(K))
    by_abs = sorted(range(3), key=lambda j: -abs(phi_y[j]))
    assert by_abs == [0, 2, 1]
    with h5py.File(p, "r") as f:
        g = f["faithfulness/knockout/action"]
        si = list(f["faithfulness"].attrs["methods"]).index("shapley")
        assert "deviation" in f["faithfulness"].attrs["shapley_curves"]
        np.testing.assert_allclose(g["shapley_values"][0, :3], phi_y, rtol=1e-4, atol=1e-6)
        assert list(g["order"][0, si, :3]) == by_abs       # the reference's order: |phi| of the target
        for q in ("target", "action"):
            dev = y[q]
            want = shapley(lambda K, _d=dev: -_d(everyone - K))
            np.testing.assert_allclose(g[f"deviation_shapley_{q}"][0, :3], want, rtol=1e-4, atol=1e-6)
            assert g[f"deviation_shapley_{q}"][0, 3] == 0.0
            assert sum(want) == pytest.approx(dev(everyone))       # efficiency: the deviation with all removed
            o = sorted(range(3), key=lambda j: -want[j])
            assert list(g[f"deviation_order_{q}"][0, :3]) == o and g[f"deviation_order_{q}"][0, 3] == -1
            np.testing.assert_allclose(g[f"curves_{q}"][0, si, 0, :4], [dev(set(o[:k])) for k in range(4)],
                                       rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(g[f"curves_{q}"][0, si, 1, :4], [dev(set(o[::-1][:k])) for k in range(4)],
                                       rtol=1e-4, atol=1e-6)
        # The action: the deviation's order is t1, t0, t2, the best of the 6 orders; |phi| of the target's is
        # below random.
        dev = y["action"]
        o = list(g["deviation_order_action"][0, :3])
        gaps = {perm: gap(list(perm), dev) for perm in itertools.permutations(range(3))}
        assert o == [1, 0, 2] and gap(o, dev) == pytest.approx(max(gaps.values()))
        assert gap(by_abs, dev) < 0 < gap(o, dev)
        assert gap(o, dev) == pytest.approx(0.3537, abs=1e-3) and gap(by_abs, dev) == pytest.approx(-0.2315, abs=1e-3)
        lo, hi = g["gap_range_action"][0, si]
        assert lo == pytest.approx(hi) == pytest.approx(gap(o, dev), rel=1e-4)
