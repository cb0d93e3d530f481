"""LeRobot's SmolVLA (`SmolVLAPolicy`, lerobot/policies/smolvla) for `attnscope_recorder.lerobot`:
its attention captured from LeRobot's own code, and laid out as one single-stream step per call
of the model.

How SmolVLA computes an action chunk (`VLAFlowMatching.sample_actions`, one call per chunk):
one prefix pass of the VLM (SmolVLM's text layers, cut to `num_vlm_layers`) over the prefix
tokens (each camera's image tokens, the language tokens, the state token), which fills a key
and value cache per layer, then `num_steps` (10) flow steps of the action expert over the action
tokens alone, each attending to the cached prefix: at a self-attention layer (every
`self_attn_every_n_layers`-th) to the cached prefix keys and its own action tokens (causal among
them), at a cross-attention layer to the cached prefix keys through its own key and value
projections. Every one of these attentions goes through one function,
`SmolVLMWithExpertModel.eager_attention_forward`: each layer's attention runs 1 + num_steps times
a call, so a module hook (the `Recorder`'s `Capture`) cannot tell them apart.

`FlowCapture` replaces that function (and, to know which pass and layer it is in,
`SmolVLMWithExpertModel.forward`, `forward_attn_layer` and `forward_cross_attn_layer`) by
wrappers, on the policy's instance while attached, restored after: the same arithmetic, in the
same order, as lerobot 0.4.4's `eager_attention_forward` (actions with and without the recorder
are equal bit for bit: tests/test_lerobot_smolvla.py), with the softmax's output kept for the
step. Each recorded step is `attn/self` [L, H, N, N] over N = the prefix tokens then the action
tokens:
- rows of the prefix tokens: the prefix pass's attention (prefix keys only: the prefix does not
  see the actions; 0 in the action columns);
- rows of the action tokens: the action expert's attention at one flow step (`flow`, by default
  the last, the step whose velocity gives the chunk returned), over the prefix and action keys
  at a self-attention layer, over the prefix keys at a cross-attention layer (0 in the action
  columns).
The gradients are those of the targets (functions of the chunk the call returns, through all
flow steps) with respect to these very tensors: a prefix row's gradient counts every flow step
that read its layer's cache, an action row's the recorded flow step's use of it. The entries
of a row that does not exist in the model (a prefix query over the action keys, an action
query over the action keys at a cross layer) are 0 in both.

The layout (`SmolVLALayout`) is made at the episode's first call, from the policy's config and
the batch: per camera (in the order `prepare_images` stacks them: the configured cameras in
the batch, then empty ones), SmolVLM's image tokens row by row over their grid (the SigLIP
patch grid after the connector's pixel shuffle: (H / patch / scale, W / patch / scale)), with
the special tokens around them where `add_image_special_tokens`; the language tokens (the
tokenizer's pieces of the recorded batch element, padding included: `steps/token_mask` says
which exist, from the model's own pad masks); the state token; prefix padding where
`prefix_length` asks for it; then `action_0` .. `action_<chunk_size-1>` (`chunk_index`). The
readout is `action_0`, the action `select_action` executes first.
"""

from __future__ import annotations

import inspect
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from .errors import RecorderError
from .targets import Target
from .writer import Tokens

IMAGE_PREFIX = "observation.images."
LANG_TOKENS = "observation.language.tokens"
LANG_MASK = "observation.language.attention_mask"


def _vlm(policy: nn.Module) -> nn.Module:
    v = getattr(getattr(policy, "model", None), "vlm_with_expert", None)
    if v is None or not hasattr(v, "eager_attention_forward"):
        raise RecorderError(f"{type(policy).__name__}.model has no vlm_with_expert with eager_attention_forward: "
                            "not LeRobot's SmolVLA (lerobot 0.4's VLAFlowMatching)")
    return v


def check_supported(policy: nn.Module) -> None:
    """What this capture does not record, refused by name."""
    cfg = policy.config
    v = _vlm(policy)
    if getattr(cfg, "compile_model", False):
        raise RecorderError("SmolVLA with compile_model=True: torch.compile runs its own graph of sample_actions, "
                            "which the recorder's patched attention does not reach; record with compile_model=False")
    if not getattr(cfg, "use_cache", True):
        raise RecorderError("SmolVLA with use_cache=False: each flow step then runs the prefix again (and the "
                            "cross-attention layers assert a cache); recorded: use_cache=True, lerobot's default")
    if getattr(cfg, "rtc_config", None) is not None and getattr(cfg.rtc_config, "enabled", False):
        raise RecorderError("SmolVLA with real-time chunking (rtc_config.enabled): not recorded")
    if v.num_expert_layers != v.num_vlm_layers:
        raise RecorderError(f"SmolVLA with {v.num_expert_layers} expert layers for {v.num_vlm_layers} VLM layers: "
                            "the action tokens skip the layers without an expert layer; recorded: an expert layer "
                            "at every VLM layer (num_expert_layers <= 0, lerobot's default)")


def layer_paths(policy: nn.Module) -> List[str]:
    """The VLM's text layers' attention modules, layer 0 first (the recorded layers' names)."""
    n = _vlm(policy).num_vlm_layers
    return [f"model.vlm_with_expert.vlm.model.text_model.layers.{i}.self_attn" for i in range(n)]


def layer_kinds(policy: nn.Module) -> List[str]:
    """Per layer, what the action expert does there at a flow step: "self" (the cached prefix
    and the action tokens' own keys) or "cross" (the cached prefix through its own projections),
    as `SmolVLMWithExpertModel.forward` decides it."""
    v = _vlm(policy)
    every = v.self_attn_every_n_layers
    return ["cross" if "cross" in v.attention_mode and not (every > 0 and i % every == 0) else "self"
            for i in range(v.num_vlm_layers)]


# ---- the capture ----------------------------------------------------------------------------

class FlowCapture:
    """The `Recorder`'s capture for SmolVLA (see the module docstring): per call, each layer's
    prefix-pass attention and its action-expert attention at the recorded flow step."""

    def __init__(self, policy: nn.Module, layers: Sequence[Any], flow: Any = "last"):
        self.policy = policy
        self.vlm = _vlm(policy)
        self.layers = list(layers)
        self.n_layers = self.vlm.num_vlm_layers
        self.num_steps = int(policy.config.num_steps)
        if flow == "last":
            self.flow = self.num_steps - 1
        elif isinstance(flow, (int, np.integer)) and not isinstance(flow, bool) and 0 <= flow < self.num_steps:
            self.flow = int(flow)
        else:
            raise RecorderError(f"SmolVLA: flow={flow!r}: expected 'last' or a flow step 0..{self.num_steps - 1} "
                                f"(config.num_steps = {self.num_steps})")
        self.kinds = layer_kinds(policy)
        self.edit = None  # replay edits: not offered for SmolVLA (LeRobotRecorder refuses replay=)
        self.open = False
        self._pass: Optional[Tuple[str, int]] = None
        self._layer: Optional[int] = None
        self._own: Dict[Tuple[Any, str], Any] = {}
        self._hooks: List[Any] = []
        self._clear()

    def _clear(self) -> None:
        self.prefix: Dict[int, torch.Tensor] = {}
        self.actions: Dict[int, torch.Tensor] = {}
        self.flows_seen = 0
        self.pad: Optional[torch.Tensor] = None
        self.hidden: Optional[torch.Tensor] = None      # last expert layer's MLP hidden (down_proj input)
        self.head_input: Optional[torch.Tensor] = None  # the action head's input (action_out_proj)
        self.calls = 0

    # ---- a step ---------------------------------------------------------------------------

    def begin(self) -> None:
        self._clear()
        self.open = True

    def end(self) -> None:
        self._clear()
        self.open = False
        self._pass = None
        self._layer = None

    def _recording_flow(self) -> bool:
        return self._pass is not None and self._pass[0] == "flow" and self._pass[1] == self.flow

    def keep(self, p: torch.Tensor) -> torch.Tensor:
        """Keeps the softmax output `p` of the current pass and layer; returns what the
        attention goes on with (a leaf of the same values where `p` has no autograd history)."""
        if not self.open or self._pass is None:
            return p
        if self.edit is not None:
            raise RecorderError("SmolVLA: replay edits are not supported")
        kind, k = self._pass
        if kind == "prefix" or (kind == "flow" and k == self.flow):
            if self._layer is None:
                raise RecorderError("SmolVLA: eager_attention_forward ran outside forward_attn_layer / "
                                    "forward_cross_attn_layer (not lerobot 0.4's SmolVLMWithExpertModel?)")
            store = self.prefix if kind == "prefix" else self.actions
            if self._layer in store:
                raise RecorderError(f"SmolVLA: layer {self._layer}'s attention ran twice in one "
                                    f"{'prefix pass' if kind == 'prefix' else f'flow step {k}'}")
            if not p.requires_grad:
                p = p.detach().requires_grad_(True)
            store[self._layer] = p
        return p

    def missing(self) -> List[str]:
        out = []
        if self.calls == 0:
            return ["SmolVLA's VLM (no prefix pass in the call)"]
        if self.flows_seen <= self.flow:
            return [f"flow step {self.flow} (the call ran {self.flows_seen} flow steps; config.num_steps "
                    f"{self.num_steps})"]
        for i, l in enumerate(self.layers):
            if i not in self.prefix:
                out.append(f"{l.name} (prefix pass)")
            if i not in self.actions:
                out.append(f"{l.name} (the action expert at flow step {self.flow})")
        return out

    def tensors(self) -> List[torch.Tensor]:
        """What the targets are differentiated with respect to: each layer's prefix attention
        [B, H, P, P], then each layer's action attention [B, H, S, P + S] (self) or [B, H, S, P]
        (cross)."""
        return [self.prefix[i] for i in range(self.n_layers)] + [self.actions[i] for i in range(self.n_layers)]

    def assemble(self, parts: Sequence[torch.Tensor], b: int) -> List[torch.Tensor]:
        """Each layer's [H, N, N] of batch element `b` from the parts `tensors` lists (or their
        gradients): the prefix rows over the prefix keys, the action rows over the keys they had,
        0 where a row had no such key."""
        L = self.n_layers
        if len(parts) != 2 * L:
            raise RecorderError(f"SmolVLA: {len(parts)} attention parts for {L} layers")
        out = []
        with torch.no_grad():
            for i in range(L):
                pre, act = parts[i], parts[L + i]
                if pre.dim() != 4 or act.dim() != 4:
                    raise RecorderError(f"SmolVLA layer {i}: attention of shapes {tuple(pre.shape)} and "
                                        f"{tuple(act.shape)}; expected [B, H, q, k]")
                P, S, K = pre.shape[-1], act.shape[-2], act.shape[-1]
                n = P + S
                if pre.shape[-2] != P or K not in (P, n) or (K == n) != (self.kinds[i] == "self"):
                    raise RecorderError(f"SmolVLA layer {i} ({self.kinds[i]}): prefix attention {tuple(pre.shape)}, "
                                        f"action attention {tuple(act.shape)}: not the prefix and action tokens of "
                                        "one call")
                x, y = pre[b], act[b]
                top = torch.cat([x, x.new_zeros(x.shape[0], P, S)], dim=-1)
                low = y if K == n else torch.cat([y, y.new_zeros(y.shape[0], S, S)], dim=-1)
                out.append(torch.cat([top, low], dim=-2))
        return out

    # ---- the patches ----------------------------------------------------------------------

    def _eager(self, attention_mask, batch_size, head_dim, query_states, key_states, value_states):
        """lerobot 0.4.4's `SmolVLMWithExpertModel.eager_attention_forward`, the same operations in
        the same order, with the softmax's output kept (`keep`)."""
        v = self.vlm
        num_att_heads = v.num_attention_heads
        num_key_value_heads = v.num_key_value_heads
        num_key_value_groups = num_att_heads // num_key_value_heads

        sequence_length = key_states.shape[1]

        key_states = key_states[:, :, :, None, :].expand(
            batch_size, sequence_length, num_key_value_heads, num_key_value_groups, head_dim
        )
        key_states = key_states.reshape(
            batch_size, sequence_length, num_key_value_heads * num_key_value_groups, head_dim
        )

        value_states = value_states[:, :, :, None, :].expand(
            batch_size, sequence_length, num_key_value_heads, num_key_value_groups, head_dim
        )
        value_states = value_states.reshape(
            batch_size, sequence_length, num_key_value_heads * num_key_value_groups, head_dim
        )

        query_states = query_states.to(dtype=torch.float32)
        key_states = key_states.to(dtype=torch.float32)

        query_states = query_states.transpose(1, 2)
        key_states = key_states.transpose(1, 2)

        att_weights = torch.matmul(query_states, key_states.transpose(2, 3))
        att_weights *= head_dim**-0.5

        att_weights = att_weights.to(dtype=torch.float32)
        big_neg = torch.finfo(att_weights.dtype).min
        masked_att_weights = torch.where(attention_mask[:, None, :, :], att_weights, big_neg)
        probs = nn.functional.softmax(masked_att_weights, dim=-1)
        probs = self.keep(probs)
        probs = probs.to(dtype=value_states.dtype)

        att_output = torch.matmul(probs, value_states.permute(0, 2, 1, 3))

        att_output = att_output.permute(0, 2, 1, 3)
        att_output = att_output.reshape(batch_size, -1, num_key_value_heads * num_key_value_groups * head_dim)

        return att_output

    def _patch(self, obj: Any, name: str, fn: Any) -> None:
        key = (id(obj), name)
        if name in vars(obj):
            raise RecorderError(f"{type(obj).__name__}.{name} is already replaced on the instance (another recorder?)")
        self._own[key] = (obj, name)
        setattr(obj, name, fn)

    def attach(self) -> None:
        v = self.vlm
        model = self.policy.model
        real_forward = v.forward
        sig = inspect.signature(real_forward)

        def forward(*args, **kwargs):
            if not self.open:
                return real_forward(*args, **kwargs)
            a = sig.bind(*args, **kwargs).arguments
            embeds = a.get("inputs_embeds") or [None, None]
            fill = bool(a.get("fill_kv_cache"))
            if embeds[0] is not None and embeds[1] is None and fill:
                step = ("prefix", self.calls)
                self.calls += 1
            elif embeds[0] is None and embeds[1] is not None:
                step = ("flow", self.flows_seen)
                self.flows_seen += 1
            else:
                raise RecorderError("SmolVLA: the VLM ran prefix and action tokens in one pass (the training "
                                    "forward); recorded: sample_actions (select_action, predict_action_chunk)")
            if step[0] == "prefix" and self.calls > 1:
                raise RecorderError("SmolVLA: two prefix passes in one call of sample_actions")
            self._pass = step
            try:
                return real_forward(*args, **kwargs)
            finally:
                self._pass = None

        def layer_wrap(real):
            def run(model_layers, inputs_embeds, layer_idx, *args, **kwargs):
                self._layer = int(layer_idx)
                try:
                    return real(model_layers, inputs_embeds, layer_idx, *args, **kwargs)
                finally:
                    self._layer = None
            return run

        def embed_prefix_wrap(real):
            def run(*args, **kwargs):
                out = real(*args, **kwargs)
                if self.open:
                    self.pad = out[1]
                return out
            return run

        try:
            self._patch(v, "forward", forward)
            self._patch(v, "forward_attn_layer", layer_wrap(v.forward_attn_layer))
            self._patch(v, "forward_cross_attn_layer", layer_wrap(v.forward_cross_attn_layer))
            self._patch(v, "get_attention_interface", lambda: self._eager)
            self._patch(model, "embed_prefix", embed_prefix_wrap(model.embed_prefix))
        except BaseException:
            self.detach()
            raise

        def hidden_hook(module, args):
            if self.open and self._recording_flow():
                self.hidden = args[0]

        down = v.lm_expert.layers[-1].mlp.down_proj
        # The action head runs in denoise_step after the VLM's pass has returned: its flow step
        # is the last one the VLM ran.
        self._hooks = [down.register_forward_pre_hook(hidden_hook),
                       model.action_out_proj.register_forward_pre_hook(self._head_hook)]

    def _head_hook(self, module, args) -> None:
        if self.open and self.flows_seen - 1 == self.flow:
            self.head_input = args[0]

    def detach(self) -> None:
        for obj, name in self._own.values():
            vars(obj).pop(name, None)
        self._own = {}
        for h in self._hooks:
            h.remove()
        self._hooks = []


# ---- the layout -----------------------------------------------------------------------------

def camera_name(key: str) -> str:
    return key[len(IMAGE_PREFIX):] if key.startswith(IMAGE_PREFIX) else key.rsplit(".", 1)[-1]


def _piece(tok: Any, i: int) -> str:
    try:
        s = tok.decode([int(i)])
    except Exception:  # noqa: BLE001 - a label only
        s = ""
    return s if s != "" else str(tok.convert_ids_to_tokens(int(i)))


class SmolVLALayout:
    """The episode's N tokens (see the module docstring), made from the config and the first
    call's batch; `check` refuses a later call whose tokens are not these."""

    def __init__(self, policy: nn.Module, batch: Mapping[str, Any], b: int):
        cfg = policy.config
        v = _vlm(policy)
        tok = v.processor.tokenizer
        vis = v.config.vision_config
        patch = int(vis.patch_size)
        scale = int(getattr(v.config, "scale_factor", 1) or 1)
        present = [k for k in cfg.image_features if k in batch]
        missing = [k for k in cfg.image_features if k not in batch]
        if not present:
            raise RecorderError(f"SmolVLA: no camera of config.image_features ({list(cfg.image_features)}) in the batch "
                                f"(keys {sorted(batch)})")
        empties = missing[: int(cfg.empty_cameras)]
        rows: List[Tuple[str, str, str, Tuple[int, int], int]] = []  # label, modality, camera, patch, chunk
        self.cameras: Dict[str, str] = {}
        grids: List[Tuple[int, int]] = []
        special = bool(cfg.add_image_special_tokens)
        fake = _piece(tok, tok.fake_image_token_id) if special else ""
        glob = _piece(tok, tok.global_image_token_id) if special else ""
        for key in present + empties:
            img = batch[key] if key in batch else batch[present[-1]]
            if cfg.resize_imgs_with_padding is not None:
                width, height = (int(x) for x in cfg.resize_imgs_with_padding)
            else:
                height, width = int(img.shape[-2]), int(img.shape[-1])
            g = (height // patch // scale, width // patch // scale)
            cam = camera_name(key)
            empty = key not in batch
            if not empty:
                self.cameras[key] = cam
                grids.append(g)
            if special:
                rows += [(fake, "other", "", (-1, -1), -1), (glob, "other", "", (-1, -1), -1)]
            for r in range(g[0]):
                for c in range(g[1]):
                    rows.append((cam, "image", "" if empty else cam, (-1, -1) if empty else (r, c), -1))
            if special:
                rows.append((fake, "other", "", (-1, -1), -1))
        # patch_grid where every camera has the same grid (as ACT's layout)
        self.grid: Optional[Tuple[int, int]] = grids[0] if grids and all(x == grids[0] for x in grids) else None
        ids = batch.get(LANG_TOKENS)
        if ids is None or batch.get(LANG_MASK) is None:
            raise RecorderError(f"SmolVLA: the batch has no {LANG_TOKENS} / {LANG_MASK} (the policy's preprocessor "
                                "tokenises the task: pass the batch it made)")
        ids = ids[b] if ids.dim() == 2 else ids
        self.lang_ids = [int(i) for i in ids.tolist()]
        self.lang_start = len(rows)
        rows += [(_piece(tok, i), "lang", "", (-1, -1), -1) for i in self.lang_ids]
        rows.append(("state", "proprio", "", (-1, -1), -1))
        self.prefix_real = len(rows)
        pl = int(cfg.prefix_length)
        if self.prefix_real < pl:
            rows += [("prefix_pad", "other", "", (-1, -1), -1)] * (pl - self.prefix_real)
        self.prefix = len(rows)
        self.q = int(cfg.chunk_size)
        rows += [(f"action_{k}", "action", "", (-1, -1), k) for k in range(self.q)]
        self.rows = rows
        self.n = len(rows)
        self.readout = self.prefix
        self.empty_cameras = [camera_name(k) for k in empties]

    def tokens(self) -> Tokens:
        has_patch = any(r[3] != (-1, -1) for r in self.rows)
        return Tokens(label=[r[0] for r in self.rows], modality=[r[1] for r in self.rows],
                      camera=[r[2] for r in self.rows], readout=self.readout, mask="none",
                      patch=[r[3] for r in self.rows] if has_patch else None,
                      patch_grid=list(self.grid) if self.grid and has_patch else None,
                      chunk_index=[r[4] for r in self.rows])

    def check_batch(self, batch: Mapping[str, Any], b: int) -> None:
        ids = batch.get(LANG_TOKENS)
        if ids is None:
            raise RecorderError(f"SmolVLA: the batch has no {LANG_TOKENS}")
        ids = ids[b] if ids.dim() == 2 else ids
        got = [int(i) for i in ids.tolist()]
        if got != self.lang_ids:
            raise RecorderError(f"SmolVLA: this call's language tokens ({len(got)}: {got[:12]}...) are not the "
                                f"episode's ({len(self.lang_ids)}: {self.lang_ids[:12]}...): one episode file holds "
                                "one instruction; begin another episode for another task")

    def check_call(self, n: int, q: int) -> None:
        if (n, q) != (self.n, self.q):
            raise RecorderError(f"SmolVLA saw {n} tokens ({n - q} prefix, {q} action); the episode's layout has "
                                f"{self.n} ({self.prefix} prefix, {self.q} action): the images are not the shape "
                                "the config's resize_imgs_with_padding (or the first call) gave")


# ---- targets and series ---------------------------------------------------------------------

def targets(policy: nn.Module, cap: FlowCapture, b: int) -> Dict[str, Any]:
    a_dim = int(policy.config.action_feature.shape[0])
    action = Target(
        "action",
        lambda out: 0.5 * out[b, 0, :a_dim].pow(2).sum(),
        "0.5*||a_0||^2 of the first action of the chunk SmolVLA returns at this call (after every flow step), "
        "in the policy's normalised action space (before the postprocessor)",
    )

    def hidden(out):
        if cap.hidden is None:
            raise RecorderError("SmolVLA: the last expert layer's MLP did not run at the recorded flow step")
        return 0.5 * cap.hidden[b, 0].pow(2).sum()

    n = len(cap.vlm.lm_expert.layers)
    features = Target(
        "action_features",
        hidden,
        f"0.5*||h||^2, h = the action expert's last layer's MLP hidden (lm_expert.layers.{n - 1}.mlp.down_proj "
        f"input) at action_0 at the recorded flow step ({cap.flow} of {cap.num_steps})",
    )

    def head(out):
        if cap.head_input is None:
            raise RecorderError("SmolVLA: the action head did not run at the recorded flow step")
        return cap.head_input[b, -int(policy.config.chunk_size)]

    series = {"action_chunk": lambda out: out[b, :, :a_dim], "action_features": head}
    return {"targets": [action, features], "series": series}


def config_meta(policy: nn.Module) -> Dict[str, Any]:
    cfg = policy.config
    v = _vlm(policy)
    out: Dict[str, Any] = {}
    for k in ("vlm_model_name", "load_vlm_weights", "num_vlm_layers", "num_expert_layers", "attention_mode",
              "self_attn_every_n_layers", "expert_width_multiplier", "num_steps", "tokenizer_max_length",
              "pad_language_to", "max_state_dim", "max_action_dim", "add_image_special_tokens", "prefix_length",
              "empty_cameras", "train_expert_only", "freeze_vision_encoder"):
        val = getattr(cfg, k, None)
        if isinstance(val, (bool, int, float, str)):
            out[f"lerobot_{k}"] = val
    if cfg.resize_imgs_with_padding is not None:
        out["lerobot_resize_imgs_with_padding"] = "x".join(str(int(x)) for x in cfg.resize_imgs_with_padding)
    t, vis = v.config.text_config, v.config.vision_config
    out["smolvlm_text"] = (f"{getattr(t, 'model_type', '?')}: hidden {t.hidden_size}, {v.num_vlm_layers} layers used, "
                           f"{t.num_attention_heads} heads, {t.num_key_value_heads} kv heads, head_dim {t.head_dim}")
    out["smolvlm_vision"] = (f"hidden {vis.hidden_size}, {vis.num_hidden_layers} layers, {vis.num_attention_heads} "
                             f"heads, image {vis.image_size}, patch {vis.patch_size}, "
                             f"scale_factor {getattr(v.config, 'scale_factor', '?')}")
    out["smolvla_expert"] = f"hidden {v.expert_hidden_size}, {len(v.lm_expert.layers)} layers"
    out["smolvla_layer_kinds"] = ",".join(layer_kinds(policy))
    return out
