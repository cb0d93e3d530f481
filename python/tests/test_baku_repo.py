"""BAKU's own code (siddhanthaldar/BAKU): its BCAgent, composed from its hydra configs, recorded
by `attnscope_recorder.baku_repo` inside its evaluation loop, as eval.py runs it.

The BAKU checkout: $ATTNSCOPE_BAKU_ROOT, else ../shared/third_party/BAKU beside the repository,
else /work/shared/third_party/BAKU; without one, or without what BAKU's agent imports (hydra-core,
omegaconf, einops, torchvision, robomimic, diffusers: ci.sh installs them), the tests skip, saying
which."""

from __future__ import annotations

import copy
import importlib.util
import pickle
import warnings

import h5py
import numpy as np
import pytest
import torch

from attnscope_recorder import RecorderError, Recorder, TargetWarning, baku_repo
from attnscope_recorder import relevancy as ref

from models import Keep

torch.set_num_threads(1)

ROOT = baku_repo.locate()
if ROOT is None:
    pytest.skip("no BAKU checkout (set ATTNSCOPE_BAKU_ROOT, or put it at ../shared/third_party/BAKU)",
                allow_module_level=True)
_missing = [m for m in ("hydra", "omegaconf", "einops", "torchvision", "robomimic", "diffusers")
            if importlib.util.find_spec(m) is None]
if _missing:
    pytest.skip(f"BAKU's agent imports {', '.join(_missing)}: not installed (python/ci.sh installs them)",
                allow_module_level=True)

SIZE = 64           # camera height and width (BAKU's LIBERO runs 128; the network takes any)
STATS = {"actions": {"min": -1.0, "max": 1.0},
         "proprioceptive": {"min": np.full(9, -2.0), "max": np.full(9, 3.0)}}
_agents = {}


def agent_for(*overrides):
    """A BCAgent at its initial weights (seed 0), built once per set of overrides; a deep copy
    each time."""
    key = tuple(overrides)
    if key not in _agents:
        cfg = baku_repo.compose(ROOT, ["device=cpu", *overrides])
        torch.manual_seed(0)
        shapes = {"pixels": (3, SIZE, SIZE), "pixels_egocentric": (3, SIZE, SIZE), "proprioceptive": (9,)}
        _agents[key] = baku_repo.make_agent(cfg, shapes, (7,), max_episode_len=40, max_state_dim=64)
    a = copy.deepcopy(_agents[key])
    a.buffer_reset()
    return a


def observations(steps, seed=0):
    """BAKU's observation dicts, as its LIBERO wrapper gives them: CHW uint8 frames, upright, and
    the raw proprio (7 joints + 2 gripper)."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (2, 3, SIZE, SIZE))
    out = []
    for _ in range(steps):
        px = [np.clip(b + rng.integers(-30, 30, b.shape), 0, 255).astype(np.uint8) for b in base]
        out.append({"pixels": px[0], "pixels_egocentric": px[1],
                    "proprioceptive": rng.normal(size=9) * 0.5, "task_emb": None})
    return out


PROMPT = {"task_emb": np.random.default_rng(1).normal(size=384).astype(np.float32)}


def act(agent, obs, step):
    """One step of eval.py's loop, unchanged: BAKU's no_grad and eval_mode around act()."""
    import utils   # BAKU's own

    with torch.no_grad(), utils.eval_mode(agent):
        return agent.act(obs, PROMPT, STATS, step, 0, eval_mode=True)


def run(agent, steps, path=None, rec=None, seed=0, **begin):
    obs_list = observations(steps, seed)
    actions = []
    for step, obs in enumerate(obs_list):
        obs = dict(obs)
        a = act(agent, obs, step)
        actions.append(np.array(a))
        if rec is not None and path is not None:
            rec.log(obs=obs, action=a, reward=0.0, success=False)
    return actions, obs_list


class Reference:
    """The same agent with BAKU's attn_dropout modules replaced by `Keep` and plain hooks, no
    recorder: act() runs as eval.py runs it (no_grad), a pre-hook keeps what the actor was given
    (the encoders' features, the prompt count, the stddev), and the actor is called again on it
    with gradients enabled, for torch.autograd.grad. (The gradient with respect to an attention
    tensor flows only downstream of it, through the actor.)"""

    def __init__(self, agent):
        self.agent = agent
        self.keeps = []
        for b in agent.actor._policy.transformer.h:
            b.attn.attn_dropout = Keep()
            self.keeps.append(b.attn.attn_dropout)
        self.hidden, self.inputs = [], []
        agent.actor._action_head.net[1].register_forward_hook(lambda m, a, o: self.hidden.append(o))
        agent.actor.register_forward_pre_hook(lambda m, a: self.inputs.append(a))

    def step(self, obs, step):
        self.inputs.clear()
        act(self.agent, obs, step)
        (args,) = self.inputs
        for k in self.keeps:
            k.kept.clear()
        self.hidden.clear()
        import utils   # BAKU's own

        with torch.enable_grad(), utils.eval_mode(self.agent):
            out = self.agent.actor(*args)
        atts = [k.kept[0] for k in self.keeps]
        a = out.mean[0, -1, :7]
        ga = torch.autograd.grad(0.5 * a.pow(2).sum(), atts, retain_graph=True)
        gf = torch.autograd.grad(0.5 * self.hidden[0][0, -1].pow(2).sum(), atts)
        return atts, {"action": ga, "action_features": gf}


def _close(a, b, what, rtol=1e-5, atol=1e-7):
    a = np.asarray(a)
    b = b.detach().numpy() if isinstance(b, torch.Tensor) else np.asarray(b)
    assert a.shape == b.shape, f"{what}: {a.shape} != {b.shape}"
    np.testing.assert_allclose(a, b, rtol=rtol, atol=atol, err_msg=what)


@pytest.mark.parametrize("overrides", [(), ("suite.history=true", "suite.eval_history_len=3")],
                         ids=["no-history", "history"])
def test_recorded_equals_independent_hooks(tmp_path, overrides):
    """Per step, the recorded attention is the tensor BAKU's attention computed and used, and
    the recorded gradients are torch.autograd.grad of each target with respect to it (see
    `Reference`). On file, each step at its positions of the window."""
    agent = agent_for(*overrides)
    refa = Reference(agent_for(*overrides))
    rec = baku_repo.recorder(agent)
    assert [l.name for l in rec.layers] == [f"_policy.transformer.h.{i}.attn" for i in range(8)]
    p = tmp_path / "ep.h5"
    steps = 4
    with rec:
        rec.begin_episode(str(p))
        for step, obs in enumerate(observations(steps)):
            o1, o2 = dict(obs), dict(obs)
            act(agent, o1, step)
            atts, grads = refa.step(o2, step)
            n = atts[0].shape[-1]
            assert rec.last.n_tokens == n
            for l in range(8):
                _close(rec.last.attn["self"][l], atts[l][0], f"step {step} attn {l}")
                for t in ("action", "action_features"):
                    g = rec.last.grad[t]["self"][l]
                    assert np.abs(g).max() > 0, f"step {step} grad {t} {l} all zero"
                    _close(g, grads[t][l][0], f"step {step} grad {t} {l}")
            rec.log(obs=o1, reward=0.0, success=False)
            if step == 0:
                first = (copy.deepcopy(rec.last.attn), rec.last.positions)
    with h5py.File(p, "r") as f:
        a0 = f["steps/attn/self"][0]
        N = a0.shape[-1]
        pos = list(range(N)) if first[1] is None else first[1]
        idx = np.asarray(pos)
        np.testing.assert_array_equal(a0[:, :, idx[:, None], idx[None, :]], first[0]["self"])
        assert N == rec.layout.n


def test_recorded_and_unrecorded_actions_identical(tmp_path):
    """The executed actions of a recorded run equal, bit for bit, those of the same agent run
    without the recorder (temporal aggregation, post_process and all)."""
    plain, _ = run(agent_for(), 5)
    agent = agent_for()
    rec = baku_repo.recorder(agent)
    with rec:
        rec.begin_episode(str(tmp_path / "ep.h5"))
        recorded, _ = run(agent, 5, tmp_path / "ep.h5", rec)
    for s, (a, b) in enumerate(zip(plain, recorded)):
        assert np.array_equal(a, b), f"step {s}: {a} != {b}"
    with h5py.File(tmp_path / "ep.h5", "r") as f:
        np.testing.assert_array_equal(f["steps/action"][()], np.asarray(recorded, dtype=np.float32))
        assert f["steps/action_chunk"].shape == (5, 10, 7)
        assert list(f["steps/t"][()]) == [0, 1, 2, 3, 4]
    # Detached again: BAKU's own act and forward.
    assert "act" not in vars(agent) and "forward" not in vars(agent.actor)


@pytest.mark.parametrize("temporal_agg", [True, False])
def test_history_window_fills_up(tmp_path, temporal_agg):
    """history=True: 5, 9, 13 tokens as BAKU's deque fills (window 3), then 13; the file lays out
    the full window, oldest first, and steps/token_mask says which tokens each step had. A
    reader that ignores the mask computes the same Chefer and rollout readout rows (not
    Grad-CAM's: FORMAT.md, test_relevancy.py)."""
    ov = ["suite.history=true", "suite.eval_history_len=3", f"temporal_agg={str(temporal_agg).lower()}"]
    agent = agent_for(*ov)
    rec = baku_repo.recorder(agent)
    p = tmp_path / "ep.h5"
    seen, raw = [], []
    with rec:
        rec.begin_episode(str(p))
        for step, obs in enumerate(observations(5)):
            obs = dict(obs)
            act(agent, obs, step)
            seen.append(rec.last.n_tokens)
            raw.append((rec.last.attn["self"], rec.last.grad["action"]["self"]))
            rec.log(obs=obs, reward=0.0, success=False)
    assert seen == [5, 9, 13, 13, 13]
    with h5py.File(p, "r") as f:
        labels = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/label"][()]]
        assert labels == ["lang"] + ["pixels", "pixels_egocentric", "proprioceptive", "action"] * 3
        assert list(f["tokens/step_offset"][()]) == [0] + [-2] * 4 + [-1] * 4 + [0] * 4
        assert int(f["tokens"].attrs["readout"]) == 12
        mask = f["steps/token_mask"][()]
        assert mask.dtype == np.uint8
        assert mask.tolist()[0] == [1] + [0] * 8 + [1] * 4
        assert mask.tolist()[1] == [1] + [0] * 4 + [1] * 8
        assert all(m == [1] * 13 for m in mask.tolist()[2:])
        attn, grad = f["steps/attn/self"][()], f["steps/grad/action/self"][()]
        K = 10 if temporal_agg else 1
        assert f["steps/action_chunk"].shape == (5, K, 7)
    for s in range(5):
        pos = np.flatnonzero(mask[s])
        np.testing.assert_array_equal(attn[s][:, :, pos[:, None], pos[None, :]], raw[s][0])
        absent = np.flatnonzero(mask[s] == 0)
        assert not attn[s][:, :, absent].any() and not attn[s][:, :, :, absent].any()
        for method in ("chefer", "rollout", "grad-rollout"):
            full = ref.readout_row(attn[s], grad[s], 12, method)
            own = ref.readout_row(raw[s][0], raw[s][1], len(pos) - 1, method)
            np.testing.assert_allclose(full[pos], own, rtol=1e-6, atol=1e-9)
            assert not full[absent].any()


def test_raw_proprio_and_upright_frames(tmp_path):
    """act() normalises obs['proprioceptive'] in its dict; the file holds it as the environment
    gave it. BAKU's frames are CHW and upright: stored HWC, origin upper, top row on top."""
    agent = agent_for()
    rec = baku_repo.recorder(agent)
    obs_list = observations(3)
    for o in obs_list:
        o["pixels"][:, 0, :] = 255                 # the top row of the agent view: white
        o["pixels"][:, -1, :] = 0                  # the bottom row: black
    given = []
    with rec:
        rec.begin_episode(str(tmp_path / "ep.h5"), names={"proprio": baku_repo.LIBERO_PROPRIO_NAMES})
        for step, obs in enumerate(obs_list):
            obs = dict(obs)
            given.append(np.array(obs["proprioceptive"]))
            act(agent, obs, step)
            assert not np.allclose(obs["proprioceptive"], given[-1]), "act() normalised it in the dict"
            rec.log(obs=obs, reward=0.0, success=False)
    with h5py.File(tmp_path / "ep.h5", "r") as f:
        np.testing.assert_allclose(f["steps/proprio"][()], np.asarray(given, np.float32))
        fr = f["frames/pixels"]
        assert fr.shape == (3, SIZE, SIZE, 3) and fr.attrs["origin"] == "upper"
        assert (fr[0, 0] == 255).all() and (fr[0, -1] == 0).all()
        np.testing.assert_array_equal(f["frames/pixels_egocentric"][1], obs_list[1]["pixels_egocentric"].transpose(1, 2, 0))
        cams = [x.decode() if isinstance(x, bytes) else x for x in f["tokens/camera"][()]]
        assert cams == ["", "pixels", "pixels_egocentric", "", ""]


def test_degenerate_target_is_warned_in_the_file(tmp_path):
    """0.5*||f||^2 of the action head's input (after ln_f and BAKU's orthogonal lm_head) is 128
    at every step: the file says so. The default action_features (the head's first hidden
    layer) gets no warning on the same steps."""
    p = tmp_path / "degenerate.h5"
    agent = agent_for()
    rec = baku_repo.recorder(agent, feature_target="head_input")
    with pytest.warns(TargetWarning, match="action_features"):
        with rec:
            rec.begin_episode(str(p))
            run(agent, 4, p, rec)
    with h5py.File(p, "r") as f:
        v = f["steps/target/action_features"][()]
        np.testing.assert_allclose(v, 128.0, rtol=1e-4)
        w = f["steps/grad/action_features"].attrs["warning"]
        assert "constant over the episode" in w and "below action's" in w
        assert f["meta"].attrs["action_features_target"] == "head_input"
    p2 = tmp_path / "default.h5"
    agent = agent_for()
    rec = baku_repo.recorder(agent)
    with warnings.catch_warnings():
        warnings.simplefilter("error", TargetWarning)
        with rec:
            rec.begin_episode(str(p2))
            run(agent, 4, p2, rec)
    with h5py.File(p2, "r") as f:
        assert "warning" not in f["steps/grad/action_features"].attrs
        v = f["steps/target/action_features"][()]
        assert (v.max() - v.min()) / v.max() > 1e-3


def test_plain_recorder_on_bcagent_says_what_to_do():
    agent = agent_for()
    with pytest.raises(RecorderError) as e:
        Recorder(agent, "transformer.h.*.attn", {"a": lambda out: out.mean.sum()})
    msg = str(e.value)
    assert "BCAgent is not a torch.nn.Module" in msg and "actor (Actor)" in msg and "baku_repo.recorder" in msg
    with pytest.raises(RecorderError) as e:
        Recorder(agent.actor, "transformer.h.*.attn", {"a": lambda out: out.mean.sum()})
    assert "'_policy.transformer.h.*.attn'" in str(e.value)


def test_pickle_episode_has_names_and_origin(tmp_path):
    agent = agent_for()
    rec = baku_repo.recorder(agent)
    with rec:
        rec.begin_episode(str(tmp_path / "ep.pkl"),
                          names={"proprio": baku_repo.LIBERO_PROPRIO_NAMES, "action": baku_repo.LIBERO_ACTION_NAMES},
                          frames_origin={"pixels": "upper", "pixels_egocentric": "upper"})
        run(agent, 2, tmp_path / "ep.pkl", rec)
    with open(tmp_path / "ep.pkl", "rb") as fh:
        tree = pickle.load(fh)
    assert tree["steps"]["proprio"]["names"] == baku_repo.LIBERO_PROPRIO_NAMES
    assert tree["steps"]["action"]["names"] == baku_repo.LIBERO_ACTION_NAMES
    assert tree["frames"]["pixels"]["origin"] == "upper" and tree["frames"]["pixels"]["data"].shape == (2, SIZE, SIZE, 3)


def _spatial_reference(agent, obs_list):
    """BAKU's act() under enable_grad, unrecorded: the projection layer's input (F) kept by a
    pre-hook at each encoder call, the actor's output kept by a wrapper that hands act() a
    detached copy, and torch.autograd.grad of the action target with respect to each F. Per
    step: {pixel key: grad_x_act of the current frame}."""
    import utils   # BAKU's own
    from attnscope_recorder.recording import detach

    maps = []
    for step, obs in enumerate(obs_list):
        kept, outs = [], []
        h = agent.encoder.projection_layer.register_forward_pre_hook(lambda m, a: kept.append(a[0]))
        real = agent.actor.forward

        def fwd(*a, **k):
            o = real(*a, **k)
            outs.append(o)
            return detach(o)

        agent.actor.forward = fwd
        try:
            with torch.enable_grad(), utils.eval_mode(agent):
                agent.act(dict(obs), PROMPT, STATS, step, 0, eval_mode=True)
        finally:
            del agent.actor.forward
            h.remove()
        y = 0.5 * outs[0].mean[0, -1, :7].pow(2).sum()
        gs = torch.autograd.grad(y, kept[:2])
        maps.append({k: torch.relu((g[-1].double() * F[-1].detach().double()).sum(0)).numpy()
                     for k, F, g in zip(["pixels", "pixels_egocentric"], kept, gs)})
    return maps


@pytest.mark.parametrize("overrides", [(), ("suite.history=true", "suite.eval_history_len=3")],
                         ids=["no-history", "history"])
def test_replay_spatial_and_film_on_bakus_agent(tmp_path, overrides):
    """With replay, spatial maps and FiLM: act() runs inside the recorded step, its actions are
    still bit-equal to an unrecorded agent's, the maps equal plain autograd's, and the faithfulness
    of the episode replays BAKU's actor to the recording."""
    from attnscope_recorder.faithfulness import evaluate

    steps = 4
    plain, obs_list = run(agent_for(*overrides), steps)
    agent = agent_for(*overrides)
    rec = baku_repo.recorder(agent, replay=True, spatial=True, film=True)
    p = tmp_path / "ep.h5"
    with rec:
        rec.begin_episode(str(p))
        got, _ = run(agent, steps, path=p, rec=rec)
        rec.end_episode()
    for a, b in zip(plain, got):
        np.testing.assert_array_equal(a, b)
    want = _spatial_reference(agent_for(*overrides), obs_list)
    with h5py.File(p, "r") as f:
        g = f["steps/spatial"]
        assert list(g.attrs["cameras"]) == ["pixels", "pixels_egocentric"]
        for t in range(steps):
            for k in ("pixels", "pixels_egocentric"):
                m = g[f"grad_x_act/action/{k}"]
                assert m.shape == (steps, SIZE // 8, SIZE // 8) and m.attrs["module"] == "encoder.projection_layer"
                np.testing.assert_allclose(m[t], want[t][k], rtol=5e-3, atol=2e-3 * want[t][k].max())
        share = f["steps/film/action/share"][()]
        assert ((share > 0) & (share < 1)).all()
        assert f["steps/inputs"].attrs["module"] == "" and list(f["steps/inputs"].attrs["args"])[0] == "obs"
        shapes = f["steps/inputs/_shape_obs"][()]
        if overrides:
            assert [int(s[1]) for s in shapes] == [4, 7, 10, 10]     # lang + 1, 2, 3, 3 steps of 3 features
        else:
            assert (shapes[:, 1] == 4).all()
    # (Shapley sampled past 5 tokens, with few permutations: quick; its exactness is test_faithfulness's.)
    evaluate(str(p), baku_repo.recorder(agent_for(*overrides), replay=True), methods=["chefer_mean", "raw"],
             exact_max_tokens=5, shapley_permutations=4, random_orders=4)
    with h5py.File(p, "r") as f:
        g = f["faithfulness"]
        assert g.attrs["replay"] == "passed" and g.attrs["replay_target_action"] <= 1e-6
        n = len(f["tokens/label"])
        mask = f["steps/token_mask"][()] if "steps/token_mask" in f else np.ones((steps, n), np.uint8)
        np.testing.assert_array_equal(g["n_removable"][()], mask.sum(1) - 1)
        c = list(g.attrs["methods"]).index("chefer_mean")
        for st in g.attrs["strategies"]:
            for t in range(steps):
                m = int(g["n_removable"][t])
                order = g[f"{st}/action/order"][t, c]
                assert set(order[:m]) == set(np.flatnonzero(mask[t])) - {mask.shape[1] - 1} and (order[m:] == -1).all()
                assert np.isfinite(g[f"{st}/action/curves_action"][t, c]).all()


def test_faithfulness_command_line_builds_bakus_agent_and_loads_its_snapshot(tmp_path, capsys):
    """`python -m attnscope_recorder.faithfulness --policy baku`: the adapter
    (`baku_repo.faithfulness_recorder`) builds BAKU's agent for the file (its config, seeded as
    BAKU seeds, sized by the file's frames) and loads a snapshot as eval.py does (the workspace's
    keys left out); the replay reproduces the recording only with the snapshot's weights."""
    from attnscope_recorder.faithfulness import main as faith_main

    seed = 3
    cfg = baku_repo.compose(ROOT, ["device=cpu", f"seed={seed}"])
    import utils   # BAKU's own (compose put it on sys.path)

    utils.set_seed_everywhere(seed)
    shapes = {"pixels": (3, SIZE, SIZE), "pixels_egocentric": (3, SIZE, SIZE), "proprioceptive": (9,)}
    agent = baku_repo.make_agent(cfg, shapes, (7,), max_episode_len=40, max_state_dim=64)
    with torch.no_grad():                     # other weights than the seed's: only the snapshot has them
        for p in agent.actor.parameters():
            p.add_(0.01 * torch.randn_like(p))
    snap = tmp_path / "snapshot.pt"
    torch.save(dict(agent.save_snapshot(), timer=None, _global_step=7, _global_episode=1), snap)
    p = tmp_path / "ep.h5"
    agent.buffer_reset()
    with baku_repo.recorder(agent, replay=True) as rec:
        rec.begin_episode(str(p))
        run(agent, 2, path=p, rec=rec)
        rec.end_episode()
    before = open(p, "rb").read()
    args = [str(p), "--policy", "baku", "--baku-root", ROOT, "--seed", str(seed), "--random-orders", "2"]
    assert faith_main(args) == 1                                   # the seed's weights: refused
    assert "differs from the recording at step 0" in capsys.readouterr().err
    assert open(p, "rb").read() == before
    assert faith_main(args + ["--snapshot", str(snap)]) == 0
    with h5py.File(p, "r") as f:
        g = f["faithfulness"]
        assert g.attrs["replay"] == "passed" and g.attrs["policy"] == str(snap)
        assert g["knockout/action/curves_action"].shape[0] == 2
    capsys.readouterr()
    assert faith_main(args + ["--snapshot", str(tmp_path / "none.pt")]) == 1
    assert f"snapshot {tmp_path / 'none.pt'}: no such file" in capsys.readouterr().err
