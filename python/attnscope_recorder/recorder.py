"""Record attention and its gradients from any `torch.nn.Module` policy.

    rec = Recorder(policy,
                   layers="trunk.blocks.*.attn",            # paths, globs, or a predicate
                   targets={"action": (lambda out: 0.5 * out["action"][0, 0].pow(2).sum(),
                                       "0.5*||a_t||^2")})
    with rec:                                               # attach the hooks
        rec.begin_episode("ep.h5", tokens=["lang", ..., "action"], meta={...})
        for t in range(T):
            with torch.no_grad():                           # the evaluation loop as it was
                out = policy(obs)                           # one recorded step
            ...
            rec.log(action=a, proprio=p, frames={"agentview": img}, reward=r, success=s)
        rec.end_episode()

Each call of the entry module (the policy, by default) is one step. The call runs with
gradients enabled whatever the caller's grad mode (the values computed are the same); when it
returns, each target is evaluated on its output and `torch.autograd.grad` of it with respect to
every captured attention tensor is taken from that one forward pass (`retain_graph`), and the
output goes back to the caller detached if the caller had gradients disabled.

The parts: `capture` (which modules, the hooks, the MHA forward), `targets` (targets, series,
taps' use), `recording` (the `StepRecord` of a step), `writer` (FORMAT.md). This module puts
them together around the entry call.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import os
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from ._version import __version__
from .capture.hooks import Capture, Layer, Taps, TapSpec, resolve
from .capture.inner import CallTap, InnerTaps
from .capture.select import LayerSpec, as_module, find_module, select_modules
from .errors import RecorderError
from .recording import StepRecord, detach, place, to_numpy, token_mask as positions_mask
from .reduce import Reduce, Worker, as_reduce, layout as reduced_layout, present_of, reduce_step, tensors_to_numpy
from .reductions import Reductions
from .spatial import DESCRIPTIONS as SPATIAL_DESCRIPTIONS, SpatialPlan, degenerate_words, film_share
from .spatial import note as spatial_note
from .targets import Target, as_targets, call as call_fn, series_values
from .writer import EpisodeWriter

__all__ = ["Recorder", "RecorderError", "Reduce", "Target", "select_modules"]

ATTN_KINDS = ("self", "encoder", "decoder", "cross")


class Recorder:
    """Records post-softmax attention and d target / d attention for every call of `entry`.

    Parameters
    ----------
    model: the policy, an `nn.Module` (a plain object holding modules is refused with their names).
    layers: which attention layers, layer 0 first: a module path, a glob ("blocks.*.attn"), a
        list of them, or a predicate(name, module). A dict {"self": spec} or {"encoder": spec,
        "decoder": spec, "cross": spec} names the attention kind of FORMAT.md (default "self").
    targets: {name: fn} or {name: (fn, description)} or a list of `Target`; fn(output) -> scalar,
        or fn(output, taps).
    series: {name: fn(output) -> array} (or fn(output, taps)) stored per step under
        /steps/<name> (e.g. "action_chunk", "action_features").
    taps: {name: "module.path"} (its output) or {name: ("module.path", "input" | "output")}:
        inner tensors handed to two-parameter target and series functions.
    entry: the module (or its path) whose call is one step; the model by default.
    entry_method: the entry's method whose call is one step ("forward" by default; LeRobot's
        SmolVLA samples its actions by `model.sample_actions`, not its training `forward`).
    capture: "auto", "input", "output" or "mha" (see `capture.hooks`).
    heads: the head count, for modules whose probabilities are [B*H, N, N].
    batch_index: the batch element recorded (a rollout has batch 1).
    tokens: the token layout `begin_episode` uses when it is given none.
    token_positions: for a model whose token count varies per step (history that fills up):
        fn(n) -> the n positions of this step's tokens among the episode's N tokens. The step's
        attention and gradients are written at those rows and columns, zeros elsewhere, with
        `steps/token_mask` (FORMAT.md).
    replay: True (the entry's call) or an inner module (its path, or the module) whose output
        is what the entry returns: its call arguments are stored per step under `steps/inputs/`
        (tensors as float32, plain values beside them), so the step can be run again without the
        environment (`replay.py`, `faithfulness.py`). BAKU and the bundled policy name their
        trunk (the token features after the encoders): a replay costs one trunk forward.
    action: fn(output) (or fn(output, taps)) -> the step's action vector, in the network's space:
        stored with the replay inputs (`steps/inputs/_action`), which a replay must reproduce, and
        what the faithfulness measures' action deviation is taken of.
    spatial: {camera: module spec}: per camera, the feature map of a module and its gradient for
        each target -> `steps/spatial/<method>/<target>/<camera>` (see `spatial.py`).
    spatial_pixels: also `input_x_grad` on the pixels (each spec's `pixels=` module).
    film: the FiLM'd module and its conditioning argument (and the trunk's token input):
        gradient x input of each -> `steps/film/<target>/` (see `spatial.py`).
    token_mask: fn(output) (or fn(output, taps)) -> [N] bool or 0/1: which of the N tokens the
        step has, for a model whose padding sits among its tokens (π0's empty cameras and padded
        prompt: 0 there). Written as `steps/token_mask`; every map leaves such tokens out
        (FORMAT.md). Not with `token_positions`.
    reduce: `Reduce(...)` (or True, or a dict of its arguments): each step is reduced by
        attnscope's core to every readout row the inspector offers (FORMAT.md `steps/reduced`,
        `reduce.py`), on a worker thread, and the full tensors are stored only for the steps
        `Reduce.keep` names. Single-stream (self) attention, HDF5 files. `last` then holds the
        step's tensors rounded to `Reduce.dtype` as NumPy arrays, and no torch tensor.
    reductions: per layer and token, what AttCAT and norm-based attention need
        (`reductions.py`): each block input's gradient x input per target and the value-vector
        norms -> `steps/layer_tokens/` (FORMAT.md). True, or "gxi" / "value_norm" for one.
    """

    def __init__(
        self,
        model: nn.Module,
        layers: Union[LayerSpec, Mapping[str, LayerSpec]],
        targets: Any,
        series: Optional[Mapping[str, Callable[..., Any]]] = None,
        entry: Union[None, str, nn.Module] = None,
        capture: str = "auto",
        heads: Optional[int] = None,
        batch_index: int = 0,
        taps: Optional[Mapping[str, TapSpec]] = None,
        tokens: Any = None,
        token_positions: Optional[Callable[[int], Sequence[int]]] = None,
        replay: Union[bool, str, nn.Module] = False,
        action: Optional[Callable[..., Any]] = None,
        spatial: Optional[Mapping[str, Any]] = None,
        spatial_pixels: bool = False,
        film: Any = None,
        token_mask: Optional[Callable[..., Any]] = None,
        reduce: Union[None, bool, Reduce, Mapping[str, Any]] = None,
        reductions: Union[bool, str] = False,
        entry_method: str = "forward",
    ):
        self.model = as_module(model)
        self.targets: List[Target] = as_targets(targets)
        self.series_fns = dict(series or {})
        if entry is None:
            entry = self.model
        elif isinstance(entry, str):
            entry = find_module(self.model, entry, "entry")
        self.entry = entry
        if not isinstance(entry_method, str) or not callable(getattr(entry, entry_method, None)):
            raise RecorderError(f"entry_method {entry_method!r}: {type(entry).__name__} has no such method")
        self.entry_method = entry_method
        self.heads = heads
        self.batch_index = batch_index
        self.tokens = tokens
        self.token_positions = token_positions
        spec = layers if isinstance(layers, Mapping) else {"self": layers}
        found: List[Layer] = []
        for kind, s in spec.items():
            if kind not in ATTN_KINDS:
                raise RecorderError(f"attention kind {kind!r} is not one of {', '.join(ATTN_KINDS)}")
            mods = select_modules(self.model, s)
            if not mods:
                raise RecorderError(f"the layer spec for {kind!r} selects no module")
            found += [resolve(kind, i, n, m, capture) for i, (n, m) in enumerate(mods)]
        if token_positions is not None and set(spec) != {"self"}:
            raise RecorderError("token_positions= is for single-stream (self) attention only")
        if token_mask is not None and set(spec) != {"self"}:
            raise RecorderError("token_mask= is for single-stream (self) attention only")
        if token_mask is not None and token_positions is not None:
            raise RecorderError("token_mask= and token_positions= both given: a step's tokens are said by one of them")
        if token_mask is not None and not callable(token_mask):
            raise RecorderError(f"token_mask: {type(token_mask).__name__} is not callable")
        self.token_mask_fn = token_mask
        self.reduce: Optional[Reduce] = as_reduce(reduce)
        if self.reduce is not None and set(spec) != {"self"}:
            raise RecorderError(f"reduce= is for single-stream (self) attention; this recorder has {sorted(spec)}")
        self.capture = Capture(found)
        self.layers = found
        self.kinds = list(dict.fromkeys(l.kind for l in found))
        self.taps = Taps(self.model, taps)
        self.action_fn = action
        if action is not None and not callable(action):
            raise RecorderError(f"action: {type(action).__name__} is not callable")
        self.plan = SpatialPlan(self.model, spatial, spatial_pixels, film)
        if reductions not in (False, None, True, "gxi", "value_norm"):
            raise RecorderError(f"reductions must be True, 'gxi' or 'value_norm', not {reductions!r}")
        self.reductions = Reductions(self.model, found, value_norm=reductions in (True, "value_norm"),
                                     gxi=reductions in (True, "gxi")) if reductions else None
        self.inner = InnerTaps(self.plan.wants, self.plan.quiet)
        self.replay_module: Optional[nn.Module] = None
        self.replay_path: Optional[str] = None
        self.replay_tap: Optional[CallTap] = None
        if replay is not False and replay is not None:
            if replay is True:
                mod = self.entry
            elif isinstance(replay, str):
                mod = find_module(self.model, replay, "replay")
            elif isinstance(replay, nn.Module):
                mod = replay
            else:
                raise RecorderError(f"replay must be True, a module path or a module, not {type(replay).__name__}")
            self.replay_module = mod
            self.replay_path = _path_of(self.model, mod)
            if self.replay_path is None:
                raise RecorderError(f"replay: the {type(mod).__name__} given is not a module of {type(self.model).__name__}")
            if mod is not self.entry:
                self.replay_tap = CallTap(mod, self.replay_path)
        self._replay_sig: Optional[inspect.Signature] = None
        self._replay_consts: Dict[str, Any] = {}
        self._replay_layout: Optional[Dict[str, Any]] = None
        self._outer = False
        self._outer_grad = False
        self.attached = False
        self.writer: Optional[EpisodeWriter] = None
        self.last: Optional[StepRecord] = None
        self.steps_recorded = 0
        self._depth = 0
        self._pending: Optional[StepRecord] = None
        self._orig_entry_forward = None
        self._worker: Optional[Worker] = None
        self._submitted = 0  # steps handed to the writer (or its worker) in this episode
        self._layout: Optional[Dict[str, Any]] = None

    # ---- attach / detach ------------------------------------------------------------------

    def attach(self) -> "Recorder":
        if self.attached:
            return self
        self.capture.attach()
        self.taps.attach()
        if self.reductions:
            self.reductions.attach()
        try:
            self.inner.attach()
            if self.replay_tap is not None:
                self.replay_tap.attach()
        except BaseException:
            self.inner.detach()
            self.taps.detach()
            self.capture.detach()
            if self.reductions:
                self.reductions.detach()
            raise
        self._wrap_entry()
        self.attached = True
        return self

    def detach(self) -> None:
        if not self.attached:
            return
        self.capture.detach()
        self.taps.detach()
        if self.reductions:
            self.reductions.detach()
        self.inner.detach()
        if self.replay_tap is not None:
            self.replay_tap.detach()
        self.entry.__dict__.pop(self.entry_method, None)
        if self._orig_entry_forward is not None:
            setattr(self.entry, self.entry_method, self._orig_entry_forward)
        self.attached = False

    def __enter__(self) -> "Recorder":
        return self.attach()

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self.writer is not None:
                if exc_type is None:
                    self.end_episode()
                else:
                    self.stop_episode(exc)
        finally:
            self.detach()

    def _wrap_entry(self) -> None:
        e = self.entry
        self._orig_entry_forward = e.__dict__.get(self.entry_method)
        inner = getattr(e, self.entry_method)
        if self.replay_module is e:
            self._replay_sig = _signature(inner)
        elif self.replay_tap is not None:
            self._replay_sig = _signature(self.replay_tap.inner)

        def forward(*args, **kwargs):
            if self._depth > 0:
                return inner(*args, **kwargs)
            if torch.is_inference_mode_enabled():
                raise RecorderError(
                    "the policy runs under torch.inference_mode(): its tensors cannot take part in "
                    "autograd; use torch.no_grad() in the evaluation loop while recording"
                )
            outer = self._outer
            grad_was = self._outer_grad if outer else torch.is_grad_enabled()
            if not outer:
                self._flush()
                self.inner.begin()
            self.capture.begin()
            self.taps.begin()
            if self.reductions:
                self.reductions.begin()
            if self.replay_tap is not None:
                self.replay_tap.begin()
            self._depth += 1
            # torch >= 2.2: keep TransformerEncoderLayer & co. off their native fast path, which
            # skips the self_attn module (the gradient check keeps them off it otherwise).
            mha_backend = getattr(getattr(torch, "backends", None), "mha", None)
            fast = None
            if mha_backend is not None and hasattr(mha_backend, "set_fastpath_enabled"):
                fast = mha_backend.get_fastpath_enabled()
                mha_backend.set_fastpath_enabled(False)
            try:
                with torch.enable_grad():
                    out = inner(*args, **kwargs)
                    self.taps.end()
                    if self.reductions:
                        self.reductions.end()
                    if self.replay_tap is not None:
                        self.replay_tap.end()
                    self._finish(out, keep_graph=grad_was, call=(args, kwargs))
            finally:
                self._depth -= 1
                self.capture.end()
                self.taps.end()
                self.taps.values = {}
                if self.reductions:
                    self.reductions.end()
                    self.reductions.block_in, self.reductions.values = {}, {}
                if self.replay_tap is not None:
                    self.replay_tap.end()
                    self.replay_tap.calls = []
                if not outer:
                    self.inner.end()
                    self.inner.clear()
                if fast is not None:
                    mha_backend.set_fastpath_enabled(fast)
            return out if grad_was else detach(out)

        setattr(e, self.entry_method, forward)

    @contextlib.contextmanager
    def outer_step(self):
        """Opens the step before the entry is called, with gradients enabled, for a policy whose
        encoders run outside the recorded entry (BAKU's act() encodes the images, then calls the
        actor): the spatial maps' and FiLM's modules are then part of the step. The entry's call
        inside closes the step as usual; its output goes back detached when the caller had
        gradients off (as without this)."""
        if self._outer or self._depth > 0:
            yield
            return
        self._flush()
        self._outer = True
        self._outer_grad = torch.is_grad_enabled()
        self.inner.begin()
        try:
            with torch.enable_grad():
                yield
        finally:
            self._outer = False
            self.inner.end()
            self.inner.clear()

    # ---- one step -------------------------------------------------------------------------

    def _shape(self, l: Layer, p: torch.Tensor) -> torch.Tensor:
        if p.dim() == 4:
            return p[self.batch_index]
        if p.dim() == 3:
            if self.heads is None:
                raise RecorderError(
                    f"{l.name}: attention of shape {tuple(p.shape)} is [B*H, N, N]; pass heads= to the Recorder"
                )
            b = p.shape[0] // self.heads
            return p.view(b, self.heads, *p.shape[1:])[self.batch_index]
        raise RecorderError(f"{l.name}: attention of shape {tuple(p.shape)}, expected [B, H, N, N]")

    def _assemble(self, parts: Sequence[torch.Tensor]) -> List[torch.Tensor]:
        """Each layer's attention (or gradient) of the recorded batch element, [H, N, N], from the
        tensors the capture differentiates: one per layer, or, for a capture whose layers run
        several times a step (LeRobot's SmolVLA: the prefix pass and the flow steps), what its
        `assemble` makes of its parts."""
        assemble = getattr(self.capture, "assemble", None)
        if assemble is not None:
            return assemble(parts, self.batch_index)
        return [self._shape(l, p) for l, p in zip(self.layers, parts)]

    def _positions(self, n: int) -> Optional[List[int]]:
        if self.token_positions is None:
            return None
        pos = [int(i) for i in self.token_positions(n)]
        if len(pos) != n or len(set(pos)) != n or min(pos) < 0:
            raise RecorderError(f"token_positions({n}) gave {pos}: expected {n} distinct positions >= 0")
        return pos

    def _mask(self, out: Any, taps: Mapping[str, torch.Tensor], n: int) -> np.ndarray:
        """The step's token mask (`token_mask=`): uint8 [n], 0 at padding."""
        with torch.no_grad():
            m = np.asarray(to_numpy(call_fn(self.token_mask_fn, out, taps)))
        if m.shape != (n,) or m.dtype.kind not in "biuf":
            raise RecorderError(f"token_mask gave {m.dtype} of shape {m.shape}; expected [{n}] bool or 0/1 for the "
                                f"step's {n} tokens")
        m = (m != 0).astype(np.uint8)
        if self.writer is not None and not m[self.writer.tokens.readout]:
            raise RecorderError(f"token_mask: the readout token {self.writer.tokens.readout} is padding at this step")
        return m

    def _finish(self, out: Any, keep_graph: bool, call: Tuple[tuple, dict] = ((), {})) -> None:
        missing = self.capture.missing()
        if missing:
            raise RecorderError(
                "no attention was captured from " + ", ".join(missing) + " during the step. Is the "
                "module on the path (a fused fast path such as scaled_dot_product_attention or "
                "TransformerEncoderLayer's native kernel skips submodules)?"
            )
        caps = self.capture.tensors()
        taps = self.taps.read() if self.taps else {}
        attn = self._assemble(caps)
        replay = self._replay_step(out, call, taps) if self.replay_module is not None else None
        grads: Dict[str, List[torch.Tensor]] = {}
        values: Dict[str, float] = {}
        inner_t = self.inner.tensors() if self.plan else []
        red_t = self.reductions.tensors() if self.reductions else []
        need = list(caps) + inner_t + red_t
        layer_tokens: Dict[str, np.ndarray] = {}
        if self.reductions and self.reductions.value_norm:
            layer_tokens["value_norm"] = self.reductions.value_norms(
                [attn[i] for i, l in enumerate(self.layers) if l.kind == "self"], self.batch_index)
        spatial: Dict[str, Dict[str, Dict[str, np.ndarray]]] = {}
        film: Dict[str, Dict[str, Any]] = {}
        for j, t in enumerate(self.targets):
            y = t.value(out, taps)
            values[t.name] = float(y.detach())
            last = j == len(self.targets) - 1
            g = torch.autograd.grad(y, need, retain_graph=keep_graph or not last, allow_unused=True)
            grads[t.name] = self._assemble([torch.zeros_like(p) if gi is None else gi
                                            for p, gi in zip(caps, g[: len(caps)])])
            if red_t:
                layer_tokens[f"gxi/{t.name}"] = self.reductions.gxi_of(
                    list(g[len(caps) + len(inner_t):]), self.batch_index)
            if self.plan:
                gx = {id(x): gi for x, gi in zip(inner_t, g[len(caps):len(caps) + len(inner_t)])}
                maps, f = self.plan.compute(self.inner.kept, gx, self.batch_index)
                spatial_note(self.plan.checks, t.name, maps, self.plan.zero_weights)
                for m, cams in maps.items():
                    spatial.setdefault(m, {})[t.name] = cams
                if f is not None:
                    film[t.name] = f
        rec_attn: Dict[str, np.ndarray] = {}
        rec_grad: Dict[str, Dict[str, np.ndarray]] = {t.name: {} for t in self.targets}
        fused = None
        n_tok = int(attn[0].shape[-1]) if attn else 0
        mask = self._mask(out, taps, n_tok) if self.token_mask_fn is not None else None
        if self.reduce is not None and self.reduce.fuse == "device":
            # The heads fused where the tensors are (fuse.py); the full tensors come to the host
            # only for a step that keeps them.
            from .fuse import fuse_step

            dt = self.reduce.dtype
            if self.token_positions is not None:
                raise RecorderError("Reduce(fuse='device') with token_positions=: not supported (use fuse='core')")
            ro = self.writer.tokens.readout if self.writer is not None else n_tok - 1
            fused = fuse_step(attn, {t.name: grads[t.name] for t in self.targets}, ro, dt, mask,
                              extra_readouts=self.reduce.extra_readouts)
            # (The previous step was handed on when this one began: this step's index is the count.)
            if self.writer is not None and self.reduce.keeps(self._submitted):
                rec_attn["self"] = tensors_to_numpy(attn, dt)
                for t in self.targets:
                    rec_grad[t.name]["self"] = tensors_to_numpy(grads[t.name], dt)
            caps, grads = [], {}
        elif self.reduce is not None:
            # Rounded to the stored type at once, layer by layer (no float32 stack of a π0 step);
            # the torch tensors are let go of (the step holds its NumPy copies only).
            dt = self.reduce.dtype
            rec_attn["self"] = tensors_to_numpy(attn, dt)
            for t in self.targets:
                rec_grad[t.name]["self"] = tensors_to_numpy(grads[t.name], dt)
            caps, grads = [], {}
        else:
            # Where an episode is open, in the file's type at once (one pass per layer).
            dt = self.writer.attn_dtype.name if self.writer is not None else None
            for kind in self.kinds:
                idx = [i for i, l in enumerate(self.layers) if l.kind == kind]
                try:
                    if dt in ("float16", "float64"):
                        rec_attn[kind] = tensors_to_numpy([attn[i] for i in idx], dt)
                        for t in self.targets:
                            rec_grad[t.name][kind] = tensors_to_numpy([grads[t.name][i] for i in idx], dt)
                        continue
                    rec_attn[kind] = np.stack([to_numpy(attn[i]) for i in idx])
                    for t in self.targets:
                        rec_grad[t.name][kind] = np.stack([to_numpy(grads[t.name][i]) for i in idx])
                except ValueError as e:
                    shapes = [tuple(attn[i].shape) for i in idx]
                    raise RecorderError(f"{kind} layers have different attention shapes {shapes}") from e
        del attn
        series = {k: to_numpy(v) for k, v in series_values(self.series_fns, out, taps).items()}
        positions = self._positions(n_tok) if "self" in self.kinds else None
        self.last = StepRecord(attn=rec_attn, grad=rec_grad, targets=values, series=series,
                               positions=positions, tensors=caps, grads=grads, spatial=spatial, film=film,
                               inputs=replay[0] if replay else {}, replay_action=replay[1] if replay else None,
                               mask=mask, fused=fused, layer_tokens=layer_tokens)
        self.steps_recorded += 1
        if self.writer is not None:
            self._pending = self.last

    def _replay_step(self, out: Any, call: Tuple[tuple, dict], taps: Mapping[str, torch.Tensor]):
        """The replayed module's arguments of this step, by name, and the action."""
        if self.replay_tap is not None:
            calls = self.replay_tap.calls
            if len(calls) != 1:
                raise RecorderError(f"replay={self.replay_path!r}: the module ran {len(calls)} times in the step; "
                                    "a replay runs one call of it")
            args, kwargs, rout = calls[0]
            if rout is not out:
                raise RecorderError(
                    f"replay={self.replay_path!r}: what the module returned is not what the policy returned, so the "
                    "targets could not be evaluated on a replay of it; name a module whose output the entry returns "
                    "(or replay=True for the entry itself)")
        else:
            args, kwargs = call
        sig = self._replay_sig
        if sig is None:
            raise RecorderError(f"replay: {self.replay_path or 'the entry'}'s forward has no signature")
        try:
            bound = sig.bind(*args, **kwargs)
        except TypeError as e:
            raise RecorderError(f"replay: {e}") from e
        for name, p in sig.parameters.items():
            if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) and name in bound.arguments:
                raise RecorderError(f"replay: {self.replay_path or 'the entry'}'s forward takes *{name}; replay stores "
                                    "named tensor and plain arguments only")
        n_pos = len(bound.args)
        names = list(bound.arguments)
        layout = {"args": names[:n_pos], "kwargs": names[n_pos:]}
        inputs: Dict[str, Any] = {}
        tensors, scalars, consts = [], {}, {}
        for name, v in bound.arguments.items():
            if name.startswith("_"):
                raise RecorderError(f"replay: argument {name!r}: names starting with '_' are reserved in steps/inputs")
            if isinstance(v, torch.Tensor):
                a = np.array(v.detach().cpu().numpy(), copy=True)
                if a.dtype.kind == "f":
                    a = a.astype(np.float32)
                inputs[name] = a
                tensors.append(name)
            elif isinstance(v, (bool, int, float, np.integer, np.floating, np.bool_)):
                kind = "bool" if isinstance(v, (bool, np.bool_)) else "int" if isinstance(v, (int, np.integer)) else "float"
                inputs[name] = v.item() if isinstance(v, np.generic) else v
                scalars[name] = kind
            elif v is None or isinstance(v, str):
                consts[name] = v
            else:
                raise RecorderError(f"replay: argument {name!r} is a {type(v).__name__}; replay stores tensors, "
                                    "numbers, strings and None")
        for name, v in consts.items():
            if name in self._replay_consts and self._replay_consts[name] != v:
                raise RecorderError(f"replay: argument {name!r} changed from {self._replay_consts[name]!r} to {v!r} "
                                    "within the episode; a string or None argument must stay the same")
            self._replay_consts[name] = v
        layout.update(tensors=tensors, scalars=scalars)
        if self._replay_layout is None:
            self._replay_layout = layout
        elif self._replay_layout != layout:
            raise RecorderError(f"replay: the call's arguments changed within the episode: {self._replay_layout} "
                                f"then {layout}")
        action = None
        if self.action_fn is not None:
            with torch.no_grad():
                a = call_fn(self.action_fn, out, taps)
            action = np.asarray(to_numpy(a), dtype=np.float32).reshape(-1)
        return inputs, action

    def log(self, frames: Optional[Mapping[str, np.ndarray]] = None, t: Optional[int] = None, **series: Any) -> None:
        """Adds what the environment side knows to the current step: frames, proprio, action
        (executed), reward, success, or any other per-step series."""
        if self.writer is None:
            return
        if self._pending is None:
            raise RecorderError("log() before the policy was called for this step")
        env = self._pending.env
        env["logged"] = True
        for k, v in series.items():
            env["series"][k] = to_numpy(v) if v is not None else None
        for k, v in (frames or {}).items():
            env["frames"][k] = to_numpy(v)
        if t is not None:
            env["t"] = int(t)

    def _flush(self) -> None:
        if self._pending is None or self.writer is None:
            return
        p, self._pending = self._pending, None
        index = self._submitted
        self._submitted += 1
        if self._worker is not None:
            self._worker.submit(lambda: self._write(p, index), what=f" on step {index} of {self.writer.path}")
        else:
            self._write(p, index)

    def _write(self, p: StepRecord, index: int) -> None:
        """Writes step `index` (its reduction first, in a reduced recording): on the worker thread
        when there is one, in step order."""
        w = self.writer
        if index == 0:
            # Before the first step is written: the durable file has every attr from its start.
            self._extra_attrs(p)
        series = dict(p.series)
        series.update(p.env["series"])
        if self.reduce is None:
            w.append(p.attn, p.grad, series=series, frames=p.env["frames"], t=p.env["t"],
                     targets=p.targets, positions=p.positions, extra=self._extra(p), mask=p.mask)
            return
        n = len(w.tokens)
        keep = self.reduce.keeps(index)
        if p.fused is not None:
            # Heads fused on the policy's device (fuse.py): the core's rows of the fused maps.
            from .fuse import reduce_fused

            if index == 0:
                self._set_layout(p.fused.attention_rows.shape[0], p.fused.attention_rows.shape[1], n)
            if p.fused.n != n:
                raise RecorderError(f"step {index}: attention over {p.fused.n} tokens, the episode's layout has {n}")
            rows = reduce_fused(p.fused, w.tokens.readout, self.reduce)
            full = keep and "self" in p.attn
            w.append({"self": p.attn["self"]} if full else None,
                     {t: {"self": g["self"]} for t, g in p.grad.items()} if full else None,
                     series=series, frames=p.env["frames"], t=p.env["t"], targets=p.targets, extra=self._extra(p),
                     reduced=rows, keep=full, mask=p.mask if w.token_mask else None, grad_rms=p.fused.rms)
            return
        attn, grad = p.attn["self"], {t: g["self"] for t, g in p.grad.items()}
        if p.positions is not None:
            attn = place(attn, p.positions, n)
            grad = {t: place(g, p.positions, n) for t, g in grad.items()}
        mask = p.mask if p.positions is None else positions_mask(p.positions, n)
        if attn.shape[-1] != n:
            raise RecorderError(f"step {index}: attention over {attn.shape[-1]} tokens, the episode's layout has {n}")
        if index == 0:
            self._set_layout(attn.shape[0], attn.shape[1], n)
        rows = reduce_step(attn, grad, w.tokens.readout, self.reduce, present_of(mask, None))
        w.append({"self": attn}, {t: {"self": g} for t, g in grad.items()}, series=series, frames=p.env["frames"],
                 t=p.env["t"], targets=p.targets, extra=self._extra(p), reduced=rows, keep=keep,
                 mask=mask if w.token_mask else None)

    def _set_layout(self, layers: int, heads: int, n: int) -> None:
        """The attrs of `steps/reduced` and of its datasets (the core's layout), before step 0."""
        w = self.writer
        lay = reduced_layout(layers, heads, n, w.tokens.readout, [t.name for t in self.targets], self.reduce)
        w.set_attrs("steps/reduced", **lay["group"])
        for path, attrs in lay["datasets"].items():
            if attrs:
                w.set_attrs(f"steps/reduced/{path}", **attrs)
        self._layout = lay

    def _extra(self, p: StepRecord) -> Dict[str, np.ndarray]:
        """The step's replay inputs, spatial maps and FiLM attribution as writer datasets."""
        w = self.writer
        out: Dict[str, np.ndarray] = {}
        if self.replay_module is not None:
            scalars = (self._replay_layout or {}).get("scalars", {})
            for name, v in p.inputs.items():
                if name in scalars:
                    out[f"steps/inputs/{name}"] = np.asarray(v, dtype=np.float64)
                else:
                    out[f"steps/inputs/{name}"] = v
                    out[f"steps/inputs/_shape_{name}"] = np.asarray(v.shape, dtype=np.int64)
            if p.replay_action is not None:
                out["steps/inputs/_action"] = p.replay_action
        for method, by_target in p.spatial.items():
            for target, cams in by_target.items():
                for cam, m in cams.items():
                    spec = next(s for s in self.plan.specs if s.camera == cam)
                    if spec.input_origin != w._origin(cam):
                        m = m[::-1]
                    out[f"steps/spatial/{method}/{target}/{cam}"] = np.ascontiguousarray(m, dtype=np.float16)
        n = len(w.tokens)
        present = np.zeros(n, dtype=bool)
        present[np.arange(n) if p.positions is None else np.asarray(p.positions)] = True
        if p.mask is not None:
            present &= p.mask.astype(bool)
        at = np.arange(n) if p.positions is None else np.asarray(p.positions)
        for name, v in p.layer_tokens.items():
            v = np.asarray(v, dtype=np.float64)
            full = np.zeros(v.shape[:-2] + (n, n) if name == "value_norm" else v.shape[:-1] + (n,))
            if name == "value_norm":
                full[..., at[:, None], at[None, :]] = v
            else:
                full[..., at] = v
            out[f"steps/layer_tokens/{name}"] = full.astype(np.float32)
        for target, f in p.film.items():
            out[f"steps/film/{target}/film"] = np.asarray(f["film"], dtype=np.float32)
            if "tokens" in f:
                tok = np.zeros(n, dtype=np.float64)
                tok[np.arange(n) if p.positions is None else np.asarray(p.positions)] = f["tokens"]
                out[f"steps/film/{target}/tokens"] = tok.astype(np.float32)
                out[f"steps/film/{target}/share"] = np.asarray(
                    film_share(f["film"], tok, present, w.tokens.readout), dtype=np.float32)
        return out

    def _check_attrs(self) -> Dict[str, Dict[str, Any]]:
        """What the episode's checks of each map's defining quantity found (spatial.py): attr
        `zero_steps` on every map, `degenerate` (why) where the map is 0 at every step. A durable
        file gets them after its SWMR session is closed (returned, path -> attrs: HDF5's SWMR
        writer cannot always add an attribute to a chunked dataset, "Parent entry isn't pinned");
        the others through the writer, written at its end."""
        w = self.writer
        later: Dict[str, Dict[str, Any]] = {}
        if w is None or w.steps == 0:
            return later
        for (m, target, cam), (steps_, zero, zw) in self.plan.checks.items():
            spec = next((s for s in self.plan.specs if s.camera == cam), None)
            if spec is None:
                continue
            module = spec.pixels_path if m == "input_x_grad" else spec.gradcam_path if (
                m == "gradcam" and spec.gradcam_key) else spec.path
            a: Dict[str, Any] = {"zero_steps": int(zero)}
            if steps_ and zero == steps_:
                a["degenerate"] = degenerate_words(m, zw == steps_, module)
            if w.durable:
                later[f"steps/spatial/{m}/{target}/{cam}"] = a
            else:
                w.set_attrs(f"steps/spatial/{m}/{target}/{cam}", **a)
        return later

    def _extra_attrs(self, p: StepRecord) -> None:
        """The attrs FORMAT.md gives the replay, spatial and FiLM groups, from the first step."""
        w = self.writer
        if self.replay_module is not None and self._replay_layout is not None:
            lay = self._replay_layout
            w.set_attrs("steps/inputs", module=self.replay_path, args=lay["args"], kwargs=lay["kwargs"],
                        tensors=lay["tensors"], scalars=sorted(lay["scalars"]),
                        constants=json.dumps(self._replay_consts, sort_keys=True),
                        layers=[l.name for l in self.layers],
                        action="yes" if self.action_fn is not None else "no")
            for name, kind in lay["scalars"].items():
                w.set_attrs(f"steps/inputs/{name}", kind=kind)
        if self.plan.specs:
            cams = [s.camera for s in self.plan.specs]
            w.set_attrs("steps/spatial", methods=self.plan.methods, targets=[t.name for t in self.targets], cameras=cams)
            for m in self.plan.methods:
                w.set_attrs(f"steps/spatial/{m}", description=SPATIAL_DESCRIPTIONS[m])
                for t in self.targets:
                    for s in self.plan.specs:
                        path = f"steps/spatial/{m}/{t.name}/{s.camera}"
                        gc = m == "gradcam" and s.gradcam_key
                        a = dict(module=s.pixels_path if m == "input_x_grad" else s.gradcam_path if gc else s.path,
                                 where="input" if m == "input_x_grad" else s.gradcam_where if gc else s.where,
                                 call=s.gradcam_call if gc else s.call, index=s.gradcam_index if gc else s.index,
                                 origin=w._origin(s.camera), input_origin=s.input_origin, geometry="full-frame")
                        fr = p.env["frames"].get(s.camera)
                        fs = None if fr is None else np.shape(fr)
                        if fs is not None:
                            a.update(frame_height=int(fs[0]), frame_width=int(fs[1]))
                        w.set_attrs(path, **a)
        if self.reductions:
            w.set_attrs("steps/layer_tokens", layers=[l.name for l in self.reductions.layers],
                        blocks=[_path_of(self.model, b) or "" for b in self.reductions.blocks],
                        targets=[t.name for t in self.targets] if self.reductions.gxi else [],
                        value_norm="yes" if self.reductions.value_norm else "no",
                        description="gxi/<target> [T, L, N]: sum_d h * dy/dh of each token's vector at each block's "
                                    "input; value_norm [T, L, N, N]: ||sum_h alpha_h[i, j] f_h(x_j)||, "
                                    "f_h(x) = (x W_V,h + b_V,h) W_O,h")
        if self.plan.film is not None:
            fl = self.plan.film
            w.set_attrs("steps/film", module=fl.path, argument=str(fl.arg), tokens_module=fl.tokens_path or "",
                        targets=[t.name for t in self.targets],
                        description="gradient x input of the FiLM conditioning (film) and of each token's vector at "
                                    "the trunk's input (tokens); share = |film| / (|film| + sum over the present "
                                    "tokens but the readout of |tokens|)")

    # ---- episodes -------------------------------------------------------------------------

    def begin_episode(
        self,
        path: str,
        tokens: Any = None,
        meta: Optional[Mapping[str, Any]] = None,
        names: Optional[Mapping[str, Sequence[str]]] = None,
        frames_origin: Any = "upper",
        kind: Optional[str] = None,
        attn_dtype: Any = None,
        durable: bool = True,
        flush_interval: float = 1.0,
        fsync: bool = False,
    ) -> EpisodeWriter:
        """Opens the episode file (`EpisodeWriter`; `durable`, `flush_interval` and `fsync` are
        its durability knobs: by default the file is readable, and survives the process, from
        the first step on). `attn_dtype`: the stored type of the tensors (float32 by default;
        in a reduced recording `Reduce.dtype`, which it must then equal)."""
        if self.writer is not None:
            raise RecorderError(f"an episode is open ({self.writer.path}); end it first")
        tokens = self.tokens if tokens is None else tokens
        if tokens is None:
            raise RecorderError("begin_episode: no tokens= given, and the Recorder has no tokens= layout")
        meta = dict(meta or {})
        meta.setdefault("recorder", f"attnscope_recorder {__version__}, torch {torch.__version__}")
        red = self.reduce
        if red is not None:
            if attn_dtype is not None and np.dtype(attn_dtype) != np.dtype(red.dtype):
                raise RecorderError(f"begin_episode: attn_dtype {np.dtype(attn_dtype)}, but the recorder reduces "
                                    f"{red.dtype} tensors (Reduce.dtype)")
            attn_dtype = red.dtype
            meta.setdefault("reduction", red.describe())
        elif attn_dtype is None:
            attn_dtype = np.float32
        self.writer = EpisodeWriter(
            path,
            tokens,
            meta=meta,
            targets=[t.name for t in self.targets],
            descriptions={t.name: t.description for t in self.targets if t.description},
            frames_origin=frames_origin,
            names=names,
            kind=kind,
            attn_dtype=attn_dtype,
            token_mask=self.token_positions is not None or self.token_mask_fn is not None,
            durable=durable,
            flush_interval=flush_interval,
            fsync=fsync,
            reduced=red is not None,
            keep_full=red is not None and red.keeps_any,
            kept_compression=red.kept_compression if red is not None else "gzip",
        )
        if red is not None:
            n = len(self.writer.tokens)
            bad = [i for i in red.extra_readouts if not 0 <= i < n]
            if bad:
                self.writer.abort()
                self.writer = None
                raise RecorderError(f"Reduce: extra readouts {bad} outside the episode's {n} tokens")
            if red.background:
                self._worker = Worker(red.queue, name=f"attnscope reduce {os.path.basename(path)}")
        self._submitted = 0
        self._layout = None
        self._pending = None
        self._replay_consts = {}
        self._replay_layout = None
        self.plan.checks = {}
        return self.writer

    def end_episode(self) -> str:
        """Writes the last step and closes the file, marked complete; returns its path."""
        if self.writer is None:
            raise RecorderError("no episode is open")
        try:
            self._flush()
            self._drain()
            later = self._check_attrs()
            path = self.writer.close()
        except BaseException as e:
            self._drain(quiet=True)
            self.writer.stop(e)
            raise
        finally:
            self._close_worker()
            self.writer = None
            self._pending = None
        if later:
            import h5py

            with h5py.File(path, "r+") as f:
                for where, a in later.items():
                    if where in f:
                        f[where].attrs.update(a)
        return path

    def _drain(self, quiet: bool = False) -> None:
        """Waits for the worker to write every step handed to it (raises its error unless
        `quiet`)."""
        if self._worker is None:
            return
        try:
            self._worker.drain()
        except RecorderError:
            if not quiet:
                raise

    def _close_worker(self) -> None:
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def stop_episode(self, exc: Optional[BaseException] = None, reason: Optional[str] = None) -> Optional[str]:
        """Ends an episode that did not finish (the rollout raised `exc`): the steps recorded stay
        in the file, marked incomplete with the reason (`EpisodeWriter.stop`). The last step is
        kept if `log()` ran for it. Returns the path, or None where no step was recorded."""
        if self.writer is None:
            return None
        w = self.writer
        try:
            if self._pending is not None and self._pending.env.get("logged"):
                try:
                    self._flush()
                except Exception:  # noqa: BLE001 - the step is dropped; the episode stops anyway
                    pass
            self._drain(quiet=True)
            return w.stop(exc, reason)
        finally:
            self._close_worker()
            self.writer = None
            self._pending = None


def _signature(fn) -> Optional[inspect.Signature]:
    try:
        return inspect.signature(fn)
    except (TypeError, ValueError):
        return None


def _path_of(model: nn.Module, mod: nn.Module) -> Optional[str]:
    for n, m in model.named_modules():
        if m is mod:
            return n
    return None
