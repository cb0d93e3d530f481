"""The adapter for BAKU's own code (github.com/siddhanthaldar/BAKU): record a real `BCAgent`
inside BAKU's unchanged evaluation loop.

    import sys; sys.path.insert(0, "BAKU/baku")       # BAKU's code imports `agent`, `utils`
    from attnscope_recorder import baku_repo

    rec = baku_repo.recorder(agent)                     # agent: BAKU's BCAgent
    with rec:
        rec.begin_episode("ep.h5", meta={"task_name": ...})
        while not time_step.last():
            with torch.no_grad(), utils.eval_mode(agent):          # BAKU's loop, unchanged
                action = agent.act(obs, prompt, norm_stats, step, global_step, eval_mode=True)
            time_step = env.step(action)
            rec.log(obs=obs, action=action, reward=time_step.reward,
                    success=time_step.observation["goal_achieved"])
        rec.end_episode()

Nothing of BAKU is imported here: the user's checkout is on their `sys.path`, and everything is
read from the agent itself. What is recorded (docs/BAKU.md):

- the entry is `agent.actor` (the GPT trunk and the action head); BAKU's `act()` runs the image,
  proprio and language encoders before it, under the caller's `no_grad`. The gradient with
  respect to an attention tensor only flows downstream of it, through the actor, so running the
  actor alone with gradients enabled gives the same gradients as running all of `act()` so.
- layers: every `_policy.transformer.h.<i>.attn` (any `n_layer`).
- tokens, from the agent's `pixel_keys`, `proprio_key`, `use_language` and `prompt`: `lang`
  first, then per step of the window (oldest first, as BAKU orders them) one token per pixel key,
  the proprio token and the action token; the readout is the current step's action token (the
  last). With `history`, the window fills up over the first steps: the file lays out the full
  window and `steps/token_mask` says which tokens a step had (FORMAT.md).
- targets: `action` = 0.5*||a_t||^2 of the first action of the chunk predicted at this step,
  before temporal aggregation, in the network's output space (before BAKU's `post_process`);
  `action_features` = 0.5*||h_t||^2 of the action head's first hidden layer at the current action
  token (`feature_target="head_hidden"`, the default; see docs/BAKU.md for why not the head's
  input, which LayerNorm and an orthogonal projection keep at norm 16 at every step).
- series: `action_chunk` [K, A] (the chunk predicted at this step, network space),
  `action_features` [D] (the action head's input at the current action token) and, from
  `log`, the executed action `act()` returned, the proprio as the environment gave it (`act()`
  normalises `obs[proprio_key]` in its dict: the adapter keeps a copy from before), the frames
  of the pixel keys (CHW, already upright in BAKU's LIBERO wrapper) as HWC.
"""

from __future__ import annotations

import os
import re
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import distributions as _dist
from torch import nn

from .capture.select import attention_paths
from .errors import RecorderError, SetupError, UsageError
from .recorder import Recorder
from .targets import Target
from .writer import Tokens

TRUNK_LAYER = re.compile(r"_policy\.transformer\.h\.(\d+)\.attn")
FEATURE_TARGETS = ("head_hidden", "pre_ln_f", "head_input")
LIBERO_PROPRIO_NAMES = [f"joint_{i}" for i in range(7)] + ["gripper_left", "gripper_right"]
LIBERO_ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


# ---- where BAKU is --------------------------------------------------------------------------

def locate(root: Optional[str] = None) -> Optional[str]:
    """A BAKU checkout (the folder holding baku/agent/baku.py): `root`, else $ATTNSCOPE_BAKU_ROOT,
    else ../shared/third_party/BAKU beside this repository, else /work/shared/third_party/BAKU.
    None where none of them holds BAKU."""
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    cands = [root] if root else [
        os.environ.get("ATTNSCOPE_BAKU_ROOT"),
        os.path.join(os.path.dirname(repo), "shared", "third_party", "BAKU"),
        "/work/shared/third_party/BAKU",
    ]
    for c in cands:
        if c and os.path.isfile(os.path.join(c, "baku", "agent", "baku.py")):
            return os.path.abspath(c)
    return None


def add_to_path(root: str) -> str:
    """Puts `root`/baku first on sys.path (BAKU imports `agent`, `utils` as top-level modules)."""
    import sys

    code = os.path.join(root, "baku")
    if not os.path.isfile(os.path.join(code, "agent", "baku.py")):
        raise RecorderError(f"{root} is not a BAKU checkout: no baku/agent/baku.py in it")
    if code not in sys.path:
        sys.path.insert(0, code)
    return code


LIBERO_OBS_SHAPES = {"pixels": (3, 128, 128), "pixels_egocentric": (3, 128, 128), "proprioceptive": (9,)}


def compose(root: str, overrides: Sequence[str] = (), config_name: str = "config_eval"):
    """BAKU's hydra config, composed as `eval.py`'s `@hydra.main(config_path="cfgs",
    config_name="config_eval")` does, with command-line style overrides
    (e.g. "suite.history=true", "device=cpu"). `root_dir` is set to `root`."""
    from hydra import compose as _compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    add_to_path(root)
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=os.path.join(root, "baku", "cfgs"), version_base=None):
        return _compose(config_name=config_name, overrides=[f"root_dir={root}", *overrides])


def make_agent(cfg: Any, obs_shapes: Mapping[str, Sequence[int]], action_shape: Sequence[int],
               max_episode_len: int, max_state_dim: int):
    """BAKU's `BCAgent` from a composed config, as `eval.py`'s `make_agent` builds it (the obs
    and action shapes the environment's specs give; the episode length and state size its
    dataset gives)."""
    import hydra

    cfg.suite.task_make_fn.max_episode_len = int(max_episode_len)
    cfg.suite.task_make_fn.max_state_dim = int(max_state_dim)
    shapes = {k: tuple(int(x) for x in obs_shapes[k]) for k in cfg.suite.pixel_keys}
    if cfg.use_proprio:
        shapes[cfg.suite.proprio_key] = tuple(int(x) for x in obs_shapes[cfg.suite.proprio_key])
    shapes[cfg.suite.feature_key] = (int(max_state_dim),)
    cfg.agent.obs_shape = shapes
    cfg.agent.action_shape = tuple(int(x) for x in action_shape)
    return hydra.utils.instantiate(cfg.agent)


SNAPSHOT_WORKSPACE_KEYS = ("timer", "_global_step", "_global_episode")  # WorkspaceIL's, not the agent's


def load_snapshot(agent: Any, path: str, device: str = "cpu") -> Any:
    """Loads a BAKU `snapshot.pt` into the agent as `eval.py` does (`bc_weight`): the payload
    without the workspace's own keys, `load_snapshot(..., eval=True)`. Returns the agent."""
    import torch

    if not os.path.isfile(path):
        raise UsageError(f"snapshot {path}: no such file")
    with open(path, "rb") as f:
        try:
            payload = torch.load(f, map_location=device, weights_only=False)
        except TypeError:                                     # torch < 1.13: no weights_only
            f.seek(0)
            payload = torch.load(f, map_location=device)
    if not isinstance(payload, dict):
        raise UsageError(f"snapshot {path}: a {type(payload).__name__}, not the dict BAKU's training saves")
    agent.load_snapshot({k: v for k, v in payload.items() if k not in SNAPSHOT_WORKSPACE_KEYS}, eval=True)
    return agent


def agent_for_episode(f: Any, root: str, overrides: Sequence[str] = (), seed: int = 2, device: str = "cpu",
                      snapshot: Optional[str] = None, max_state_dim: int = 64, path: str = "episode"):
    """BAKU's `BCAgent` for an episode it recorded (an open h5py file): the config composed with
    the overrides, the agent sized by the file's frames, proprio and actions (its pixel keys'
    frames must be there), seeded as BAKU seeds (`utils.set_seed_everywhere`), the snapshot
    loaded where given. Returns (agent, cfg)."""
    cfg = compose(root, [f"device={device}", f"seed={seed}", *overrides])
    import utils  # BAKU's (compose put its checkout on sys.path)

    shapes = {}
    for k in cfg.suite.pixel_keys:
        if f"frames/{k}" not in f:
            raise UsageError(f"{path}: no frames/{k} (BAKU's pixel key) to size the agent by")
        _, h, w = f[f"frames/{k}"].shape[:3]
        shapes[k] = (3, int(h), int(w))
    shapes[cfg.suite.proprio_key] = (int(f["steps/proprio"].shape[1]),) if "steps/proprio" in f else (9,)
    act = (int(f["steps/action"].shape[1]),) if "steps/action" in f else (7,)
    max_len = int(f["meta"].attrs.get("baku_max_episode_len", 600)) if "meta" in f else 600
    utils.set_seed_everywhere(cfg.seed)
    agent = make_agent(cfg, shapes, act, max_episode_len=max_len, max_state_dim=max_state_dim)
    if snapshot:
        load_snapshot(agent, snapshot, device)
    return agent, cfg


def faithfulness_recorder(f: Any, options: Any):
    """The `--policy baku` of `python -m attnscope_recorder.faithfulness`: the recorder (with
    replay) of BAKU's agent for the episode `f` (an open h5py file), from the command line's
    options (`baku_root`, `overrides`, `seed`, `device`, `snapshot`, `max_state_dim`); and a
    note naming the weights."""
    root = locate(getattr(options, "baku_root", None))
    if root is None:
        raise SetupError("--policy baku: no BAKU checkout (--baku-root, or $ATTNSCOPE_BAKU_ROOT)")
    snapshot = getattr(options, "snapshot", None)
    agent, cfg = agent_for_episode(f, root, list(getattr(options, "overrides", ()) or ()),
                                   seed=getattr(options, "seed", 2), device=getattr(options, "device", "cpu"),
                                   snapshot=snapshot, max_state_dim=getattr(options, "max_state_dim", 64),
                                   path=getattr(f, "filename", "episode"))
    return recorder(agent, replay=True), (snapshot or f"BAKU BCAgent random init, seed {cfg.seed}")


# ---- the agent's layout ---------------------------------------------------------------------

def _require(agent: Any, names: Sequence[str]) -> None:
    missing = [n for n in names if not hasattr(agent, n)]
    if missing:
        raise RecorderError(
            f"{type(agent).__name__} is not BAKU's BCAgent: it has no {', '.join(missing)} "
            "(baku_repo records agent.baku.BCAgent)"
        )


def trunk_layers(actor: nn.Module) -> List[str]:
    """The actor's GPT attention modules, layer 0 first."""
    hits = sorted(((int(m.group(1)), n) for n in attention_paths(actor) if (m := TRUNK_LAYER.fullmatch(n))))
    if not hits:
        raise RecorderError(
            f"no _policy.transformer.h.<i>.attn in {type(actor).__name__}; the modules that hold "
            f"attention are: {', '.join(attention_paths(actor)) or 'none'}"
        )
    return [n for _, n in hits]


class TokenLayout:
    """BAKU's token sequence for its actor: the prompt tokens, then per step of the window the
    observation tokens and the action token, oldest step first."""

    def __init__(self, agent: Any):
        _require(agent, ("actor", "obs_type", "use_language", "prompt", "eval_history_len"))
        if agent.obs_type != "pixels":
            raise RecorderError(f"obs_type {agent.obs_type!r}: baku_repo records pixel agents (obs_type 'pixels')")
        self.pixel_keys = list(agent.pixel_keys)
        self.proprio_key = agent.proprio_key if agent.use_proprio else None
        prompt: List[tuple] = []
        if agent.use_language:
            prompt.append(("lang", "lang", ""))
        if agent.prompt not in (None, "text", "one_hot"):
            prompt += [(f"prompt_{k}", "image", "") for k in self.pixel_keys]
            if self.proprio_key:
                prompt.append((f"prompt_{self.proprio_key}", "proprio", ""))
        step = [(k, "image", k) for k in self.pixel_keys]
        if self.proprio_key:
            step.append((self.proprio_key, "proprio", ""))
        step.append(("action", "action", ""))
        self.prompt, self.step = prompt, step
        self.window = int(agent.eval_history_len)
        self.n = len(prompt) + self.window * len(step)

    def tokens(self) -> Tokens:
        rows = list(self.prompt)
        offsets = [0] * len(self.prompt)
        for j in range(self.window):
            rows += self.step
            offsets += [j - (self.window - 1)] * len(self.step)
        return Tokens(label=[r[0] for r in rows], modality=[r[1] for r in rows],
                      camera=[r[2] for r in rows], readout=self.n - 1, mask="causal", step_offset=offsets)

    def steps_in(self, n: int) -> int:
        p, s = len(self.prompt), len(self.step)
        w, rem = divmod(n - p, s)
        if rem or not 1 <= w <= self.window:
            raise RecorderError(
                f"the actor saw {n} tokens; BAKU's layout here is {p} prompt tokens + 1..{self.window} "
                f"steps of {s} (labels {[r[0] for r in self.step]})"
            )
        return w

    def positions(self, n: int) -> List[int]:
        """Where a step's n tokens sit in the full window: the prompt, then the last w steps."""
        p, s = len(self.prompt), len(self.step)
        w = self.steps_in(n)
        return list(range(p)) + list(range(p + (self.window - w) * s, self.n))


# ---- targets and series ---------------------------------------------------------------------

def _mean(out: Any) -> torch.Tensor:
    """The actor's prediction: the mean of the distribution its head returns."""
    if isinstance(out, _dist.Distribution):
        return out.mean
    raise RecorderError(
        f"the actor returned a {type(out).__name__}; baku_repo reads a distribution's mean "
        "(policy_head deterministic or gmm)"
    )


def first_relu(head: nn.Module) -> str:
    for n, m in head.named_modules():
        if isinstance(m, nn.ReLU):
            return n
    raise RecorderError(f"{type(head).__name__} has no ReLU: no hidden layer to take action_features from")


def baku_targets(agent: Any, feature_target: str) -> Dict[str, Any]:
    """The two targets and the taps they read."""
    A, K = int(agent._act_dim), int(agent.num_queries)
    if feature_target not in FEATURE_TARGETS:
        raise RecorderError(f"feature_target must be one of {', '.join(FEATURE_TARGETS)}, not {feature_target!r}")
    action = Target(
        "action",
        lambda out: 0.5 * _mean(out)[0, -1, :A].pow(2).sum(),
        "0.5*||a_t||^2 of the first action of the chunk the actor predicts at step t (before temporal "
        "aggregation), in the network's output space (before post_process)",
    )
    hidden = "_action_head." + first_relu(agent.actor._action_head)
    taps = {
        "head_hidden": (hidden, "output"),
        "pre_ln_f": ("_policy.transformer.ln_f", "input"),
        "head_input": ("_action_head", "input"),
    }
    about = {
        "head_hidden": f"the action head's first hidden layer ({hidden}, after its ReLU)",
        "pre_ln_f": "the GPT's residual stream before ln_f",
        "head_input": "the action head's input (after ln_f and lm_head; its norm is the same at every step)",
    }
    features = Target(
        "action_features",
        lambda out, taps: 0.5 * taps[feature_target][0, -1].pow(2).sum(),
        f"0.5*||h_t||^2, h_t = {about[feature_target]} at the current action token, step t",
    )
    series = {
        "action_chunk": lambda out: _mean(out)[0, -1].reshape(K, A),
        "action_features": lambda out, taps: taps["head_input"][0, -1],
    }
    return {"targets": [action, features], "taps": taps, "series": series}


def _frame(x: Any, key: str) -> np.ndarray:
    """A pixel key's observation, CHW uint8 (frame-stacked: the last 3 channels are the current
    frame), as HWC."""
    a = np.asarray(x)
    if a.ndim != 3 or a.shape[0] % 3 != 0 or a.dtype != np.uint8:
        raise RecorderError(f"obs[{key!r}]: expected uint8 [3k, H, W] (CHW), got {a.dtype} {a.shape}")
    return np.ascontiguousarray(a[-3:].transpose(1, 2, 0))


# ---- the recorder ---------------------------------------------------------------------------

class BakuRecorder(Recorder):
    """A `Recorder` on a BCAgent's actor that also wraps `agent.act` while attached, to keep the
    observation as the environment gave it and what `act()` returned. See the module docstring."""

    def __init__(self, agent: Any, feature_target: str = "head_hidden",
                 extra_targets: Optional[Mapping[str, Any]] = None,
                 extra_series: Optional[Mapping[str, Any]] = None, replay: bool = False,
                 spatial: bool = False, spatial_pixels: bool = False, film: bool = False, **options: Any):
        _require(agent, ("actor", "act", "_act_dim", "num_queries", "pixel_keys"))
        if getattr(agent.actor, "_policy_type", "gpt") != "gpt":
            raise RecorderError(f"policy_type {agent.actor._policy_type!r} has no attention: baku_repo records 'gpt'")
        self.agent = agent
        self.layout = TokenLayout(agent)
        parts = baku_targets(agent, feature_target)
        targets = list(parts["targets"])
        if extra_targets:
            from .targets import as_targets

            targets += as_targets(extra_targets)
        series = dict(parts["series"], **dict(extra_series or {}))
        options.setdefault("tokens", self.layout.tokens())
        if self.layout.window > 1:
            options.setdefault("token_positions", self.layout.positions)
        A = int(agent._act_dim)
        options.setdefault("action", lambda out: _mean(out)[0, -1, :A])
        if replay:
            options.setdefault("replay", True)
        if spatial or spatial_pixels:
            options.setdefault("spatial", spatial_specs(agent, self.layout))
            options.setdefault("spatial_pixels", spatial_pixels)
        if film:
            options.setdefault("film", film_spec(agent))
        super().__init__(agent.actor, trunk_layers(agent.actor), targets, series=series,
                         taps=parts["taps"], **options)
        self.feature_target = feature_target
        self._act_obs: Any = None
        self._raw_proprio: Optional[np.ndarray] = None
        self._act_out: Optional[np.ndarray] = None
        self._act_step: Optional[int] = None

    def attach(self) -> "BakuRecorder":
        if self.attached:
            return self
        if "act" in vars(self.agent):
            raise RecorderError("agent.act is already wrapped (another recorder attached?)")
        real = self.agent.act

        def act(obs, prompt, norm_stats, step, global_step, eval_mode=False):
            key = self.layout.proprio_key
            self._act_obs = obs
            self._raw_proprio = np.array(obs[key], copy=True) if key and key in obs else None
            if self.plan:
                # The encoders run in act(), before the actor: the spatial maps' and FiLM's modules
                # must be in the step (gradients enabled from here; the actor's output still goes
                # back detached under the loop's no_grad).
                with self.outer_step():
                    out = real(obs, prompt, norm_stats, step, global_step, eval_mode=eval_mode)
            else:
                out = real(obs, prompt, norm_stats, step, global_step, eval_mode=eval_mode)
            self._act_out = np.array(out, copy=True)
            self._act_step = int(step)
            return out

        self.agent.act = act
        try:
            super().attach()
        except BaseException:
            vars(self.agent).pop("act", None)
            raise
        return self

    def detach(self) -> None:
        vars(self.agent).pop("act", None)
        super().detach()

    def log(self, obs: Optional[Mapping[str, Any]] = None, frames: Optional[Mapping[str, np.ndarray]] = None,
            t: Optional[int] = None, **series: Any) -> None:
        """`obs`: BAKU's observation dict of the step (the one `act()` got): frames of the pixel
        keys and the proprio as the environment gave it. `action` defaults to what `act()`
        returned, `t` to its `step`."""
        frames = dict(frames or {})
        if obs is not None:
            for k in self.layout.pixel_keys:
                if k not in obs:
                    raise RecorderError(f"log(obs=...): no {k!r} in the observation (pixel_keys {self.layout.pixel_keys})")
                frames.setdefault(k, _frame(obs[k], k))
            key = self.layout.proprio_key
            if key and "proprio" not in series:
                if obs is self._act_obs and self._raw_proprio is not None:
                    series["proprio"] = self._raw_proprio          # as the env gave it, not normalised
                elif key in obs:
                    series["proprio"] = np.asarray(obs[key])
        if series.get("action") is None and self._act_out is not None:
            series["action"] = self._act_out
        if t is None:
            t = self._act_step
        super().log(frames=frames, t=t, **series)

    def begin_episode(self, path: str, tokens: Any = None, meta: Optional[Mapping[str, Any]] = None,
                      names: Optional[Mapping[str, Sequence[str]]] = None, frames_origin: Any = "upper",
                      kind: Optional[str] = None, attn_dtype: Any = np.float32):
        m = dict(agent_meta(self.agent), **dict(meta or {}))
        m.setdefault("action_features_target", self.feature_target)
        return super().begin_episode(path, tokens=tokens, meta=m, names=names, frames_origin=frames_origin,
                                     kind=kind, attn_dtype=attn_dtype)


def _encoders(agent: Any) -> Dict[str, Any]:
    """pixel key -> (its encoder, the encoder's name, its call index in act())."""
    keys = list(agent.pixel_keys)
    if getattr(agent, "encoder_type", "resnet") != "resnet":
        raise RecorderError(f"encoder_type {agent.encoder_type!r}: spatial maps and FiLM are recorded from BAKU's "
                            "ResnetEncoder (encoder_type resnet)")
    if agent.separate_encoders:
        return {k: (agent.encoder[k], f"encoder[{k!r}]", 0) for k in keys}
    # One shared encoder, called once per pixel key in order (act()), before any prompt image.
    return {k: (agent.encoder, "encoder", i) for i, k in enumerate(keys)}


def spatial_specs(agent: Any, layout: "TokenLayout") -> Dict[str, Dict[str, Any]]:
    """Per pixel key: the FiLM-conditioned map the encoder's spatial projection reads (the input
    of `projection_layer`: [128, 16, 16] for 128 x 128 frames), of the current frame (the last of
    the history window), and the encoder's pixels (for `input_x_grad`). BAKU's frames are upright."""
    out = {}
    for k, (enc, name, call) in _encoders(agent).items():
        if not hasattr(enc, "projection_layer"):
            raise RecorderError(f"{name} has no projection_layer: not BAKU's ResnetEncoder")
        # The projection is the encoder's last step: with maps alone, the ResNet runs without a graph.
        out[k] = dict(module=enc.projection_layer, name=f"{name}.projection_layer", where="input", call=call,
                      index=-1, pixels=enc, pixels_name=name, input_origin="upper", quiet=[enc])
    return out


def film_spec(agent: Any) -> Dict[str, Any]:
    """BAKU's FiLM: the `lang` argument of the (shared) image encoder, the projected instruction
    as the encoder sees it; the GPT's input (`_policy`) is the token sequence."""
    if not (agent.use_language and agent.film):
        raise RecorderError("film=True: this agent has no FiLM (use_language and film must be true)")
    if agent.separate_encoders:
        raise RecorderError("film=True: separate_encoders=true gives one FiLM'd encoder per camera; "
                            "record film with the shared encoder (BAKU's default)")
    return dict(module=agent.encoder, name="encoder", arg="lang", tokens=agent.actor._policy,
                tokens_name="_policy")


def agent_meta(agent: Any) -> Dict[str, Any]:
    """What a file should say about the agent."""
    keys = ("policy_head", "temporal_agg", "num_queries", "eval_history_len", "use_language", "use_proprio",
            "prompt", "film", "norm", "separate_encoders", "encoder_type", "max_episode_len")
    out: Dict[str, Any] = {"agent": "BAKU BCAgent (siddhanthaldar/BAKU)"}
    for k in keys:
        v = getattr(agent, k, None)
        if isinstance(v, (bool, int, float, str)):
            out[f"baku_{k}"] = v
    out["baku_history"] = int(getattr(agent, "eval_history_len", 1)) > 1
    n_layer = len(trunk_layers(agent.actor))
    out["baku_n_layer"] = n_layer
    return out


def recorder(agent: Any, **options: Any) -> BakuRecorder:
    """A configured `BakuRecorder` for BAKU's `BCAgent` (see the module docstring). Options:
    `feature_target` ("head_hidden", "pre_ln_f" or "head_input"), `extra_targets`,
    `extra_series`, `replay` (the actor's arguments per step: the features after the encoders,
    the prompt count, the stddev), `spatial` (both cameras' maps, `spatial_specs`),
    `spatial_pixels`, `film` (`film_spec`), and `Recorder`'s own (`tokens`, `token_positions`,
    `batch_index`, ...). With spatial or film, act() runs inside the recorded step
    (`Recorder.outer_step`), so the encoders are part of it."""
    return BakuRecorder(agent, **options)
