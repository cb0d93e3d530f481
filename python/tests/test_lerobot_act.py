"""LeRobot's ACTPolicy (lerobot 0.4.4's own code, built at random initialisation from its
ACTConfig, the ResNet-18 backbone without pretrained weights) recorded by
`attnscope_recorder.lerobot` inside LeRobot's own evaluation loop: `lerobot_eval.rollout` on
LeRobot's PushT env (gym-pusht), with the policy's own pre/postprocessors.

Needs the venv of python/lerobot_policy_venv.sh (lerobot over the torch 2 venv; python/ci.sh
part 5 makes it and runs this file in it); elsewhere the tests skip, saying what is missing."""

from __future__ import annotations

import copy
import importlib.util
import math
import os
import subprocess

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from attnscope_recorder import RecorderError
from attnscope_recorder import lerobot as lr

_missing = [m for m in ("lerobot", "gymnasium", "gym_pusht") if importlib.util.find_spec(m) is None]
if _missing:
    pytest.skip(f"LeRobot's policies need {', '.join(_missing)}: not installed here "
                "(python/lerobot_policy_venv.sh makes the venv; python/ci.sh part 5 runs this file in it)",
                allow_module_level=True)
try:
    from lerobot.configs.types import FeatureType
    from lerobot.envs.configs import PushtEnv
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts import lerobot_eval
except ImportError as e:   # lerobot's policies import torch >= 2 APIs
    pytest.skip(f"lerobot's ACT does not import here ({e}); python/lerobot_policy_venv.sh makes a venv where "
                "it does", allow_module_level=True)

from test_rust_cli import find_bin, run_json

torch.set_num_threads(1)

SIZE = 96            # PushT's camera, rendered at 96 x 96 (LeRobot's PushT datasets' size)
EPISODE = 12         # env steps per rollout
STATS = {
    "observation.state": {"mean": torch.full((2,), 256.0), "std": torch.full((2,), 100.0)},
    "observation.image": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
    "action": {"mean": torch.full((2,), 256.0), "std": torch.full((2,), 100.0)},
}
_policies = {}


def env_cfg():
    return PushtEnv(observation_height=SIZE, observation_width=SIZE, episode_length=EPISODE)


def make_vec_env(n_envs=1):
    """LeRobot's PushT through its own make_env (a gymnasium SyncVectorEnv)."""
    return make_env(env_cfg(), n_envs=n_envs)["pusht"][0]


def policy_for(**overrides):
    """An ACTPolicy at its initial weights (seed 0), features from the PushT env's config,
    ACTConfig's defaults otherwise (ResNet-18 without pretrained weights: none can be fetched),
    built once per set of overrides; a deep copy each time."""
    key = tuple(sorted(overrides.items()))
    if key not in _policies:
        feats = env_to_policy_features(env_cfg())
        cfg = ACTConfig(input_features={k: v for k, v in feats.items() if v.type != FeatureType.ACTION},
                        output_features={k: v for k, v in feats.items() if v.type == FeatureType.ACTION},
                        pretrained_backbone_weights=None, device="cpu", **overrides)
        torch.manual_seed(0)
        _policies[key] = ACTPolicy(cfg)
    p = copy.deepcopy(_policies[key])
    p.eval()
    p.reset()
    return p


def processors(policy):
    return make_pre_post_processors(policy.config, dataset_stats=STATS)


def batches(steps, seed=0):
    """The batches select_action gets in lerobot_eval.rollout: PushT's observations of a
    scripted walk, through preprocess_observation and the policy's preprocessor."""
    env = make_vec_env()
    obs, _ = env.reset(seed=[seed])
    rng = np.random.default_rng(seed)
    out = []
    pre, _ = processors(policy_for(chunk_size=10, n_action_steps=1))
    for _ in range(steps):
        o = preprocess_observation(obs)
        o["task"] = [""]
        out.append((o, pre(dict(o))))
        obs, *_ = env.step(rng.uniform(100, 400, size=(1, 2)))
    env.close()
    return out


class Reference:
    """The same policy with no recorder: each nn.MultiheadAttention of the ACT encoder and
    decoder runs an attention written here (in-projection, softmax(q k^T / sqrt(d)), the values,
    the out-projection), checked against torch's own module (its output, and its per-head weights
    with need_weights=True, average_attn_weights=False), its softmax kept; the model is called
    with gradients on, and torch.autograd.grad taken of each target with respect to what was kept."""

    def __init__(self, policy):
        self.policy = policy
        self.kept = {"encoder": [], "decoder": [], "cross": []}
        self.hidden = []
        m = policy.model
        mods = ([("encoder", l.self_attn) for l in m.encoder.layers]
                + [("decoder", l.self_attn) for l in m.decoder.layers]
                + [("cross", l.multihead_attn) for l in m.decoder.layers])
        for kind, mha in mods:
            mha.forward = self._forward(kind, mha)
        m.decoder.layers[-1].linear2.register_forward_pre_hook(lambda mod, a: self.hidden.append(a[0]))

    def _forward(self, kind, mha):
        real = mha.forward

        def forward(query, key, value, key_padding_mask=None, need_weights=True, attn_mask=None,
                    average_attn_weights=True, is_causal=False):
            assert key_padding_mask is None and attn_mask is None and not mha.batch_first
            L, B, E = query.shape
            S, H = key.shape[0], mha.num_heads
            d = E // H
            wq, wk, wv = mha.in_proj_weight.chunk(3)
            bq, bk, bv = mha.in_proj_bias.chunk(3)
            q = F.linear(query, wq, bq).reshape(L, B, H, d).permute(1, 2, 0, 3)
            k = F.linear(key, wk, bk).reshape(S, B, H, d).permute(1, 2, 0, 3)
            v = F.linear(value, wv, bv).reshape(S, B, H, d).permute(1, 2, 0, 3)
            a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), dim=-1)       # [B, H, L, S]
            self.kept[kind].append(a)
            o = mha.out_proj((a @ v).permute(2, 0, 1, 3).reshape(L, B, E))
            with torch.no_grad():
                t_out, t_w = real(query, key, value, need_weights=True, average_attn_weights=False)
            np.testing.assert_allclose(o.detach().numpy(), t_out.numpy(), rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(a.detach().numpy(), t_w.numpy(), rtol=1e-4, atol=1e-6)
            return o, None

        return forward

    def step(self, batch):
        for v in self.kept.values():
            v.clear()
        self.hidden.clear()
        b = dict(batch)
        b["observation.images"] = [batch[k] for k in self.policy.config.image_features]
        with torch.enable_grad():
            actions, _ = self.policy.model(b)
        atts = [a for kind in ("encoder", "decoder", "cross") for a in self.kept[kind]]
        ga = torch.autograd.grad(0.5 * actions[0, 0].pow(2).sum(), atts, retain_graph=True)
        gf = torch.autograd.grad(0.5 * self.hidden[0][0, 0].pow(2).sum(), atts)
        return actions.detach(), dict(self.kept), {"action": ga, "action_features": gf}


def _close(a, b, what, rtol=1e-5, atol=1e-7):
    a = np.asarray(a)
    b = b.detach().numpy() if isinstance(b, torch.Tensor) else np.asarray(b)
    assert a.shape == b.shape, f"{what}: {a.shape} != {b.shape}"
    np.testing.assert_allclose(a, b, rtol=rtol, atol=atol, err_msg=what)


def test_recorded_equals_independent_hooks(tmp_path):
    """Per call of select_action (n_action_steps=1: the model runs every step), the recorded
    attention of every encoder, decoder and cross layer is the softmax ACT computed and used, per
    head, and the gradients of both targets are torch.autograd.grad with respect to it (see
    `Reference`), zero where they must be (the first decoder self-attention); on file as
    recorded, with the token layout of the PushT camera's ResNet grid."""
    policy = policy_for(chunk_size=10, n_action_steps=1, n_decoder_layers=2)
    ref = Reference(policy_for(chunk_size=10, n_action_steps=1, n_decoder_layers=2))
    rec = lr.recorder(policy)
    names = [l.name for l in rec.layers]
    assert names == ([f"model.encoder.layers.{i}.self_attn" for i in range(4)]
                     + [f"model.decoder.layers.{i}.self_attn" for i in range(2)]
                     + [f"model.decoder.layers.{i}.multihead_attn" for i in range(2)])
    lay = rec.layout
    assert lay.rows[:2] == [("latent", "other", "", (-1, -1)), ("state", "proprio", "", (-1, -1))]
    assert lay.grid == (3, 3) and lay.n == 2 + 9 and lay.q == 10
    p = tmp_path / "ep.h5"
    kinds = ("encoder", "decoder", "cross")
    first = None
    with rec:
        rec.begin_episode(str(p))
        for step, (obs, batch) in enumerate(batches(3)):
            with torch.inference_mode():          # as lerobot_eval.rollout calls it
                action = policy.select_action(batch)
            actions, atts, grads = ref.step(batch)
            _close(rec.last.series["action_chunk"], actions[0], f"step {step} chunk", rtol=1e-5, atol=1e-6)
            _close(action[0], actions[0, 0], f"step {step} action", rtol=1e-5, atol=1e-6)
            for kind in kinds:
                assert rec.last.attn[kind].shape[0] == len(atts[kind])
                for l, a in enumerate(atts[kind]):
                    _close(rec.last.attn[kind][l], a[0], f"step {step} attn {kind} {l}", atol=1e-6)
            j = 0
            for kind in kinds:
                for l in range(len(atts[kind])):
                    for t in ("action", "action_features"):
                        g = rec.last.grad[t][kind][l]
                        if (kind, l) == ("decoder", 0):
                            # Known by construction: the decoder's input is zeros, so the first
                            # self-attention's values are all the same row (the in-projection's
                            # bias) and its weights, summing to 1, cannot change its output.
                            assert np.abs(g).max() == 0 and float(grads[t][j].abs().max()) == 0
                            continue
                        assert np.abs(g).max() > 0, f"step {step} grad {t} {kind} {l} all zero"
                        _close(g, grads[t][j][0], f"step {step} grad {t} {kind} {l}", rtol=1e-5,
                               atol=1e-7 * float(np.abs(g).max()))
                    j += 1
            rec.log(observation=obs, action=action.numpy(), reward=0.0, success=False)
            if first is None:
                first = copy.deepcopy(rec.last.attn)
    with h5py.File(p, "r") as f:
        for kind in kinds:
            np.testing.assert_array_equal(f[f"steps/attn/{kind}"][0], first[kind])
        assert f["steps/attn/encoder"].shape == (3, 4, 8, 11, 11)
        assert f["steps/attn/decoder"].shape == (3, 2, 8, 10, 10)
        assert f["steps/attn/cross"].shape == (3, 2, 8, 10, 11)
        assert [x.decode() for x in f["tokens/label"][()]] == ["latent", "state"] + ["image"] * 9
        assert [x.decode() for x in f["tokens/decoder/label"][()]] == [f"action_{k}" for k in range(10)]
        assert f["tokens/decoder"].attrs["readout"] == 0
        assert f["tokens/patch"][2].tolist() == [0, 0] and f["tokens/patch"][10].tolist() == [2, 2]
        assert list(f["tokens"].attrs["patch_grid"]) == [3, 3]
        assert list(f["steps/t"][()]) == [0, 1, 2]
    # Detached: the policy's own select_action and MHA forwards again.
    assert "select_action" not in vars(policy)
    assert all("forward" not in vars(l.self_attn) for l in policy.model.encoder.layers)


def test_recorded_and_unrecorded_rollouts_equal(tmp_path):
    """lerobot_eval.rollout on PushT, two envs: the executed actions, rewards and successes of a
    recorded rollout equal, bit for bit, those of the same policy unrecorded (ACT's action queue,
    the postprocessor's unnormalisation and all)."""
    plain_policy = policy_for(chunk_size=10, n_action_steps=5)
    pre, post = processors(plain_policy)
    env = make_vec_env(2)
    plain = lerobot_eval.rollout(env, plain_policy, lr_identity(), lr_identity(), pre, post, seeds=[3, 4])
    env.close()
    policy = policy_for(chunk_size=10, n_action_steps=5)
    pre, post = processors(policy)
    env = make_vec_env(2)
    recorded = lr.record_rollout(env, policy, str(tmp_path / "ep.h5"), pre, post, seeds=[3, 4])
    env.close()
    diff = float((plain["action"] - recorded["action"]).abs().max())
    assert torch.equal(plain["action"], recorded["action"]), f"recorded and unrecorded actions differ by {diff}"
    assert torch.equal(plain["reward"], recorded["reward"])
    assert torch.equal(plain["success"], recorded["success"])
    assert torch.equal(plain["done"], recorded["done"])
    # Detached after the rollout: LeRobot's own select_action, the env's own step.
    assert "select_action" not in vars(policy) and "step" not in vars(env)


def lr_identity():
    from lerobot.processor import PolicyProcessorPipeline

    return PolicyProcessorPipeline(steps=[])


@pytest.fixture(scope="module")
def rollout_file(tmp_path_factory):
    """A recorded lerobot_eval.rollout on PushT: two envs, element 1 recorded, n_action_steps=5
    (the model runs at env steps 0, 5, 10 of 12), with the observations rollout returns."""
    path = str(tmp_path_factory.mktemp("lerobot") / "pusht_act.h5")
    policy = policy_for(chunk_size=10, n_action_steps=5)
    pre, post = processors(policy)
    env = make_vec_env(2)
    rec = lr.recorder(policy, batch_index=1)
    seen = []
    real = lerobot_eval.preprocess_observation

    def keep(o):                        # what rollout sees each step, before the preprocessor
        out = real(o)
        seen.append({k: v.clone() for k, v in out.items()})
        return out

    lerobot_eval.preprocess_observation = keep
    try:
        res = lr.record_rollout(env, policy, path, pre, post, seeds=[5, 6], rec=rec,
                                meta={"task_name": "PushT-v0", "env_name": "pusht"})
    finally:
        lerobot_eval.preprocess_observation = real
        env.close()
    return path, res, seen


def test_rollout_file_holds_the_calls_steps(rollout_file):
    """One recorded step per call of the model (env steps 0, 5, 10), each with batch element 1's
    frame (as LeRobot gave it to the policy, back to uint8 exactly), state, executed action (after
    the postprocessor), reward and success; the chunk's first action unnormalised by the
    postprocessor's stats is the executed action."""
    path, res, seen = rollout_file
    with h5py.File(path, "r") as f:
        t = list(f["steps/t"][()])
        assert t == [0, 5, 10]
        for i, s in enumerate(t):
            img = seen[s]["observation.image"][1].numpy()
            np.testing.assert_array_equal(f["frames/image"][i], np.rint(img.transpose(1, 2, 0) * 255).astype(np.uint8))
            np.testing.assert_array_equal(f["steps/proprio"][i], seen[s]["observation.state"][1].numpy())
            np.testing.assert_array_equal(f["steps/action"][i], res["action"][1, s].numpy().astype(np.float32))
            assert f["steps/reward"][i] == np.float32(res["reward"][1, s])
            chunk0 = f["steps/action_chunk"][i, 0] * 100.0 + 256.0      # STATS' action mean/std
            np.testing.assert_allclose(chunk0, f["steps/action"][i], rtol=1e-5)
            np.testing.assert_array_equal(f["steps/policy_action"][i], f["steps/action_chunk"][i, 0])
        assert f["meta"].attrs["complete"]
        assert f["meta"].attrs["lerobot_policy"] == "act"
        assert f["meta"].attrs["lerobot_chunk_size"] == 10
        assert f["meta"].attrs["lerobot_pretrained_backbone_weights"] == "None"
        assert f["meta"].attrs["task_name"] == "PushT-v0"
        assert f["steps/attn/encoder"].shape == (3, 4, 8, 11, 11)
        for tgt in ("action", "action_features"):
            assert "warning" not in f[f"steps/grad/{tgt}"].attrs, f[f"steps/grad/{tgt}"].attrs.get("warning")


def test_rollout_file_opens_in_attnscope(rollout_file):
    """The recorded file opens in the inspector's commands: `info` (the encoder-decoder layout,
    the decoder's readout, the tokens, the camera, the targets) and `summary` (the relevancy
    shares of the token groups)."""
    path, _, _ = rollout_file
    binary = find_bin()
    (info,) = run_json([binary, "info", "--json", path])
    assert info["steps"] == 3
    assert info["attention"] == {"kind": "encoder-decoder", "encoder_layers": 4, "decoder_layers": 1,
                                 "heads": 8, "queries": 10}
    assert info["readout"] == 0
    assert info["tokens"] == ["latent", "state"] + ["image"] * 9
    assert info["targets"] == ["action", "action_features"]
    assert [(c["name"], c["height"], c["width"]) for c in info["cameras"]] == [("image", 96, 96)]
    assert info["warnings"] == []
    p = subprocess.run([binary, "summary", path], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    for group in ("latent", "state", "image"):
        assert group in p.stdout, p.stdout


def test_refused_with_a_reason(tmp_path):
    """What the adapter cannot record is refused, saying why."""
    with pytest.raises(RecorderError, match="not a LeRobot policy"):
        lr.recorder(torch.nn.Linear(2, 2))
    policy = policy_for(chunk_size=10, n_action_steps=1)
    # A reduced recording (FORMAT.md steps/reduced) is single-stream; ACT's attention is not.
    with pytest.raises(RecorderError, match="reduce= with ACT: .* encoder-decoder"):
        lr.recorder(policy, reduce=True)
    with pytest.raises(RecorderError, match="flow= is SmolVLA's"):
        lr.recorder(policy, flow=0)
    rec = lr.recorder(policy)
    with rec:
        with pytest.raises(RecorderError, match="already wrapped"):
            lr.recorder(policy).attach()
        rec.begin_episode(str(tmp_path / "ep.h5"))
        obs, batch = batches(1)[0]
        policy.select_action(batch)
        with pytest.raises(RecorderError, match=r"not in \[0, 1\]"):
            rec.log(observation=batch)             # normalised by the preprocessor: not a frame
        with pytest.raises(RecorderError, match="no 'observation.image'"):
            rec.log(observation={"observation.state": obs["observation.state"]})
        rec.log(observation=obs)
        rec.end_episode()


def _eval_args(policy_dir, out):
    return [f"--policy.path={policy_dir}", "--env.type=pusht", f"--env.episode_length={EPISODE}",
            f"--env.observation_height={SIZE}", f"--env.observation_width={SIZE}", "--eval.n_episodes=2",
            "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out}"]


def test_lerobot_eval_recorded(tmp_path):
    """`python -m attnscope_recorder.lerobot_eval --record-dir D <lerobot-eval's flags>`: LeRobot's
    own command line, on an ACTPolicy saved with save_pretrained (and its processors) and loaded
    back by lerobot-eval's make_policy: one file per rollout, whose rewards add up to
    eval_info.json's per-episode sums, with the seeds lerobot-eval used; the episodes' rewards and
    successes equal those of lerobot-eval run without the recorder."""
    import json
    import sys

    policy = policy_for(chunk_size=10, n_action_steps=1)
    pre, post = processors(policy)
    pdir = tmp_path / "act_pusht"
    policy.save_pretrained(str(pdir))
    pre.save_pretrained(str(pdir))
    post.save_pretrained(str(pdir))
    py = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=py + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    rec_dir, out_rec, out_plain = tmp_path / "rec", tmp_path / "eval_rec", tmp_path / "eval_plain"
    p = subprocess.run([sys.executable, "-m", "attnscope_recorder.lerobot_eval", "--record-dir", str(rec_dir),
                        *_eval_args(pdir, out_rec)], capture_output=True, text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "2 episode file(s)" in p.stderr
    p = subprocess.run([sys.executable, "-m", "lerobot.scripts.lerobot_eval", *_eval_args(pdir, out_plain)],
                       capture_output=True, text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    (rec_m,) = [t["metrics"] for t in json.loads((out_rec / "eval_info.json").read_text())["per_task"]]
    (plain_m,) = [t["metrics"] for t in json.loads((out_plain / "eval_info.json").read_text())["per_task"]]
    assert rec_m["sum_rewards"] == plain_m["sum_rewards"] and rec_m["successes"] == plain_m["successes"]
    files = sorted(os.listdir(rec_dir))
    assert files == ["episode_0000.h5", "episode_0001.h5"]
    binary = find_bin()
    for k, name in enumerate(files):
        with h5py.File(rec_dir / name, "r") as f:
            assert list(f["steps/t"][()]) == list(range(EPISODE))
            np.testing.assert_allclose(f["steps/reward"][()].astype(np.float64).sum(), rec_m["sum_rewards"][k],
                                       rtol=1e-6, atol=1e-9)
            assert f["meta"].attrs["seed"] == 1000 + k          # lerobot-eval's default seed, one per episode
            assert f["meta"].attrs["episode_index"] == k
            assert f["meta"].attrs["env_name"] == "pusht"
            assert f["meta"].attrs["complete"]
        (info,) = run_json([binary, "info", "--json", str(rec_dir / name)])
        assert info["steps"] == EPISODE and info["attention"]["kind"] == "encoder-decoder"


def test_lerobot_eval_refuses_a_batch_index_outside_the_batch(tmp_path):
    from attnscope_recorder import lerobot_eval as le
    from attnscope_recorder.errors import UsageError

    policy = policy_for(chunk_size=10, n_action_steps=1)
    pre, post = processors(policy)
    env = make_vec_env(1)
    try:
        with pytest.raises(UsageError, match="--record-batch-index 3: the rollout's batch has 1 env"):
            le.recorded_rollout(lerobot_eval.rollout, str(tmp_path), 3, "pusht")(
                env, policy, lr_identity(), lr_identity(), pre, post, seeds=[0])
    finally:
        env.close()
    assert os.listdir(tmp_path) == []


def test_two_cameras_and_env_state(tmp_path):
    """An ACT with two cameras (`observation.images.<cam>`, LIBERO's layout), the state and an
    environment state, on select_action batches: tokens latent, state, env_state, then each
    camera's 3 x 3 grid in config order, named without the prefix; the recorded attention equals
    the independent one; the frames come from LeRobot's observation (float [0, 1]) and from the
    env's own `pixels` dict, the same bytes."""
    from lerobot.configs.types import PolicyFeature

    feats_in = {"observation.state": PolicyFeature(FeatureType.STATE, (8,)),
                "observation.environment_state": PolicyFeature(FeatureType.ENV, (5,)),
                "observation.images.agentview": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)),
                "observation.images.eye_in_hand": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE))}
    feats_out = {"action": PolicyFeature(FeatureType.ACTION, (7,))}

    def build():
        torch.manual_seed(1)
        cfg = ACTConfig(input_features=feats_in, output_features=feats_out, pretrained_backbone_weights=None,
                        device="cpu", chunk_size=10, n_action_steps=1)
        return ACTPolicy(cfg).eval()

    policy, ref = build(), Reference(build())
    rec = lr.recorder(policy)
    labels = ["latent", "state", "env_state"] + ["agentview"] * 9 + ["eye_in_hand"] * 9
    assert [r[0] for r in rec.layout.rows] == labels
    assert [r[2] for r in rec.layout.rows] == ["", "", ""] + ["agentview"] * 9 + ["eye_in_hand"] * 9
    rng = np.random.default_rng(2)
    p = tmp_path / "ep.h5"
    raw_frames = []
    with rec:
        rec.begin_episode(str(p))
        for step in range(2):
            raw = {"pixels": {c: rng.integers(0, 256, (1, SIZE, SIZE, 3), dtype=np.uint8)
                              for c in ("agentview", "eye_in_hand")},
                   "agent_pos": rng.normal(size=(1, 8)), "environment_state": rng.normal(size=(1, 5))}
            obs = preprocess_observation(raw)        # LeRobot's: observation.images.<cam>, state, env state
            batch = {k: v for k, v in obs.items()}   # stats-free: the model sees the observation as it is
            with torch.inference_mode():
                policy.select_action(batch)
            _, atts, _ = ref.step(batch)
            for kind in ("encoder", "decoder", "cross"):
                for l, a in enumerate(atts[kind]):
                    _close(rec.last.attn[kind][l], a[0], f"step {step} attn {kind} {l}", atol=1e-6)
            if step == 0:
                rec.log(observation=obs)              # frames from LeRobot's float observation
            else:
                rec.log(observation=raw)              # frames from the env's pixels dict
            raw_frames.append(raw)
        rec.end_episode()
    with h5py.File(p, "r") as f:
        assert f["steps/attn/encoder"].shape == (2, 4, 8, 21, 21)
        assert [x.decode() for x in f["tokens/label"][()]] == labels
        for step, raw in enumerate(raw_frames):
            for cam in ("agentview", "eye_in_hand"):
                np.testing.assert_array_equal(f[f"frames/{cam}"][step], raw["pixels"][cam][0])
            np.testing.assert_array_equal(f["steps/proprio"][step], raw["agent_pos"][0].astype(np.float32))


def test_images_of_another_shape_than_the_config_refused(tmp_path):
    """ACT takes images of any size; the file's token layout is made from the config's image
    shape. Images of another shape (PushT renders 96 x 96 whatever the config says) are refused
    at the call, saying both counts, and the step is not written."""
    feats = env_to_policy_features(PushtEnv(observation_height=224, observation_width=224))
    torch.manual_seed(0)
    cfg = ACTConfig(input_features={k: v for k, v in feats.items() if v.type != FeatureType.ACTION},
                    output_features={k: v for k, v in feats.items() if v.type == FeatureType.ACTION},
                    pretrained_backbone_weights=None, device="cpu", chunk_size=10, n_action_steps=1)
    policy = ACTPolicy(cfg).eval()
    rec = lr.recorder(policy)
    assert rec.layout.n == 2 + 7 * 7
    obs, batch = batches(1)[0]              # 96 x 96 images
    p = tmp_path / "ep.h5"
    with rec:
        rec.begin_episode(str(p))
        with pytest.raises(RecorderError, match=r"ACT saw 11 encoder tokens and 10 decoder queries; .* has 51 and 10"):
            policy.select_action(batch)
        assert rec.stop_episode() is None    # no step recorded: no file
    assert not p.exists() and not os.path.exists(str(p) + ".part")
