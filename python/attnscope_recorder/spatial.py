"""Image-space attribution inside each camera token, and what attention cannot see (FiLM).

A camera token of BAKU is one vector made from a whole image: attention relevancy can say how
much `agentview` mattered, not where in the image. The recorder keeps, per camera, the feature
map F [C, h, w] of a named module (BAKU: the FiLM-conditioned ResNet map the spatial-softmax
projection reads) and, for each target y, dy/dF, and stores per step (FORMAT.md,
`steps/spatial/<method>/<target>/<camera>`, float16 [T, h, w]):

    grad_x_act    relu(sum_c dy/dF_c * F_c)              per position (the default; the image-space
                                                           analogue of Chefer's grad x attention)
    gradcam       relu(sum_c w_c F_c), w_c = mean_hw dy/dF_c  (Selvaraju et al.; spreads wherever a
                                                           channel with a positive weight is active),
                                                           of the spec's `gradcam_module` where given
    input_x_grad  |sum_c x_c * dy/dx_c|                   on the pixels x the encoder got, full
                                                           resolution (`spatial_pixels=True`)

FiLM (`film=`): the language embedding reaches BAKU's image tokens through FiLM, before any
attention runs, so no attention map credits it to `lang`. The recorder takes the gradient x input
of the conditioning argument of the FiLM'd module (BAKU: `lang` of the image encoder), summed
over its entries and every call in the step, and, with `tokens=`, the gradient x input of each
token's vector at the trunk's input (the attention path), so that the two paths of the language
are on one scale (`steps/film/<target>/{film,tokens,share}`).

Where Grad-CAM is defined: its weights are the spatial means of the gradient, and a map that feeds
a spatial softmax (BAKU's encoder ends in one: a 1x1 convolution to keypoints, a softmax over the
positions of each) has a gradient that sums to 0 over the positions of every channel, whatever the
frame (a softmax ignores a constant added to its logits, and the 1x1 convolution is linear): every
weight is 0 and so is the map. A spec's `gradcam_module` takes Grad-CAM at the encoder's last
convolution instead (BAKU and the bundled policy: the last residual block's second convolution,
whose gradient passes the block's ReLU and GroupNorm and does not sum to 0), with its own
`gradcam_where`, `gradcam_call`, `gradcam_index` (default the spec's). The recorder checks each
method's defining quantity and says in the file what it found: per map dataset, attr
`zero_steps` (steps where the map is 0 everywhere) and, where that is every step, attr
`degenerate` with why (Grad-CAM: whether its channel weights were all 0).

Specs:
    spatial={"agentview": "encoder.layer3"}                     the module's output, call 0, batch 0
    spatial={"agentview": ("encoder.spatial", "input")}         its first input
    spatial={"agentview": dict(module="encoder.spatial", where="input", call=0, index=0,
                               pixels="encoder", input_origin="upper")}
    film=dict(module="encoder", arg="lang", tokens="trunk")
`module` (and `pixels`, `tokens`) is a path in the recorded model or an `nn.Module` itself (an
encoder that is not part of it, as BAKU's; `name=`, `pixels_name=`, `tokens_name=` then say what
the file calls it). `call`: which call of the module in the step (a shared
encoder runs once per camera); `index`: the batch element of that call (-1: the last, BAKU's
current frame of its history window). `pixels`: the module whose argument `pixels_arg` (default 0)
is the image, for `input_x_grad`. `input_origin`: how the image the module got is oriented,
"upper" (row 0 at the top: upright, the default) or "lower"; the stored map follows the stored
frame's `origin` (flipped where the two differ). `quiet`: modules that, when only the maps are
recorded (no pixels, no FiLM), run without gradients: an encoder whose last step is the map's
module (BAKU's ResnetEncoder ends in its projection), so that recording the maps builds no graph
of the ResNet (a map taken at a module's input is then a leaf).
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from .capture.inner import OUTPUT, Want
from .capture.select import find_module
from .errors import RecorderError

METHODS = ("grad_x_act", "gradcam")
# Grad-CAM weights at or below this fraction of the gradient's mean magnitude are taken as 0.
ZERO_WEIGHT = 1e-5
PIXEL_METHOD = "input_x_grad"
ORIGINS = ("upper", "lower")

DESCRIPTIONS = {
    "grad_x_act": "relu(sum_c dy/dF_c * F_c) per position of the feature map F [C, h, w]",
    "gradcam": "relu(sum_c w_c * F_c), w_c = the spatial mean of dy/dF_c (Grad-CAM)",
    "input_x_grad": "|sum_c x_c * dy/dx_c| per pixel of the image x the encoder got",
}

ModuleRef = Union[str, nn.Module]


def _resolve(model: nn.Module, ref: ModuleRef, what: str, name: Optional[str] = None) -> Tuple[nn.Module, str]:
    """The module and the name the file gives it (its path in the model, else `name`, else its
    class name)."""
    if isinstance(ref, nn.Module):
        for n, m in model.named_modules():
            if m is ref:
                return ref, name or n
        return ref, name or type(ref).__name__
    if not isinstance(ref, str):
        raise RecorderError(f"{what}: expected a module path or an nn.Module, not {type(ref).__name__}")
    return find_module(model, ref, what), ref


class SpatialSpec:
    """Where one camera's feature map (and, optionally, its pixels) comes from."""

    def __init__(self, camera: str, module: ModuleRef, where: str = "output", call: int = 0, index: int = 0,
                 pixels: Optional[ModuleRef] = None, pixels_arg: Union[int, str] = 0,
                 input_origin: str = "upper", name: Optional[str] = None, pixels_name: Optional[str] = None,
                 quiet: Sequence[ModuleRef] = (), gradcam_module: Optional[ModuleRef] = None,
                 gradcam_where: str = "output", gradcam_call: Optional[int] = None,
                 gradcam_index: Optional[int] = None, gradcam_name: Optional[str] = None):
        if not camera or "/" in camera:
            raise RecorderError(f"spatial: camera name {camera!r} must be non-empty and contain no '/'")
        if where not in ("output", "input"):
            raise RecorderError(f"spatial[{camera!r}]: where must be 'output' or 'input', not {where!r}")
        if input_origin not in ORIGINS:
            raise RecorderError(f"spatial[{camera!r}]: input_origin must be 'upper' or 'lower', not {input_origin!r}")
        self.camera, self.module, self.where = camera, module, where
        self.call, self.index = int(call), int(index)
        self.pixels, self.pixels_arg, self.input_origin = pixels, pixels_arg, input_origin
        self.name, self.pixels_name = name, pixels_name
        self.quiet = list(quiet)
        if gradcam_where not in ("output", "input"):
            raise RecorderError(f"spatial[{camera!r}]: gradcam_where must be 'output' or 'input', not {gradcam_where!r}")
        self.gradcam_module, self.gradcam_where = gradcam_module, gradcam_where
        self.gradcam_call = self.call if gradcam_call is None else int(gradcam_call)
        self.gradcam_index = self.index if gradcam_index is None else int(gradcam_index)
        self.gradcam_name = gradcam_name
        self.path = ""
        self.pixels_path = ""
        self.gradcam_path = ""
        self.key = ""
        self.pixels_key = ""
        self.gradcam_key = ""

    @classmethod
    def parse(cls, camera: str, spec: Any) -> "SpatialSpec":
        if isinstance(spec, SpatialSpec):
            return spec
        if isinstance(spec, (str, nn.Module)):
            return cls(camera, spec)
        if isinstance(spec, (tuple, list)) and len(spec) == 2:
            return cls(camera, spec[0], where=spec[1])
        if isinstance(spec, Mapping):
            try:
                return cls(camera, **dict(spec))
            except TypeError as e:
                raise RecorderError(f"spatial[{camera!r}]: {e}") from e
        raise RecorderError(f"spatial[{camera!r}]: expected a module path, (path, where) or a dict, "
                            f"not {type(spec).__name__}")


class FilmSpec:
    """The FiLM'd module and its conditioning argument; `tokens`: the module whose first input
    is the trunk's token sequence [B, n, D] (attention order)."""

    def __init__(self, module: ModuleRef, arg: Union[int, str] = "lang", tokens: Optional[ModuleRef] = None,
                 name: Optional[str] = None, tokens_name: Optional[str] = None):
        self.module, self.arg, self.tokens = module, arg, tokens
        self.name, self.tokens_name = name, tokens_name
        self.path = self.tokens_path = ""

    @classmethod
    def parse(cls, spec: Any) -> "FilmSpec":
        if isinstance(spec, FilmSpec):
            return spec
        if isinstance(spec, (str, nn.Module)):
            return cls(spec)
        if isinstance(spec, Mapping):
            try:
                return cls(**dict(spec))
            except TypeError as e:
                raise RecorderError(f"film: {e}") from e
        raise RecorderError(f"film: expected a module path or a dict(module=, arg=, tokens=), not {type(spec).__name__}")


class SpatialPlan:
    """The inner tensors the spatial maps and FiLM need, and what to compute from them."""

    def __init__(self, model: nn.Module, spatial: Optional[Mapping[str, Any]], pixels: bool, film: Any):
        self.specs: List[SpatialSpec] = [SpatialSpec.parse(c, s) for c, s in (spatial or {}).items()]
        self.pixels = bool(pixels)
        self.film: Optional[FilmSpec] = FilmSpec.parse(film) if film is not None else None
        wants: Dict[Tuple[int, Any], Want] = {}
        # Maps alone need the graph from the feature map on, not the encoder's below it: a map
        # taken at a module's input becomes a leaf, and each spec's `quiet` modules (the encoder
        # that computes it, when the map's module is the encoder's last step) run without
        # gradients.
        self.cut = not self.pixels and self.film is None
        self.quiet: List[Tuple[nn.Module, str]] = []

        def want(mod: nn.Module, path: str, what, cut: bool = False) -> str:
            k = (id(mod), what)
            if k not in wants:
                wants[k] = Want(f"{path}:{what}", mod, path, what, leaf=True, cut=cut)
            return wants[k].key

        for s in self.specs:
            mod, s.path = _resolve(model, s.module, f"spatial[{s.camera!r}]", s.name)
            cut = self.cut and s.where == "input"
            s.key = want(mod, s.path, OUTPUT if s.where == "output" else 0, cut=cut)
            for q in (s.quiet if cut else []):
                qm, qname = _resolve(model, q, f"spatial[{s.camera!r}] quiet")
                if all(x is not qm for x, _ in self.quiet):
                    self.quiet.append((qm, qname))
            if s.gradcam_module is not None:
                gm, s.gradcam_path = _resolve(model, s.gradcam_module, f"spatial[{s.camera!r}] gradcam_module",
                                              s.gradcam_name)
                s.gradcam_key = want(gm, s.gradcam_path, OUTPUT if s.gradcam_where == "output" else 0)
                # The convolution is inside the encoder: its graph is needed.
                self.cut = False
            if self.pixels:
                if s.pixels is None:
                    raise RecorderError(f"spatial[{s.camera!r}]: spatial_pixels=True needs pixels= (the module "
                                        "whose input is the image)")
                pm, s.pixels_path = _resolve(model, s.pixels, f"spatial[{s.camera!r}] pixels", s.pixels_name)
                s.pixels_key = want(pm, s.pixels_path, s.pixels_arg)
        self.film_key = self.tokens_key = ""
        if self.film is not None:
            fm, self.film.path = _resolve(model, self.film.module, "film", self.film.name)
            self.film_key = want(fm, self.film.path, self.film.arg)
            if self.film.tokens is not None:
                tm, self.film.tokens_path = _resolve(model, self.film.tokens, "film tokens", self.film.tokens_name)
                self.tokens_key = want(tm, self.film.tokens_path, 0)
        if any(s.gradcam_module is not None for s in self.specs):
            # A Grad-CAM inside the encoder needs its graph: nothing is cut or quiet.
            for w in wants.values():
                w.cut = False
            self.quiet = []
        # Per (method, target, camera): steps seen, steps whose map is 0 everywhere, and (Grad-CAM)
        # steps whose channel weights are all 0.
        self.checks: Dict[Tuple[str, str, str], List[int]] = {}
        self.zero_weights: Dict[str, bool] = {}
        self.wants = list(wants.values())
        if self.pixels and not self.specs:
            raise RecorderError("spatial_pixels=True without spatial=: name the cameras' modules")

    def __bool__(self) -> bool:
        return bool(self.wants)

    @property
    def methods(self) -> List[str]:
        return list(METHODS) + ([PIXEL_METHOD] if self.pixels else [])

    def _pick(self, kept: Dict[str, List[torch.Tensor]], key: str, call: int, index: int, cam: str,
              what: str) -> torch.Tensor:
        calls = kept.get(key, [])
        if not -len(calls) <= call < len(calls):
            raise RecorderError(f"spatial[{cam!r}]: {what} ran {len(calls)} time(s) in the step; call {call} was "
                                "asked for (is the encoder inside the recorded step?)")
        x = calls[call]
        if x.dim() < 3 or not -x.shape[0] <= index < x.shape[0]:
            raise RecorderError(f"spatial[{cam!r}]: {what} gave {tuple(x.shape)}; expected [B, C, h, w] with "
                                f"batch element {index}")
        return x

    def compute(self, kept: Dict[str, List[torch.Tensor]], grads: Dict[int, Optional[torch.Tensor]],
                batch_index: int) -> Tuple[Dict[str, Dict[str, np.ndarray]], Optional[Dict[str, Any]]]:
        """For one target: ({method: {camera: [h, w] float64}}, film) from the kept tensors and
        the target's gradients with respect to them (by tensor id)."""
        maps: Dict[str, Dict[str, np.ndarray]] = {m: {} for m in self.methods}
        self.zero_weights: Dict[str, bool] = {}
        for s in self.specs:
            X = self._pick(kept, s.key, s.call, s.index, s.camera, s.path)
            G = grads.get(id(X))
            F = X[s.index].detach().double()
            g = torch.zeros_like(F) if G is None else G[s.index].double()
            if F.dim() != 3:
                raise RecorderError(f"spatial[{s.camera!r}]: {s.path} gave {tuple(X.shape)}; expected [B, C, h, w]")
            maps["grad_x_act"][s.camera] = torch.relu((g * F).sum(0)).numpy()
            if s.gradcam_key:
                XC = self._pick(kept, s.gradcam_key, s.gradcam_call, s.gradcam_index, s.camera, s.gradcam_path)
                GC = grads.get(id(XC))
                FC = XC[s.gradcam_index].detach().double()
                gc = torch.zeros_like(FC) if GC is None else GC[s.gradcam_index].double()
            else:
                FC, gc = F, g
            w = gc.mean(dim=(1, 2))
            # Grad-CAM's defining quantity: its channel weights, against the gradient's own size.
            # Weights below 1e-5 of the gradient's mean magnitude are float32 rounding of sums that
            # are 0 (a spatial softmax's input): the map is then 0, not that rounding.
            scale = float(gc.abs().mean()) if gc.numel() else 0.0
            zw = bool(float(w.abs().max()) <= ZERO_WEIGHT * scale) if scale > 0 else True
            self.zero_weights[s.camera] = zw
            cam = torch.zeros_like(FC[0]) if zw else torch.relu((w[:, None, None] * FC).sum(0))
            maps["gradcam"][s.camera] = cam.numpy()
            if self.pixels:
                P = self._pick(kept, s.pixels_key, s.call, s.index, s.camera, s.pixels_path)
                GP = grads.get(id(P))
                x = P[s.index].detach().double()
                gp = torch.zeros_like(x) if GP is None else GP[s.index].double()
                maps[PIXEL_METHOD][s.camera] = (gp * x).sum(0).abs().numpy()
        film = None
        if self.film is not None:
            xs = kept.get(self.film_key, [])
            if not xs:
                raise RecorderError(f"film: {self.film.path} did not run in the step (is the encoder inside the "
                                    "recorded step?)")
            total = 0.0
            for x in xs:
                gx = grads.get(id(x))
                if gx is not None:
                    total += float((gx.double() * x.detach().double()).sum())
            film = {"film": total}
            if self.tokens_key:
                ts = kept.get(self.tokens_key, [])
                if len(ts) != 1:
                    raise RecorderError(f"film tokens: {self.film.tokens_path} ran {len(ts)} times in the step; "
                                        "expected once")
                x = ts[0]
                gx = grads.get(id(x))
                if x.dim() != 3:
                    raise RecorderError(f"film tokens: {self.film.tokens_path} got {tuple(x.shape)}; expected [B, n, D]")
                xb = x[batch_index].detach().double()
                gb = torch.zeros_like(xb) if gx is None else gx[batch_index].double()
                film["tokens"] = (gb * xb).sum(-1).numpy()
        return maps, film


def note(checks: Dict[Tuple[str, str, str], List[int]], target: str, maps: Dict[str, Dict[str, np.ndarray]],
         zero_weights: Dict[str, bool]) -> None:
    """Counts, per (method, target, camera): [steps, steps 0 everywhere, steps with every Grad-CAM
    weight 0]."""
    for m, cams in maps.items():
        for cam, a in cams.items():
            c = checks.setdefault((m, target, cam), [0, 0, 0])
            c[0] += 1
            c[1] += int(not np.any(np.asarray(a) != 0))
            c[2] += int(m == "gradcam" and zero_weights.get(cam, False))


def degenerate_words(method: str, zero_weights_all: bool, module: str) -> str:
    """Why a map that is 0 at every step is, in words for the file."""
    if method == "gradcam" and zero_weights_all:
        return (f"Grad-CAM's channel weights (the spatial mean of dy/dF_c of {module}) are 0 at every step: F feeds a "
                "spatial softmax, which ignores a constant added to a channel, so each channel's gradient sums to 0 "
                "over the positions; take Grad-CAM before it (the spec's gradcam_module, the encoder's last "
                "convolution)")
    if method == "gradcam":
        return ("Grad-CAM's weighted sum of the channels is <= 0 everywhere at every step: its clamp leaves nothing "
                "(the channels with positive weights are inactive)")
    if method == "grad_x_act":
        return "the gradient times the feature map is <= 0 at every position and step: the clamp leaves nothing"
    return "the gradient at the pixels is 0 at every step: the target does not depend on this camera's image"


def film_share(film: float, tokens: np.ndarray, present: np.ndarray, readout: int) -> float:
    """|film| / (|film| + sum of |tokens| over the present tokens but the readout); 0 when all
    are 0."""
    m = np.asarray(present, dtype=bool).copy()
    m[readout] = False
    den = abs(film) + float(np.abs(np.asarray(tokens, dtype=np.float64)[m]).sum())
    return abs(film) / den if den > 0 else 0.0


def load(path: str, camera: str, method: str = "grad_x_act", target: Optional[str] = None) -> np.ndarray:
    """The stored maps [T, h, w] (float32) of one camera, oriented as its frames are stored (the
    dataset's `origin`); `target` defaults to the file's first. A camera without a map, or a file
    without maps, is refused by name."""
    import h5py

    with h5py.File(path, "r") as f:
        if "steps/spatial" not in f:
            raise RecorderError(f"{path}: no spatial maps (steps/spatial): record with Recorder(..., spatial=...)")
        g = f["steps/spatial"]
        cams = [c.decode() if isinstance(c, bytes) else str(c) for c in g.attrs.get("cameras", [])]
        methods = [m.decode() if isinstance(m, bytes) else str(m) for m in g.attrs.get("methods", list(g))]
        targets = [t.decode() if isinstance(t, bytes) else str(t) for t in g.attrs.get("targets", [])]
        if camera not in cams:
            raise RecorderError(f"{path}: camera {camera!r} has no spatial map; steps/spatial has maps of "
                                f"{', '.join(cams) or 'no camera'}")
        if method not in methods:
            raise RecorderError(f"{path}: no spatial method {method!r}; the file has {', '.join(methods)}")
        target = target or (targets[0] if targets else None)
        key = f"{method}/{target}/{camera}"
        if target is None or key not in g:
            raise RecorderError(f"{path}: no steps/spatial/{key}; targets: {', '.join(targets)}")
        return g[key][()].astype(np.float32)
