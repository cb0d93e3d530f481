"""The adapter for LeRobot's policies (github.com/huggingface/lerobot): record a policy inside
LeRobot's own evaluation loop, `policy.select_action` on its batches (as `lerobot-eval`'s
`rollout()` calls it, under `torch.inference_mode()`, between the policy's preprocessor and
postprocessor).

    from attnscope_recorder import lerobot as lr

    rec = lr.recorder(policy)                      # policy: LeRobot's ACTPolicy
    with rec:
        rec.begin_episode("ep.h5", meta={"task_name": ...})
        policy.reset()
        for step in range(T):                      # lerobot_eval.rollout's loop, unchanged
            observation = preprocess_observation(env_obs)
            batch = preprocessor(env_preprocessor(add_envs_task(env, observation)))
            with torch.inference_mode():
                action = policy.select_action(batch)
            action = postprocessor(action)
            env_obs, reward, terminated, truncated, info = env.step(action.numpy())
            rec.log(observation=observation, action=action, reward=reward, success=...)
        rec.end_episode()

`lr.record_rollout(...)` runs LeRobot's own `lerobot_eval.rollout` with the recorder attached
(the loop above is LeRobot's code, not a copy).

Nothing of LeRobot is imported here: everything is read from the policy itself (its `config`
and modules). Policies: ACT (`policy.name == "act"`, below) and SmolVLA (`"smolvla"`: its own
capture, `lerobot_smolvla.py`; one single-stream step per call, the prefix pass's rows and the
action expert's at one flow step, `flow=`; its file is opened at the episode's first call, whose
batch gives the language tokens; reduced (FORMAT.md steps/reduced, the other action tokens as
extra readouts) where a call's full tensors exceed `auto_reduce_bytes`, 16 MB: `reduce="auto"`,
the default; `reduce=None` records them whole, `reduce=Reduce(...)` as it says).
What is recorded of ACT (docs/RECORDER.md, "LeRobot's policies"):

- one recorded step per call of the model (`policy.model`, the ACT network): ACT predicts a
  chunk and `select_action` calls the model only when its action queue is empty, every
  `n_action_steps` environment steps (every step with `n_action_steps=1` or temporal
  ensembling). `steps/t` is the environment step of each call (`select_action` calls since
  `begin_episode`); `log()` after an environment step in which the model was not called keeps
  nothing (the file's series are those of the calls' steps).
- `select_action` is wrapped while attached: it runs with inference mode off (`lerobot-eval` calls
  it under `torch.inference_mode()`, whose tensors cannot enter autograd), the batch's inference
  tensors cloned into plain ones (same values); its result goes back as before.
- layers: the encoder-decoder layout of docs/FORMAT.md, per head (each `nn.MultiheadAttention`'s
  softmax as its forward computes it): `attn/encoder` = `model.encoder.layers.<i>.self_attn`,
  `attn/decoder` = `model.decoder.layers.<i>.self_attn`, `attn/cross` =
  `model.decoder.layers.<i>.multihead_attn`. The VAE encoder runs only in training, and is not
  recorded.
- tokens (encoder side, the order ACT stacks them): `latent` (the VAE latent, zeros at
  inference), `state` (`observation.state`, where the config has it), `env_state`
  (`observation.environment_state`), then each camera of `config.image_features`, in that
  order, one token per cell of its ResNet feature map, row by row (`camera`, `patch` (row, col),
  `patch_grid` (rows, cols)). Decoder queries: `action_0` .. `action_<chunk_size-1>` (the
  predicted chunk, query k = action k); the readout is query 0, the action `select_action`
  executes first.
- targets: `action` = 0.5*||a_0||^2, the first action of the chunk the model predicts, in the
  policy's normalised space (before the postprocessor); `action_features` = 0.5*||h||^2, h the
  last decoder layer's feed-forward hidden (after its activation) at query 0. (The decoder's
  output and the action head's input end in a LayerNorm, whose output norm is nearly constant:
  the same reason baku_repo takes the action head's hidden layer.)
- series: `action_chunk` [chunk_size, A] (normalised), `action_features` [D] (the action head's
  input at query 0) and, from `log`, the frames of each camera, `proprio` (`observation.state`),
  the executed `action` (after the postprocessor: pass it), `reward`, `success`; and
  `policy_action`, what `select_action` returned (normalised).
"""

from __future__ import annotations

import json
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import nn

from .errors import RecorderError
from .recorder import Recorder
from .targets import Target
from .writer import Tokens

IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
POLICIES = ("act", "smolvla")


def _name(policy: Any) -> str:
    name = getattr(policy, "name", None) or getattr(type(policy), "name", None)
    if not isinstance(name, str):
        raise RecorderError(f"{type(policy).__name__} is not a LeRobot policy: it has no `name` "
                            f"(lerobot's PreTrainedPolicy subclasses have one; recorded here: {', '.join(POLICIES)})")
    return name


def camera_name(key: str) -> str:
    """A camera's name in the file: the image feature's key without `observation.images.`
    (`observation.image` alone: `image`)."""
    if key.startswith(IMAGE_PREFIX):
        return key[len(IMAGE_PREFIX):]
    return key.rsplit(".", 1)[-1]


# ---- ACT ------------------------------------------------------------------------------------

def act_layers(policy: nn.Module) -> Dict[str, List[str]]:
    """The ACT network's attention modules by FORMAT.md kind, layer 0 first."""
    model = getattr(policy, "model", None)
    enc = getattr(getattr(model, "encoder", None), "layers", None)
    dec = getattr(getattr(model, "decoder", None), "layers", None)
    if enc is None or dec is None:
        raise RecorderError(f"{type(policy).__name__}.model has no encoder.layers and decoder.layers: "
                            "not LeRobot's ACT network")
    return {
        "encoder": [f"model.encoder.layers.{i}.self_attn" for i in range(len(enc))],
        "decoder": [f"model.decoder.layers.{i}.self_attn" for i in range(len(dec))],
        "cross": [f"model.decoder.layers.{i}.multihead_attn" for i in range(len(dec))],
    }


def _feature_grid(policy: nn.Module, shape: Sequence[int]) -> tuple:
    """The (rows, cols) of the ResNet feature map ACT's backbone gives for an image of `shape`
    (C, H, W): the backbone run once on zeros (its FrozenBatchNorm keeps no state)."""
    backbone = policy.model.backbone
    p = next(backbone.parameters())
    with torch.no_grad():
        fm = backbone(torch.zeros((1, *[int(x) for x in shape]), dtype=p.dtype, device=p.device))["feature_map"]
    return int(fm.shape[-2]), int(fm.shape[-1])


class ActLayout:
    """ACT's encoder tokens and decoder queries, from the policy's config (and its backbone's
    feature-map size for the configured image shape)."""

    def __init__(self, policy: nn.Module):
        cfg = policy.config
        rows: List[tuple] = [("latent", "other", "", (-1, -1))]
        if getattr(cfg, "robot_state_feature", None):
            rows.append(("state", "proprio", "", (-1, -1)))
        if getattr(cfg, "env_state_feature", None):
            rows.append(("env_state", "other", "", (-1, -1)))
        self.cameras: Dict[str, str] = {}
        grids = []
        for key, feat in (getattr(cfg, "image_features", None) or {}).items():
            cam = camera_name(key)
            self.cameras[key] = cam
            h, w = _feature_grid(policy, feat.shape)
            grids.append((h, w))
            rows += [(cam, "image", cam, (r, c)) for r in range(h) for c in range(w)]
        self.rows = rows
        self.grid = grids[0] if grids and all(g == grids[0] for g in grids) else None
        self.n = len(rows)
        self.q = int(cfg.chunk_size)

    def tokens(self) -> Tokens:
        has_patch = any(r[3] != (-1, -1) for r in self.rows)
        return Tokens(label=[r[0] for r in self.rows], modality=[r[1] for r in self.rows],
                      camera=[r[2] for r in self.rows], readout=0, mask="none",
                      patch=[r[3] for r in self.rows] if has_patch else None,
                      patch_grid=list(self.grid) if self.grid and has_patch else None,
                      decoder={"label": [f"action_{k}" for k in range(self.q)], "readout": 0})


def act_targets(policy: nn.Module, batch_index: int) -> Dict[str, Any]:
    """ACT's two targets, its series and the taps they read."""
    n_dec = len(policy.model.decoder.layers)
    hidden = f"model.decoder.layers.{n_dec - 1}.linear2"
    b = batch_index
    action = Target(
        "action",
        lambda out: 0.5 * out[0][b, 0].pow(2).sum(),
        "0.5*||a_0||^2 of the first action of the chunk ACT predicts at this call, in the policy's "
        "normalised action space (before the postprocessor)",
    )
    features = Target(
        "action_features",
        lambda out, taps: 0.5 * taps["ffn_hidden"][0, b].pow(2).sum(),
        f"0.5*||h||^2, h = the last decoder layer's feed-forward hidden ({hidden} input, after the "
        "activation) at query 0 (action 0)",
    )
    taps = {"ffn_hidden": (hidden, "input"), "head_input": ("model.action_head", "input")}
    series = {
        "action_chunk": lambda out: out[0][b],
        "action_features": lambda out, taps: taps["head_input"][b, 0],
    }
    return {"targets": [action, features], "taps": taps, "series": series}


def _config_meta(policy: nn.Module) -> Dict[str, Any]:
    cfg = policy.config
    out: Dict[str, Any] = {"agent": f"LeRobot {type(policy).__name__} (huggingface/lerobot)",
                           "lerobot_policy": _name(policy)}
    try:
        import lerobot  # the policy's own package, for its version

        out["lerobot_version"] = str(getattr(lerobot, "__version__", "?"))
    except Exception:  # noqa: BLE001 - the version is informative only
        pass
    keys = ("chunk_size", "n_action_steps", "n_obs_steps", "dim_model", "n_heads", "dim_feedforward",
            "n_encoder_layers", "n_decoder_layers", "vision_backbone", "pretrained_backbone_weights",
            "replace_final_stride_with_dilation", "pre_norm", "use_vae", "latent_dim",
            "temporal_ensemble_coeff")
    for k in keys:
        v = getattr(cfg, k, None)
        if isinstance(v, (bool, int, float, str)):
            out[f"lerobot_{k}"] = v
        elif v is None and hasattr(cfg, k):
            out[f"lerobot_{k}"] = "None"
    feats = {}
    for attr in ("input_features", "output_features"):
        for key, f in (getattr(cfg, attr, None) or {}).items():
            feats[key] = {"type": str(getattr(getattr(f, "type", None), "name", f)),
                          "shape": [int(x) for x in getattr(f, "shape", ())]}
    if feats:
        out["lerobot_features"] = json.dumps(feats)
    if out["lerobot_policy"] == "smolvla":
        from .lerobot_smolvla import config_meta

        out.update(config_meta(policy))
    return out


# ---- frames and the environment side --------------------------------------------------------

def _row(x: Any, b: int) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    return a[b] if a.ndim >= 1 and a.shape[0] > b else a


def _frame(x: Any, b: int, key: str) -> np.ndarray:
    """An image of the batch as the file stores it, uint8 HWC: LeRobot's CHW float in [0, 1]
    (what `preprocess_observation` gives) or the environment's HWC uint8."""
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if a.ndim == 4:
        a = a[b]
    if a.ndim != 3:
        raise RecorderError(f"{key}: expected an image [B, C, H, W] or [B, H, W, C], got shape {a.shape}")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a if a.shape[-1] in (1, 3) else a.transpose(1, 2, 0))
    if a.dtype.kind != "f":
        raise RecorderError(f"{key}: dtype {a.dtype}; expected uint8 or float in [0, 1]")
    if a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = a.transpose(1, 2, 0)
    lo, hi = float(np.nanmin(a)), float(np.nanmax(a))
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo < -1e-3 or hi > 1 + 1e-3:
        raise RecorderError(f"{key}: float image with values {lo:.3g}..{hi:.3g}, not in [0, 1]: pass the "
                            "observation before the policy's preprocessor normalises it (lerobot's "
                            "preprocess_observation output), or frames= yourself")
    return np.ascontiguousarray(np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8))


def _plain(batch: Any) -> Any:
    """The batch with its inference tensors (made under torch.inference_mode) cloned into plain
    ones, which autograd can save: same values."""
    if isinstance(batch, torch.Tensor):
        return batch.clone() if batch.is_inference() else batch
    if isinstance(batch, dict):
        return {k: _plain(v) for k, v in batch.items()}
    if isinstance(batch, list):
        return [_plain(v) for v in batch]
    if isinstance(batch, tuple):
        return tuple(_plain(v) for v in batch)
    return batch


# ---- the recorder ---------------------------------------------------------------------------

class LeRobotRecorder(Recorder):
    """A `Recorder` on a LeRobot policy's model that also wraps `policy.select_action` while
    attached. See the module docstring."""

    def __init__(self, policy: Any, extra_targets: Optional[Mapping[str, Any]] = None,
                 extra_series: Optional[Mapping[str, Any]] = None, flow: Any = "last",
                 reduce_actions: bool = False, auto_reduce_bytes: int = 16_000_000, **options: Any):
        name = _name(policy)
        if name not in POLICIES:
            raise RecorderError(f"LeRobot policy {name!r} ({type(policy).__name__}) is not recorded by this adapter; "
                                f"it records {', '.join(POLICIES)}")
        if not isinstance(policy, nn.Module) or not hasattr(policy, "select_action"):
            raise RecorderError(f"{type(policy).__name__} is not a LeRobot policy module with select_action")
        self.policy = policy
        self.kind = name
        b = int(options.get("batch_index", 0))
        self._deferred: Optional[Dict[str, Any]] = None
        self._auto_reduce = False
        self.auto_reduce_bytes = int(auto_reduce_bytes)
        flow_cap = None
        if name == "act":
            if flow != "last":
                raise RecorderError("flow= is SmolVLA's (which flow step's action attention is recorded); ACT has none")
            if options.get("reduce") == "auto":
                options["reduce"] = None        # ACT's steps are small: 0.33 MB a call at chunk 100
            if options.get("reduce"):
                raise RecorderError("reduce= with ACT: a reduced recording (FORMAT.md steps/reduced) is for "
                                    "single-stream attention, and ACT's is encoder-decoder (attn/encoder, decoder, "
                                    "cross); ACT's steps are small (0.33 MB a call at chunk 100): record them whole")
            self.layout: Any = ActLayout(policy)
            parts = act_targets(policy, b)
            layers: Any = act_layers(policy)
            options.setdefault("tokens", self.layout.tokens())
            kw: Dict[str, Any] = dict(taps=parts["taps"], entry=policy.model)
        else:
            from . import lerobot_smolvla as sv

            sv.check_supported(policy)
            # reduce="auto" (the default): the steps are reduced where a call's tensors (its
            # attention and one gradient per target, float16) exceed auto_reduce_bytes, decided
            # at the episode's first call, when the token count is known (SmolVLA's real size
            # with two cameras: 74 MB a call; the tests' tiny one: 0.3 MB).
            self._auto_reduce = options.get("reduce", "auto") == "auto"
            if self._auto_reduce:
                options["reduce"] = None
            for k in ("replay", "token_mask", "token_positions", "taps", "spatial", "film", "entry", "capture",
                      "reductions"):
                if options.get(k):
                    raise RecorderError(f"{k}= is not offered for SmolVLA by this adapter (its capture is its own: "
                                        "lerobot_smolvla.py)")
            self.layout = None          # made at the episode's first call, from its batch
            flow_cap = sv.FlowCapture(policy, [], flow)
            parts = sv.targets(policy, flow_cap, b)
            layers = {"self": sv.layer_paths(policy)}
            kw = dict(entry=policy.model, entry_method="sample_actions", token_mask=self._smolvla_mask)
        targets = list(parts["targets"])
        if extra_targets:
            from .targets import as_targets

            targets += as_targets(extra_targets)
        series = dict(parts["series"], **dict(extra_series or {}))
        super().__init__(policy, layers, targets, series=series, **kw, **options)
        if flow_cap is not None:
            flow_cap.layers = list(self.layers)
            self.capture = flow_cap
        self._flow = flow_cap
        if reduce_actions and (name != "smolvla" or (self.reduce is None and not self._auto_reduce)):
            raise RecorderError("reduce_actions=True: the action tokens as extra readouts of a reduced recording "
                                "(reduce=...) of SmolVLA")
        self._reduce_actions = bool(reduce_actions)
        self._env_step = -1
        self._called = False
        self._policy_action: Optional[np.ndarray] = None

    def _smolvla_mask(self, out: Any) -> Any:
        """SmolVLA's token mask of the step: the model's own prefix pad masks (language padding,
        empty cameras, prefix padding) of the recorded element, then the action tokens (all
        present); the call's token counts checked against the episode's layout first."""
        cap = self._flow
        if cap.pad is None:
            raise RecorderError("SmolVLA: embed_prefix did not run in the call")
        pad = cap.pad[self.batch_index].detach().to(torch.bool)
        q = int(cap.actions[0].shape[-2])
        if self.layout is not None:
            self.layout.check_call(int(pad.shape[0]) + q, q)
        return torch.cat([pad, torch.ones(q, dtype=torch.bool, device=pad.device)])

    def attach(self) -> "LeRobotRecorder":
        if self.attached:
            return self
        if "select_action" in vars(self.policy):
            raise RecorderError("policy.select_action is already wrapped (another recorder attached?)")
        real = self.policy.select_action

        def select_action(batch, *args, **kwargs):
            before = self.steps_recorded
            self._before_call(batch)
            self._env_step += 1
            # lerobot-eval calls select_action under torch.inference_mode(): the recorded step
            # needs autograd, so inference mode is off inside (the values are the same).
            with torch.inference_mode(False):
                out = real(_plain(batch), *args, **kwargs)
            self._called = self.steps_recorded > before
            if self._called and self.kind == "act":
                self._check_step()
            if self._called and isinstance(out, torch.Tensor):
                self._policy_action = _row(out, self.batch_index).astype(np.float32)
            return out

        self.policy.select_action = select_action
        try:
            super().attach()
        except BaseException:
            vars(self.policy).pop("select_action", None)
            raise
        return self

    def _check_step(self) -> None:
        """The call's token counts against the layout made from the config: a camera whose images
        are not the config's shape gives another feature-map grid (ACT takes any size)."""
        a = self.last.attn
        n, q = a["encoder"].shape[-1], a["cross"].shape[-2]
        if (n, q) == (self.layout.n, self.layout.q):
            return
        self._pending = None            # not written: its tokens are not the file's
        cams = ", ".join(f"{k} {tuple(f.shape)}" for k, f in (self.policy.config.image_features or {}).items())
        raise RecorderError(
            f"ACT saw {n} encoder tokens and {q} decoder queries; the layout made from the policy's config "
            f"has {self.layout.n} and {self.layout.q} (cameras {cams or 'none'}, feature grid "
            f"{self.layout.grid}): the images given are not the shape config.image_features says")

    def _before_call(self, batch: Any) -> None:
        """SmolVLA: the episode's file is opened at its first call, whose batch gives the token
        layout (the language pieces); a later call's language must be the episode's."""
        if self.kind != "smolvla" or not isinstance(batch, Mapping):
            return
        from . import lerobot_smolvla as sv

        b = self.batch_index
        if self._deferred is not None:
            d, self._deferred = self._deferred, None
            self.layout = sv.SmolVLALayout(self.policy, batch, b)
            if self._auto_reduce:
                self.reduce = self._auto(self.layout)
                if self.reduce is not None:
                    self._reduce_actions = True
            if d.get("attn_dtype") is None and self.reduce is None:
                d["attn_dtype"] = np.float32
            if self._reduce_actions and self.reduce is not None:
                lay = self.layout
                self.reduce.extra_readouts = [lay.prefix + k for k in range(lay.q) if lay.prefix + k != lay.readout]
            super().begin_episode(d.pop("path"), tokens=self.layout.tokens(), **d)
        elif self.writer is not None and self.layout is not None:
            self.layout.check_batch(batch, b)

    def step_bytes(self, n: int) -> int:
        """What one call's full tensors take in float16 (attention and one gradient per target)
        over `n` tokens."""
        L = len(self.layers)
        heads = int(self._flow.vlm.num_attention_heads)
        return 2 * L * heads * n * n * (1 + len(self.targets))

    def _auto(self, layout: Any) -> Any:
        """reduce="auto": a `Reduce` (the defaults; the other action tokens as extra readouts)
        where a call's full tensors exceed `auto_reduce_bytes`, else None (the full tensors)."""
        if self.step_bytes(layout.n) <= self.auto_reduce_bytes:
            return None
        from .reduce import Reduce

        return Reduce()

    def detach(self) -> None:
        vars(self.policy).pop("select_action", None)
        self._deferred = None
        super().detach()

    def begin_episode(self, path: str, tokens: Any = None, meta: Optional[Mapping[str, Any]] = None,
                      names: Optional[Mapping[str, Sequence[str]]] = None, frames_origin: Any = "upper",
                      kind: Optional[str] = None, attn_dtype: Any = None, **writer: Any):
        """Opens the episode file. ACT: at once (its layout is the config's). SmolVLA: at the
        policy's first call in the episode (the layout needs the batch's language tokens), unless
        `tokens` are given; returns None then."""
        if self._deferred is not None:
            raise RecorderError(f"an episode is open ({self._deferred['path']}); end it first")
        m = _config_meta(self.policy)
        if self._flow is not None:
            f = self._flow
            m["smolvla_flow_step"] = (f"{f.flow} of {f.num_steps} (flow time {1 - f.flow / f.num_steps:.3g}): the "
                                      "action tokens' rows; the prefix tokens' rows from the prefix pass")
        m.update(dict(meta or {}))
        if attn_dtype is None and self.reduce is None and not (self.kind == "smolvla" and tokens is None):
            attn_dtype = np.float32             # (SmolVLA's episode: decided when it opens)
        self._env_step = -1
        self._called = False
        args = dict(meta=m, names=names, frames_origin=frames_origin, kind=kind, attn_dtype=attn_dtype, **writer)
        if self.kind == "smolvla" and tokens is None:
            if self.writer is not None:
                raise RecorderError(f"an episode is open ({self.writer.path}); end it first")
            self._deferred = dict(path=path, **args)
            return None
        return super().begin_episode(path, tokens=tokens, **args)

    def end_episode(self) -> Optional[str]:
        """Closes the episode; SmolVLA's episode with no call of the model (no file opened):
        None, nothing written."""
        if self.writer is None and self._deferred is not None:
            self._deferred = None
            return None
        return super().end_episode()

    def stop_episode(self, exc: Optional[BaseException] = None, reason: Optional[str] = None) -> Optional[str]:
        self._deferred = None
        return super().stop_episode(exc, reason)

    def log(self, observation: Optional[Mapping[str, Any]] = None,
            frames: Optional[Mapping[str, np.ndarray]] = None, t: Optional[int] = None, **series: Any) -> None:
        """The environment side of the step: `observation` is LeRobot's observation dict of the
        step before the policy's preprocessor (what `preprocess_observation` returns: the
        cameras' `observation.images.<cam>` [B, C, H, W] in [0, 1], `observation.state`), or the
        environment's own (`pixels` {cam: [B, H, W, 3] uint8}, `agent_pos`); `action` (the
        executed action, after the postprocessor), `reward`, `success`: arrays over the batch or
        this element's values. A step whose select_action did not call the model keeps nothing."""
        if self.writer is None or not self._called:
            return
        b = self.batch_index
        frames = dict(frames or {})
        if observation is not None:
            # The environment's own keys, as lerobot's preprocess_observation maps them: pixels
            # {cam: ...} -> observation.images.<cam>, pixels (one array) -> observation.image.
            px = observation.get("pixels")
            pixels = dict(px) if isinstance(px, Mapping) else {"image": px} if px is not None else {}
            for key, cam in self.layout.cameras.items():
                if cam in frames:
                    continue
                if key in observation:
                    frames[cam] = _frame(observation[key], b, key)
                elif cam in pixels and (isinstance(px, Mapping) or key == "observation.image"):
                    frames[cam] = _frame(pixels[cam], b, "pixels" if cam == "image" else f"pixels[{cam!r}]")
                else:
                    raise RecorderError(f"log(observation=...): no {key!r} (nor pixels[{cam!r}]) in the observation; "
                                        f"it has {sorted(observation)}")
            if "proprio" not in series:
                for k in (STATE_KEY, "agent_pos"):
                    if k in observation:
                        series["proprio"] = _row(observation[k], b).astype(np.float32)
                        break
        for k in ("action", "reward", "success"):
            v = series.get(k)
            if v is not None and not np.isscalar(v):
                a = _row(v, b)
                series[k] = a.item() if k != "action" and np.ndim(a) == 0 else a
        if self._policy_action is not None:
            series.setdefault("policy_action", self._policy_action)
        super().log(frames=frames, t=self._env_step if t is None else t, **series)
        self._called = False


def recorder(policy: Any, **options: Any) -> LeRobotRecorder:
    """A configured `LeRobotRecorder` for a LeRobot policy (ACTPolicy, SmolVLAPolicy; see the
    module docstring). Options: `extra_targets`, `extra_series`, SmolVLA's `flow` ("last" or a
    flow step), `reduce` ("auto", the default: reduced where a call's float16 tensors exceed
    `auto_reduce_bytes`), `reduce_actions`, and `Recorder`'s own (`batch_index`: which element
    of a batched rollout is recorded, `tokens`, ...)."""
    return LeRobotRecorder(policy, **options)


def record_rollout(env: Any, policy: Any, path: str, preprocessor: Any, postprocessor: Any,
                   env_preprocessor: Any = None, env_postprocessor: Any = None, seeds: Any = None,
                   meta: Optional[Mapping[str, Any]] = None, rec: Optional[LeRobotRecorder] = None,
                   rollout: Any = None, return_observations: bool = False, render_callback: Any = None,
                   **options: Any) -> Dict[str, Any]:
    """One batched rollout of LeRobot's own evaluation loop (`rollout`, by default
    `lerobot.scripts.lerobot_eval.rollout` from the installed lerobot) with the policy recorded
    into `path`, element `batch_index` of the batch. `env` is a gymnasium vector env as
    lerobot-eval makes them; the env pre/postprocessors default to identity pipelines. The
    environment side of each step is taken as rollout steps the env: the frames and the state
    from the observation the env preprocessor returned (what the policy's preprocessor gets:
    LIBERO's images as LeRobot turns them, its flattened state), the executed action, reward and
    success from the env's step. Returns rollout's own dict."""
    from lerobot.processor import PolicyProcessorPipeline

    if rollout is None:
        from lerobot.scripts import lerobot_eval

        rollout = lerobot_eval.rollout
    if env_preprocessor is None:
        env_preprocessor = PolicyProcessorPipeline(steps=[])
    if env_postprocessor is None:
        env_postprocessor = PolicyProcessorPipeline(steps=[])
    rec = rec if rec is not None else recorder(policy, **options)
    b = rec.batch_index
    last: Dict[str, Any] = {}
    real_step, real_reset = env.step, env.reset
    real_env_pre = env_preprocessor

    def env_pre(observation):
        # What rollout hands the policy's preprocessor: the env's observation as LeRobot's
        # preprocess_observation and the env's own processors made it (LIBERO's: the images
        # turned 180 degrees, the state flattened), before the policy normalises it.
        out = real_env_pre(observation)
        last["seen"] = out
        return out

    def reset(*args, **kwargs):
        obs, info = real_reset(*args, **kwargs)
        last["obs"] = obs
        return obs, info

    def step(action):
        seen = last.pop("seen", None)
        obs_before = seen if isinstance(seen, Mapping) else last.get("obs")
        out = real_step(action)
        obs, reward, terminated, truncated, info = out
        success = False
        if isinstance(info, Mapping) and "final_info" in info:
            success = bool(np.asarray(info["final_info"]["is_success"])[b])
        elif isinstance(info, Mapping) and "is_success" in info:
            success = bool(np.asarray(info["is_success"])[b])
        rec.log(observation=obs_before, action=np.asarray(action), reward=float(np.asarray(reward)[b]),
                success=success)
        last["obs"] = obs
        return out

    own = {k: vars(env)[k] for k in ("step", "reset") if k in vars(env)}
    env.step, env.reset = step, reset
    try:
        with rec:
            rec.begin_episode(path, meta=meta)
            try:
                result = rollout(env, policy, env_pre, env_postprocessor, preprocessor, postprocessor,
                                 seeds=seeds, return_observations=return_observations,
                                 render_callback=render_callback)
            except BaseException as e:
                rec.stop_episode(e)
                raise
            rec.end_episode()
    finally:
        for k in ("step", "reset"):
            if k in own:
                setattr(env, k, own[k])
            else:
                vars(env).pop(k, None)
    return result
