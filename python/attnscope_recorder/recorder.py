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

from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from . import __version__
from .capture.hooks import Capture, Layer, Taps, TapSpec, resolve
from .capture.select import LayerSpec, as_module, find_module, select_modules
from .errors import RecorderError
from .recording import StepRecord, detach, to_numpy
from .targets import Target, as_targets, series_values
from .writer import EpisodeWriter

__all__ = ["Recorder", "RecorderError", "Target", "select_modules"]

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
    capture: "auto", "input", "output" or "mha" (see `capture.hooks`).
    heads: the head count, for modules whose probabilities are [B*H, N, N].
    batch_index: the batch element recorded (a rollout has batch 1).
    tokens: the token layout `begin_episode` uses when it is given none.
    token_positions: for a model whose token count varies per step (history that fills up):
        fn(n) -> the n positions of this step's tokens among the episode's N tokens. The step's
        attention and gradients are written at those rows and columns, zeros elsewhere, with
        `steps/token_mask` (FORMAT.md).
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
    ):
        self.model = as_module(model)
        self.targets: List[Target] = as_targets(targets)
        self.series_fns = dict(series or {})
        if entry is None:
            entry = self.model
        elif isinstance(entry, str):
            entry = find_module(self.model, entry, "entry")
        self.entry = entry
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
        self.capture = Capture(found)
        self.layers = found
        self.kinds = list(dict.fromkeys(l.kind for l in found))
        self.taps = Taps(self.model, taps)
        self.attached = False
        self.writer: Optional[EpisodeWriter] = None
        self.last: Optional[StepRecord] = None
        self.steps_recorded = 0
        self._depth = 0
        self._pending: Optional[StepRecord] = None
        self._orig_entry_forward = None

    # ---- attach / detach ------------------------------------------------------------------

    def attach(self) -> "Recorder":
        if self.attached:
            return self
        self.capture.attach()
        self.taps.attach()
        self._wrap_entry()
        self.attached = True
        return self

    def detach(self) -> None:
        if not self.attached:
            return
        self.capture.detach()
        self.taps.detach()
        self.entry.__dict__.pop("forward", None)
        if self._orig_entry_forward is not None:
            self.entry.forward = self._orig_entry_forward
        self.attached = False

    def __enter__(self) -> "Recorder":
        return self.attach()

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self.writer is not None:
                if exc_type is None:
                    self.end_episode()
                else:
                    self.writer.abort()
                    self.writer = None
        finally:
            self.detach()

    def _wrap_entry(self) -> None:
        e = self.entry
        self._orig_entry_forward = e.__dict__.get("forward")
        inner = e.forward

        def forward(*args, **kwargs):
            if self._depth > 0:
                return inner(*args, **kwargs)
            if torch.is_inference_mode_enabled():
                raise RecorderError(
                    "the policy runs under torch.inference_mode(): its tensors cannot take part in "
                    "autograd; use torch.no_grad() in the evaluation loop while recording"
                )
            grad_was = torch.is_grad_enabled()
            self._flush()
            self.capture.begin()
            self.taps.begin()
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
                    self._finish(out, keep_graph=grad_was)
            finally:
                self._depth -= 1
                self.capture.end()
                self.taps.end()
                self.taps.values = {}
                if fast is not None:
                    mha_backend.set_fastpath_enabled(fast)
            return out if grad_was else detach(out)

        e.forward = forward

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

    def _positions(self, n: int) -> Optional[List[int]]:
        if self.token_positions is None:
            return None
        pos = [int(i) for i in self.token_positions(n)]
        if len(pos) != n or len(set(pos)) != n or min(pos) < 0:
            raise RecorderError(f"token_positions({n}) gave {pos}: expected {n} distinct positions >= 0")
        return pos

    def _finish(self, out: Any, keep_graph: bool) -> None:
        missing = self.capture.missing()
        if missing:
            raise RecorderError(
                "no attention was captured from " + ", ".join(missing) + " during the step. Is the "
                "module on the path (a fused fast path such as scaled_dot_product_attention or "
                "TransformerEncoderLayer's native kernel skips submodules)?"
            )
        caps = self.capture.tensors()
        taps = self.taps.read() if self.taps else {}
        attn = [self._shape(l, p) for l, p in zip(self.layers, caps)]
        grads: Dict[str, List[torch.Tensor]] = {}
        values: Dict[str, float] = {}
        for j, t in enumerate(self.targets):
            y = t.value(out, taps)
            values[t.name] = float(y.detach())
            last = j == len(self.targets) - 1
            g = torch.autograd.grad(y, caps, retain_graph=keep_graph or not last, allow_unused=True)
            grads[t.name] = [
                self._shape(l, torch.zeros_like(p) if gi is None else gi)
                for l, p, gi in zip(self.layers, caps, g)
            ]
        rec_attn: Dict[str, np.ndarray] = {}
        rec_grad: Dict[str, Dict[str, np.ndarray]] = {t.name: {} for t in self.targets}
        for kind in self.kinds:
            idx = [i for i, l in enumerate(self.layers) if l.kind == kind]
            try:
                rec_attn[kind] = np.stack([to_numpy(attn[i]) for i in idx])
                for t in self.targets:
                    rec_grad[t.name][kind] = np.stack([to_numpy(grads[t.name][i]) for i in idx])
            except ValueError as e:
                shapes = [tuple(attn[i].shape) for i in idx]
                raise RecorderError(f"{kind} layers have different attention shapes {shapes}") from e
        series = {k: to_numpy(v) for k, v in series_values(self.series_fns, out, taps).items()}
        positions = self._positions(rec_attn["self"].shape[-1]) if "self" in rec_attn else None
        self.last = StepRecord(attn=rec_attn, grad=rec_grad, targets=values, series=series,
                               positions=positions, tensors=caps, grads=grads)
        self.steps_recorded += 1
        if self.writer is not None:
            self._pending = self.last

    def log(self, frames: Optional[Mapping[str, np.ndarray]] = None, t: Optional[int] = None, **series: Any) -> None:
        """Adds what the environment side knows to the current step: frames, proprio, action
        (executed), reward, success, or any other per-step series."""
        if self.writer is None:
            return
        if self._pending is None:
            raise RecorderError("log() before the policy was called for this step")
        env = self._pending.env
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
        series = dict(p.series)
        series.update(p.env["series"])
        self.writer.append(p.attn, p.grad, series=series, frames=p.env["frames"], t=p.env["t"],
                           targets=p.targets, positions=p.positions)

    # ---- episodes -------------------------------------------------------------------------

    def begin_episode(
        self,
        path: str,
        tokens: Any = None,
        meta: Optional[Mapping[str, Any]] = None,
        names: Optional[Mapping[str, Sequence[str]]] = None,
        frames_origin: Any = "upper",
        kind: Optional[str] = None,
        attn_dtype: Any = np.float32,
    ) -> EpisodeWriter:
        if self.writer is not None:
            raise RecorderError(f"an episode is open ({self.writer.path}); end it first")
        tokens = self.tokens if tokens is None else tokens
        if tokens is None:
            raise RecorderError("begin_episode: no tokens= given, and the Recorder has no tokens= layout")
        meta = dict(meta or {})
        meta.setdefault("recorder", f"attnscope_recorder {__version__}, torch {torch.__version__}")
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
            token_mask=self.token_positions is not None,
        )
        self._pending = None
        return self.writer

    def end_episode(self) -> str:
        if self.writer is None:
            raise RecorderError("no episode is open")
        try:
            self._flush()
            path = self.writer.close()
        except BaseException:
            self.writer.abort()
            raise
        finally:
            self.writer = None
            self._pending = None
        return path
