"""Per-layer, per-token reductions of a recorded step, for the attribution methods that need more
than attention and its gradient (FORMAT.md `steps/layer_tokens/`):

- `gxi/<target>` [L, N]: for each recorded attention layer l, the gradient x input of each token's
  vector at the input of the layer's block (the module that holds the attention module: minGPT's
  `Block`), summed over the features: c_lj = sum_d h_l[j, d] * dy/dh_l[j, d]. AttCAT (Qiang et al.
  2022) weighs it by the attention each token receives. Taken in the same backward pass as the
  attention's gradients (the block inputs are added to `autograd.grad`'s inputs).
- `value_norm` [L, N, N]: ||sum_h alpha_h[i, j] f_h(x_j)||, f_h(x) = (x W_V,h + b_V,h) W_O,h, the
  norm of what token j adds to token i's attention output at layer l (Kobayashi et al. 2020,
  "Attention is Not Only a Weight"; the output projection's bias, the same for every j, left out).
  From the value vectors (the attention module's `c_attn` output) and `c_proj`'s weight: modules
  of minGPT's layout (`c_attn`, `c_proj`, `n_head`), as BAKU's and the bundled policy's are.

Both are computed from the tensors of the step's one forward and backward; nothing runs again.
"""

from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
import torch
from torch import nn

from .errors import RecorderError


def _parent(model: nn.Module, path: str) -> nn.Module:
    mods = dict(model.named_modules())
    parts = path.split(".")
    for k in range(len(parts) - 1, 0, -1):
        m = mods.get(".".join(parts[:k]))
        if m is not None and not isinstance(m, (nn.ModuleList, nn.ModuleDict, nn.Sequential)):
            return m
    return model


class Reductions:
    """Hooks on each recorded layer's block (its input) and attention (its value vectors)."""

    def __init__(self, model: nn.Module, layers, value_norm: bool = True, gxi: bool = True):
        self.layers = [l for l in layers if l.kind == "self"]
        self.value_norm, self.gxi = value_norm, gxi
        self.blocks: List[nn.Module] = []
        for l in self.layers:
            if value_norm:
                m = l.module
                if not (hasattr(m, "c_attn") and hasattr(m, "c_proj") and hasattr(m, "n_head")):
                    raise RecorderError(
                        f"{l.name}: value norms need minGPT-style attention (c_attn, c_proj, n_head), not "
                        f"{type(m).__name__}; record without reductions=")
            b = _parent(model, l.name)
            if b is model and len(self.layers) > 1:
                raise RecorderError(f"{l.name}: no block above the attention module to take its input from")
            self.blocks.append(b)
        self.open = False
        self.block_in: Dict[int, torch.Tensor] = {}
        self.values: Dict[int, torch.Tensor] = {}
        self._handles: list = []

    def __bool__(self) -> bool:
        return bool(self.layers) and (self.value_norm or self.gxi)

    def attach(self) -> None:
        for i, (l, b) in enumerate(zip(self.layers, self.blocks)):
            if self.gxi:
                self._handles.append(b.register_forward_pre_hook(self._block_hook(i)))
            if self.value_norm:
                self._handles.append(l.module.c_attn.register_forward_hook(self._qkv_hook(i)))

    def detach(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []

    def begin(self) -> None:
        self.block_in, self.values = {}, {}
        self.open = True

    def end(self) -> None:
        self.open = False

    def _block_hook(self, i: int):
        def hook(module, args):
            if self.open and args and isinstance(args[0], torch.Tensor):
                if i in self.block_in:
                    raise RecorderError(f"the block of {self.layers[i].name} ran twice in one step")
                self.block_in[i] = args[0]
        return hook

    def _qkv_hook(self, i: int):
        def hook(module, args, out):
            if self.open and isinstance(out, torch.Tensor):
                self.values[i] = out.detach()
        return hook

    def tensors(self) -> List[torch.Tensor]:
        """The block inputs, layer order, to take gradients with respect to (only those on the
        graph: a block whose input needs no gradient gets none)."""
        if not self.gxi:
            return []
        missing = [self.layers[i].name for i in range(len(self.layers)) if i not in self.block_in]
        if missing:
            raise RecorderError("no block input was seen for " + ", ".join(missing))
        return [self.block_in[i] for i in range(len(self.layers))]

    def gxi_of(self, grads: List[Optional[torch.Tensor]], batch_index: int) -> np.ndarray:
        """[L, n]: sum over features of h * dy/dh, per layer and token."""
        out = []
        for i, g in enumerate(grads):
            h = self.block_in[i]
            if g is None:
                out.append(np.zeros(h.shape[-2]))
            else:
                out.append((h.detach() * g)[batch_index].sum(-1).double().cpu().numpy())
        return np.stack(out)

    def value_norms(self, attn: List[torch.Tensor], batch_index: int) -> np.ndarray:
        """[L, n, n] from the step's attention [H, n, n] per layer (the tensors recorded)."""
        out = []
        for i, l in enumerate(self.layers):
            qkv = self.values.get(i)
            if qkv is None:
                raise RecorderError(f"{l.name}: its value vectors were not seen in the step")
            m = l.module
            C = qkv.shape[-1] // 3
            H = int(m.n_head)
            v = qkv[batch_index, :, 2 * C:]                        # [n, C]
            n = v.shape[0]
            vh = v.view(n, H, C // H).transpose(0, 1)              # [H, n, d]
            w = m.c_proj.weight.detach()                           # [C_out, C_in]
            wh = w.view(w.shape[0], H, C // H).permute(1, 2, 0)    # [H, d, C_out]
            f = torch.bmm(vh.double(), wh.double())                # [H, n, C_out]: f_h(x_j)
            a = attn[i].detach().double()                          # [H, n, n]
            contrib = torch.einsum("hij,hjc->ijc", a, f)
            out.append(contrib.norm(dim=-1).cpu().numpy())
        return np.stack(out)
