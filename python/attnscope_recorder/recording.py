"""What one recorded step holds (`StepRecord`), and the helpers that turn the step's tensors into
what the writer stores.

`Recorder.last` is the `StepRecord` of the last step. Its fields are attributes
(`rec.last.attn["self"]`) and, for scripts written against the earlier dict, items
(`rec.last["attn"]["self"]`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Optional

import numpy as np
import torch
from torch import distributions as _dist


@dataclass
class StepRecord:
    """One step, as the policy side computed it.

    attn: kind ("self", "encoder", "decoder", "cross") -> [L, H, n, n] float32 post-softmax
        attention of this step, n = the tokens this step had.
    grad: target -> kind -> d target / d attention, the same shapes.
    targets: target -> its value at this step.
    series: name -> the policy-side series of this step (`series=` functions).
    positions: where this step's n tokens sit among the episode's N tokens (`token_positions=`),
        or None when every step has all N.
    tensors: the captured attention tensors, layer order (on the graph while the caller's
        grad mode keeps it).
    grads: target -> the gradient tensors, layer order.
    spatial: method -> target -> camera -> [h, w] map, oriented as the module saw its image
        (`Recorder(spatial=...)`; `spatial.py`).
    film: target -> {"film": gradient x input of the FiLM conditioning, "tokens": [n] the same of
        each token at the trunk's input} (`Recorder(film=...)`).
    inputs: the replayed module's arguments of this step (`Recorder(replay=...)`): name -> array
        (tensors) or a plain value.
    replay_action: the action (`Recorder(action=...)`) the step's output gives, network space.
    layer_tokens: the step's per-layer, per-token reductions (`Recorder(reductions=True)`,
        `reductions.py`): "value_norm" [L, n, n] and "gxi/<target>" [L, n].
    env: what `Recorder.log` added: frames, per-step series, t.
    mask: [N] uint8, 0 at the tokens that are padding at this step (`Recorder(token_mask=...)`),
        or None.
    fused: the step's heads fused on the policy's device (`Reduce(fuse="device")`: a
        `fuse.FusedStep`), or None.
    """

    attn: Dict[str, np.ndarray]
    grad: Dict[str, Dict[str, np.ndarray]]
    targets: Dict[str, float]
    series: Dict[str, np.ndarray]
    positions: Optional[List[int]] = None
    tensors: List[torch.Tensor] = field(default_factory=list, repr=False)
    grads: Dict[str, List[torch.Tensor]] = field(default_factory=dict, repr=False)
    spatial: Dict[str, Dict[str, Dict[str, np.ndarray]]] = field(default_factory=dict)
    film: Dict[str, Dict[str, Any]] = field(default_factory=dict)
    inputs: Dict[str, Any] = field(default_factory=dict, repr=False)
    replay_action: Optional[np.ndarray] = None
    layer_tokens: Dict[str, np.ndarray] = field(default_factory=dict)
    env: Dict[str, Any] = field(default_factory=lambda: {"series": {}, "frames": {}, "t": None})
    mask: Optional[np.ndarray] = None
    fused: Any = None

    def __getitem__(self, key: str) -> Any:
        if key in {f.name for f in fields(self)}:
            return getattr(self, key)
        raise KeyError(f"StepRecord has no field {key!r}")

    @property
    def n_tokens(self) -> int:
        """The tokens this step had (the last axis of its attention)."""
        a = self.attn.get("self", self.attn.get("encoder"))
        return int(a.shape[-1])


def to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def detach(x: Any) -> Any:
    """`x` with every tensor detached: tensors, (named) tuples, lists, dicts, and
    `torch.distributions.Distribution` objects (a shallow copy whose tensor attributes, `loc`
    and `scale` of a Normal or BAKU's TruncatedNormal, and inner distributions, those of a
    MixtureSameFamily, are detached in turn; other attributes are shared)."""
    if isinstance(x, torch.Tensor):
        return x.detach()
    if isinstance(x, _dist.Distribution):
        d = copy.copy(x)
        for k, v in vars(x).items():
            if isinstance(v, (torch.Tensor, _dist.Distribution)):
                setattr(d, k, detach(v))
        return d
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*(detach(v) for v in x))
    if isinstance(x, (list, tuple)):
        return type(x)(detach(v) for v in x)
    if isinstance(x, dict):
        return type(x)((k, detach(v)) for k, v in x.items())
    return x


# Where a step's tokens go in the episode's layout: the writer's (torch-free) helpers, here too
# for scripts that import them from this module.
from .writer import place, token_mask  # noqa: E402,F401
