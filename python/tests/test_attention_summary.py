"""attnscope_recorder.libero.attention_summary: phases from the gripper command, the readout
shares of an episode by phase (against the NumPy reference computed here step by step), and
their aggregate over episodes (mean and spread over episodes, grouped by task and outcome)."""

from __future__ import annotations

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")
pytest.importorskip("torch")


def test_phases():
    from attnscope_recorder.libero.attention_summary import phases

    grip = np.array([-1, -1, 1] + [1] * 11 + [-1, -1])
    ph = phases(grip)
    assert ph[:2] == ["reach", "reach"]
    assert ph[2:12] == ["grasp"] * 10 and ph[12:14] == ["carry"] * 2 and ph[14:] == ["place"] * 2
    assert phases(np.full(5, -1.0)) == ["reach"] * 5


def _episode(path, T, closed_at, rng, success, checkpoint="ck.pt: trained", film=True):
    from attnscope_recorder.writer import EpisodeWriter

    w = EpisodeWriter(str(path), tokens=dict(label=["lang", "agentview", "eye_in_hand", "proprio", "action"],
                                             readout=4, mask="causal"),
                      targets=["action"], meta={"task_name": "KITCHEN_SCENE3_turn_on_the_stove", "checkpoint": checkpoint})
    for t in range(T):
        a = rng.random((2, 2, 5, 5)).astype(np.float32)
        a = np.tril(a)
        a /= a.sum(-1, keepdims=True)
        g = rng.standard_normal((2, 2, 5, 5)).astype(np.float32)
        act = np.zeros(7, np.float32)
        act[6] = 1.0 if t >= closed_at else -1.0
        w.append({"self": a}, {"action": {"self": g}}, series={"action": act, "success": success and t == T - 1})
    w.close()
    if film:
        with h5py.File(path, "a") as f:
            f.create_dataset("steps/film/action/share", data=np.linspace(0, 1, T).astype(np.float32))


def test_summary_and_aggregate(tmp_path):
    from attnscope_recorder.libero import attention_summary as A
    from attnscope_recorder.relevancy import readout_row

    rng = np.random.default_rng(0)
    paths = []
    for i, (T, c, ok) in enumerate([(20, 5, True), (16, 3, True), (12, 20, False)]):
        p = tmp_path / f"e{i}.h5"
        _episode(p, T, c, rng, ok)
        paths.append(str(p))
    res = [A.summarise(p) for p in paths]
    # One episode's reach share by hand: the readout row over the 4 inputs, normalised, averaged.
    with h5py.File(paths[0], "r") as f:
        rows = np.stack([readout_row(f["steps/attn/self"][t], f["steps/grad/action/self"][t], 4) for t in range(5)])
    sh = rows[:, :4] / rows[:, :4].sum(1, keepdims=True)
    assert res[0]["phases"]["chefer/action"]["reach"]["proprio"] == round(float(sh[:, 3].mean()), 3)
    assert res[0]["phases"]["film/action"]["all"]["film_share"] == pytest.approx(0.5, abs=1e-3)
    assert res[2]["success"] is False and set(res[2]["phases"]["chefer/action"]) == {"reach", "all"}
    agg = A.aggregate(res)
    assert set(agg) == {"KITCHEN_SCENE3_turn_on_the_stove/success", "KITCHEN_SCENE3_turn_on_the_stove/failure"}
    ok = agg["KITCHEN_SCENE3_turn_on_the_stove/success"]
    assert ok["episodes"] == 2 and ok["steps"] == {"mean": 18.0, "min": 16, "max": 20}
    xs = [res[0]["phases"]["chefer/action"]["grasp"]["lang"], res[1]["phases"]["chefer/action"]["grasp"]["lang"]]
    v = ok["maps"]["chefer/action"]["grasp"]["lang"]
    assert v["mean"] == round(float(np.mean(xs)), 3) and v["std"] == round(float(np.std(xs)), 3)
    assert v["min"] == min(xs) and v["max"] == max(xs) and v["episodes"] == 2
    assert "carry" in ok["maps"]["chefer/action"] and ok["maps"]["chefer/action"]["carry"]["lang"]["episodes"] == 2
    # Files of two policies are not pooled.
    p = tmp_path / "u.h5"
    _episode(p, 12, 20, rng, False, checkpoint="none: random init, seed 0 (untrained)")
    agg = A.aggregate(res + [A.summarise(str(p))])
    assert len(agg) == 3 and any(k.endswith("(none)") for k in agg)
    # The command line over a directory.
    assert A.main([str(tmp_path), "--aggregate", "--json"]) == 0
