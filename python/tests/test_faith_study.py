"""The study over a directory: means over episodes of each episode's means, their bootstrap
intervals (paired: the same resamples for every method), per task, Kendall's tau between the
strategies, and the command line that evaluates a directory once and resumes."""

from __future__ import annotations

import json
import math
import os

import h5py
import numpy as np
import pytest
import torch

from attnscope_recorder import Recorder
from attnscope_recorder.faith import stats, study as st
from attnscope_recorder.faithfulness import evaluate

from models import TARGETS, NanoPolicy

torch.set_num_threads(1)
N5 = dict(label=["lang", "agentview", "eye_in_hand", "proprio", "action"], readout=4, mask="causal")


def _rec(policy):
    return Recorder(policy, "blocks.*.attn", TARGETS, replay=True, action=lambda out: out["action"][0])


def make_dir(tmp_path, n=4, steps=2):
    torch.manual_seed(0)
    policy = NanoPolicy().eval()
    d = tmp_path / "set"
    d.mkdir()
    for i in range(n):
        rec = _rec(policy)
        with rec:
            rec.begin_episode(str(d / f"ep{i}.h5"), tokens=N5, meta={"task_name": f"task{i % 2}"})
            for _ in range(steps):
                with torch.no_grad():
                    policy(torch.randn(1, 5, 6))
            rec.end_episode()
    return policy, d


def test_the_study_is_the_mean_of_the_episodes_with_a_bootstrap_interval(tmp_path):
    policy, d = make_dir(tmp_path)
    for p in sorted(d.iterdir()):
        evaluate(str(p), _rec(policy), methods=["chefer_mean", "raw", "gradsam"], attributions=False)
    s = st.study([str(d)])
    assert s["episodes"] == 4 and s["tasks"] == {"task0": 2, "task1": 2} and not s["errors"]
    keys = ["chefer_mean", "raw", "gradsam", "shapley"]
    gaps = {}
    for p in sorted(d.iterdir()):
        with h5py.File(p, "r") as f:
            a = f["faithfulness/knockout/action/measures/action_spread"].attrs
            gaps[p.name] = dict(zip(keys, a["gap"]))
    for key in keys:
        c = next(c for c in s["cells"] if c["scope"] == "all" and c["strategy"] == "knockout"
                 and c["target"] == "action" and c["measure"] == "action_spread" and c["key"] == key)
        vals = [gaps[n][key] for n in sorted(gaps)]
        assert c["gap"]["mean"] == pytest.approx(np.mean(vals), rel=1e-12)
        assert c["gap"]["lo"] <= c["gap"]["mean"] <= c["gap"]["hi"] and c["gap"]["n"] == 4
        # The interval: the 2.5% and 97.5% quantiles of 2000 resample means, drawn by SplitMix64.
        rng = stats.SplitMix64(st.SEED)
        means = sorted(sum(vals[rng.below(4)] for _ in range(4)) / 4 for _ in range(2000))
        assert c["gap"]["lo"] == pytest.approx(stats.quantile_sorted(means, 0.025), rel=1e-12)
        assert c["gap"]["hi"] == pytest.approx(stats.quantile_sorted(means, 0.975), rel=1e-12)
        t0 = next(c for c in s["cells"] if c["scope"] == "task0" and c["strategy"] == "knockout"
                  and c["target"] == "action" and c["measure"] == "action_spread" and c["key"] == key)
        assert t0["gap"]["mean"] == pytest.approx(np.mean([gaps["ep0.h5"][key], gaps["ep2.h5"][key]]), rel=1e-12)
    ranked = sorted((c for c in s["cells"] if c["scope"] == "all" and c["strategy"] == "knockout"
                     and c["target"] == "action" and c["measure"] == "action_spread" and c["key"] != "shapley"),
                    key=lambda c: c["rank"])
    assert [c["rank"] for c in ranked] == [1, 2, 3]
    assert all(a["gap"]["mean"] >= b["gap"]["mean"] for a, b in zip(ranked, ranked[1:]))
    ag = [a for a in s["agreement"] if a["target"] == "action" and a["measure"] == "action_spread"]
    assert len(ag) == 1 and (ag[0]["a"], ag[0]["b"]) == ("knockout", "mean_token")
    assert -1 <= ag[0]["tau"] <= 1 and ag[0]["tau_episodes"]["n"] == 4
    assert "Kendall's tau knockout vs mean_token" in st.table(s)


def test_the_command_line_evaluates_a_directory_once_and_resumes(tmp_path, capsys):
    from attnscope_recorder import faithfulness as fm

    policy, d = make_dir(tmp_path, n=2)
    # The bundled policy's adapter does not fit NanoPolicy: evaluate one file first, as a study
    # resuming a directory would find it, and the other through the library.
    evaluate(str(d / "ep0.h5"), _rec(policy), methods=["raw"], attributions=False)
    assert fm._evaluated(str(d / "ep0.h5"), None) and not fm._evaluated(str(d / "ep1.h5"), None)
    assert not fm._evaluated(str(d / "ep0.h5"), ["mean_frame"])
    evaluate(str(d / "ep1.h5"), _rec(policy), methods=["raw"], attributions=False)
    assert fm.main([str(d), "--study-only", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 2 and {c["key"] for c in out["cells"]} == {"raw", "shapley"}
    # A version 1 file, or one without the group, is named, not counted.
    with h5py.File(d / "ep1.h5", "a") as f:
        f["faithfulness"].attrs["format_version"] = 1
    s = st.study([str(d)])
    assert s["episodes"] == 1 and "version 1" in s["errors"][0]
