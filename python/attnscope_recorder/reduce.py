"""Steps reduced at record time (FORMAT.md `steps/reduced`): what a recorder of a π0-size policy
stores in place of a step's tensors.

A π0 step's attention (18 layers x 8 heads x 867 x 867 tokens) is 217 MB in float16, and as much
again per target's gradient; 300 steps of it are 130 GB. `Recorder(..., reduce=Reduce(...))`
hands each step to attnscope's own relevancy core (`attnscope_core.reduce_step`, python/core:
the Rust code `attnscope relevancy` runs, not a second implementation), which returns every
readout row the inspector offers (each method, head weighting, fusion, start layer and layer),
the readout's attention row at every layer and head, and the attention each token receives:
about 1.6 MB a step. The full tensors stay available on request (`keep`: every k-th step, a
list of steps, or every step), stored along `steps/kept`.

Off the policy's path: the core runs on a worker thread (`background=True`, the default) with
the GIL released, so the policy's next step runs while the last one is reduced and written; at
most `queue` steps wait for it (each holds its tensors, rounded to `dtype`: 434 MB at π0 size
with one target), and a slow worker holds the policy back rather than filling the memory.
What the core reduces are the tensors as they would be stored (rounded to `dtype` first), so a
reduced step gives the numbers a file of the full tensors gives, to float32 rounding
(FORMAT.md). `fuse="device"` (see `fuse.py`) fuses the heads on the policy's device first.

This module knows no policy family; `attnscope_core` is imported when a reduction runs.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

from .errors import RecorderError, SetupError

DTYPES = ("float16", "float32", "float64")
FUSE = ("core", "device")


def core():
    """The `attnscope_core` module (python/core), or a SetupError that says how to get it."""
    try:
        import attnscope_core
    except ImportError as e:
        raise SetupError(
            "reducing steps needs the attnscope_core module (python/core, the inspector's relevancy core "
            "for Python): build and install it with `maturin build --release -m python/core/Cargo.toml` and "
            "`pip install target/wheels/attnscope_core-*.whl` (scripts/test does both)") from e
    return attnscope_core


@dataclass
class Reduce:
    """How a `Recorder` reduces each step (FORMAT.md `steps/reduced`).

    extra_readouts: token indices whose rows are kept too, beside the main readout (`/tokens`
        attr `readout`): π0's 50 action tokens, so that one action of the chunk can be
        explained. The core keeps `extra_keys` (default its EXTRA_KEYS: chefer_mean,
        grad-rollout, raw, rollout_mean) at their default index for each.
    keep: which steps also keep their full tensors: None or 0 (none), an int k (every k-th
        step: 0, k, 2k, ...), a collection of step indices, or "all".
    dtype: the type the tensors are rounded to before they are reduced (and in which kept steps
        store them): "float16" (the default), "float32" or "float64".
    threads: the core's threads (0: the machine's cores, at most 8).
    background: reduce and write on a worker thread (True) or in the policy's call (False).
    queue: at most this many steps wait for the worker beside the one it works on.
    fuse: "core" (the core fuses the heads from the full tensors) or "device" (the heads are
        fused by torch on the policy's device, a GPU where there is one, and the core gets the
        fused maps: `fuse.py` says what is checked against the core, and to which bound).
    kept_compression: the filter of kept full tensors: "gzip", "lzf" or None.
    """

    extra_readouts: Sequence[int] = ()
    keep: Any = None
    dtype: str = "float16"
    extra_keys: Optional[Sequence[str]] = None
    threads: int = 0
    background: bool = True
    queue: int = 1
    fuse: str = "core"
    kept_compression: Optional[str] = "gzip"
    _keep_set: Optional[frozenset] = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.extra_readouts = [int(i) for i in self.extra_readouts]
        if len(set(self.extra_readouts)) != len(self.extra_readouts):
            raise RecorderError(f"Reduce: extra_readouts {self.extra_readouts} repeat a token")
        if self.dtype not in DTYPES:
            raise RecorderError(f"Reduce: dtype {self.dtype!r} is not one of {', '.join(DTYPES)}")
        if self.fuse not in FUSE:
            raise RecorderError(f"Reduce: fuse {self.fuse!r} is not one of {', '.join(FUSE)}")
        if self.threads < 0 or self.queue < 1:
            raise RecorderError(f"Reduce: threads {self.threads}, queue {self.queue}: expected threads >= 0, queue >= 1")
        if self.kept_compression not in ("gzip", "lzf", None):
            raise RecorderError(f"Reduce: kept_compression {self.kept_compression!r} is not gzip, lzf or None")
        k = self.keep
        if k is None or k is False or (isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k == 0):
            self.keep = None
        elif k == "all":
            pass
        elif isinstance(k, (int, np.integer)) and not isinstance(k, bool):
            if k < 0:
                raise RecorderError(f"Reduce: keep={k}: every k-th step needs k >= 1")
            self.keep = int(k)
        elif isinstance(k, str):
            raise RecorderError(f"Reduce: keep={k!r}: expected None, an int k (every k-th step), step indices or 'all'")
        else:
            try:
                steps = frozenset(int(i) for i in k)
            except TypeError as e:
                raise RecorderError(f"Reduce: keep={k!r}: expected None, an int k, step indices or 'all'") from e
            if any(i < 0 for i in steps):
                raise RecorderError(f"Reduce: keep={sorted(steps)}: step indices are >= 0")
            self._keep_set = steps
            self.keep = sorted(steps)

    @property
    def keeps_any(self) -> bool:
        """Whether any step may keep its full tensors (the file then has `steps/kept`)."""
        return self.keep is not None

    def keeps(self, step: int) -> bool:
        """Whether step `step` (0-based, in recording order) keeps its full tensors."""
        k = self.keep
        if k is None:
            return False
        if k == "all":
            return True
        if isinstance(k, int):
            return step % k == 0
        return step in self._keep_set

    def describe(self) -> str:
        """What the file holds, for its /meta (attr `reduction`)."""
        k = self.keep
        full = ("no step's full tensors" if k is None else "every step's full tensors" if k == "all"
                else f"the full tensors of every {k}-th step (0, {k}, {2 * k}, ...)" if isinstance(k, int)
                else f"the full tensors of steps {k}")
        extra = f", {len(self.extra_readouts)} extra readouts" if self.extra_readouts else ""
        return (f"reduced steps (steps/reduced: every readout row by attnscope_core from the {self.dtype} tensors"
                f"{extra}, heads fused by the {'policy device (torch)' if self.fuse == 'device' else 'core'}); "
                f"{full}")


def as_reduce(spec: Union[None, bool, Reduce, Mapping[str, Any]]) -> Optional[Reduce]:
    """`Recorder(reduce=...)`: None/False (no reduction), True (the defaults), a `Reduce`, or
    a dict of its arguments."""
    if spec is None or spec is False:
        return None
    if spec is True:
        return Reduce()
    if isinstance(spec, Reduce):
        return spec
    if isinstance(spec, Mapping):
        return Reduce(**spec)
    raise RecorderError(f"reduce must be True, a Reduce or a dict of its arguments, not {type(spec).__name__}")


def present_of(mask: Optional[np.ndarray], positions: Optional[Sequence[int]]) -> Optional[np.ndarray]:
    """The core's `present` of a step: its token mask (uint8 [N]), or its sorted positions."""
    if mask is not None:
        return np.asarray(mask, dtype=np.uint8)
    if positions is not None:
        return np.sort(np.asarray(positions, dtype=np.int64))
    return None


def reduce_step(attn: np.ndarray, grads: Mapping[str, np.ndarray], readout: int, opts: Reduce,
                present: Optional[np.ndarray] = None) -> Dict[str, np.ndarray]:
    """One step's datasets of `steps/reduced` (paths under it), by `attnscope_core.reduce_step`
    on the step's attention [L, H, N, N] and its targets' gradients (in `opts.dtype`)."""
    c = core()
    try:
        return dict(c.reduce_step(attn, dict(grads), int(readout), list(opts.extra_readouts), present,
                                  None if opts.extra_keys is None else list(opts.extra_keys), int(opts.threads)))
    except (ValueError, TypeError) as e:
        raise RecorderError(f"attnscope_core.reduce_step refused the step: {e}") from e


def layout(layers: int, heads: int, tokens: int, readout: int, targets: Sequence[str],
           opts: Reduce) -> Dict[str, Any]:
    """What the writer sets before the first step: {"group": the attrs of `steps/reduced`,
    "datasets": {path: attrs (index, by)}}, from the core (FORMAT.md)."""
    c = core()
    keys = None if opts.extra_keys is None else list(opts.extra_keys)
    args = (int(layers), int(heads), int(tokens), int(readout), list(opts.extra_readouts), list(targets), opts.dtype,
            keys)
    try:
        specs = c.reduced_layout(*args)
        group = dict(c.reduced_group_attrs(*args))
    except (ValueError, TypeError) as e:
        raise RecorderError(f"attnscope_core.reduced_layout: {e}") from e
    out: Dict[str, Any] = {}
    for s in specs:
        out[s["path"]] = dict(s["attrs"])
    for k, v in list(group.items()):
        if isinstance(v, np.ndarray):
            group[k] = np.asarray(v, dtype=np.int64)
        elif isinstance(v, tuple):
            group[k] = list(v)
    return {"group": group, "datasets": out}


class Worker:
    """Runs jobs in order on one thread. At most `depth` jobs wait beside the one running: a
    `submit` beyond that blocks until the worker takes one. A job that raises stops the worker
    (the jobs after it are dropped); the error is raised by the next `submit` or `drain`."""

    def __init__(self, depth: int = 1, name: str = "attnscope reduce"):
        self._q: "queue.Queue[Optional[Callable[[], None]]]" = queue.Queue(maxsize=max(1, depth))
        self.error: Optional[BaseException] = None
        self.what: str = ""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._q.get()
            try:
                if job is None:
                    return
                if self.error is None:
                    job()
            except BaseException as e:  # noqa: BLE001 - kept, raised in the caller's thread
                self.error = e
            finally:
                self._q.task_done()

    def _raise(self) -> None:
        if self.error is not None:
            e = self.error
            raise RecorderError(f"the recorder's worker failed{self.what}: {type(e).__name__}: {e}") from e

    def submit(self, job: Callable[[], None], what: str = "") -> None:
        self._raise()
        if not self._thread.is_alive():
            raise RecorderError("the recorder's worker has stopped")

        def run() -> None:
            self.what = what
            job()

        self._q.put(run)

    def drain(self) -> None:
        """Waits until every submitted job ran; raises the first error."""
        self._q.join()
        self._raise()

    def close(self) -> None:
        """Stops the thread once the jobs before have run (errors stay in `error`)."""
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()


def tensors_to_numpy(ts: Sequence[Any], dtype: str) -> np.ndarray:
    """[L, ...] of the layers' tensors (torch, any device), rounded to `dtype`, in one pass per
    layer (on the device first, where it is not the CPU: half the bytes cross to the host)."""
    import torch

    if not ts:
        raise RecorderError("no tensor to stack")
    tdt = {"float16": torch.float16, "float32": torch.float32, "float64": torch.float64}[dtype]
    shape = tuple(ts[0].shape)
    out = np.empty((len(ts),) + shape, dtype=np.dtype(dtype))
    ot = torch.from_numpy(out)
    for l, p in enumerate(ts):
        if tuple(p.shape) != shape:
            raise RecorderError(f"layers have different attention shapes: {shape} and {tuple(p.shape)} (layer {l})")
        p = p.detach()
        if p.device.type != "cpu":
            p = p.to(tdt)
        ot[l].copy_(p)
    return out


__all__: List[str] = ["Reduce", "Worker", "as_reduce", "core", "layout", "present_of", "reduce_step",
                      "tensors_to_numpy"]
