"""Episode files as FORMAT.md (version 1) describes them: HDF5 through h5py, or a pickle.

`EpisodeWriter` takes one step at a time (`append`) and writes it at once in the HDF5 case,
into datasets chunked one step per chunk along T, gzip + shuffle, so a long rollout never sits
in memory. The pickle writer keeps the steps and dumps the nested-dict tree on `close`.

Durability (HDF5, `durable=True`, the default): the file is written under its own name from the
start, in HDF5's SWMR mode (single writer, multiple readers; `libver` 1.10 or later). After each
step, once `flush_interval` seconds (default 1) have passed since the last flush, what was written
is flushed (and a step left waiting longer than that by a slow next step is flushed by a timer),
so a process killed at any moment leaves a file that opens with every step up to the last flush,
each equal to what a clean close would have written. /meta attr `complete` is false until
`close` sets it true; an exception inside the episode (`stop`, or leaving a `with` block by an
exception) keeps the steps written, with `complete = false`, `stopped` (the exception) and
`last_step`. A file a killed writer left still says that a writer has it open: h5py opens it
with `h5py.File(path, "r", swmr=True)` (or after HDF5's `h5clear -s path`); attnscope opens it
as it is. FORMAT.md, "Recordings that stopped".
"""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import socket
import threading
import time
import traceback
import warnings
import weakref
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from .checks import TargetWarning, target_warnings

FORMAT = "attnscope.episode"
FORMAT_VERSION = 1

MODALITIES = ("lang", "image", "proprio", "action", "other")

# Step keys and the HDF5 path each goes to; anything else given as `series` goes to /steps/<name>.
_ATTN_KINDS = ("self", "encoder", "decoder", "cross")
# Groups under /steps that `append(extra=...)` writes (the recorder's replay inputs, spatial maps
# and FiLM attribution); a series may not take their names.
EXTRA_GROUPS = ("inputs", "spatial", "film", "layer_tokens")
# /meta attrs the writer sets: whether the recording finished (FORMAT.md).
_STATUS_KEYS = ("complete", "stopped", "last_step")
# Per-step datasets under this prefix may change size from step to step (not rank): they are
# written into datasets that grow to the largest step, zeros beyond each step's own extent
# (steps/inputs/_shape_<name> says the extent; FORMAT.md).
VARSHAPE_PREFIX = "steps/inputs/"


class FormatError(ValueError):
    """What the caller gave does not fit FORMAT.md."""


class WriteError(OSError):
    """Writing the file failed (a full disk, a lost mount, ...): the message names the file, the
    step and what the file keeps. `errno` is the system's, where it said one; `steps` is the
    number of steps the file keeps."""

    def __init__(self, message: str, errno: Optional[int] = None, steps: int = 0):
        super().__init__(message)
        self.errno = errno
        self.steps = steps

    def __str__(self) -> str:
        return self.args[0]


# The h5py file's library versions: 1.10's format at least (SWMR needs it), newer only where a
# feature needs it (so HDF5 1.10 and later read the files).
LIBVER = ("v110", "latest")

def copy_object(src, dst, name: str) -> None:
    """Copy the h5py group or dataset `src` (with everything under it) into the group `dst` as
    `name`: the data by HDF5's object copy, the attributes read and written again.

    HDF5 before 1.14.4 (Debian's 1.10.8, under .venv-torch's h5py 3.7) segfaults copying an object
    whose attributes are in dense storage (more than 8 of them, as a recorder's groups have) and
    hold variable-length strings (HDFGroup/hdf5 issues 2414 and 3214, fixed by pull request 3967:
    the copy converted the strings without knowing they were on disk). The object copy is therefore
    told to leave the attributes out, and they are copied here, each with its stored type."""
    import h5py

    src.file.copy(src, dst, name=name, without_attrs=True)
    out = dst[name]
    copy_attrs(src, out)
    if isinstance(src, h5py.Group):
        src.visititems(lambda path, obj: copy_attrs(obj, out[path]))


def copy_attrs(src, dst) -> None:
    """Copy the attributes of the h5py object `src` onto `dst`, each with its stored type."""
    import h5py

    for k in src.attrs:
        v = src.attrs[k]
        if isinstance(v, h5py.Empty):
            dst.attrs[k] = v
        else:
            dst.attrs.create(k, data=v, dtype=src.attrs.get_id(k).dtype)


# What h5py raises when HDF5 cannot write (OSError, or RuntimeError from a flush or a close).
_IO_ERRORS = (OSError, RuntimeError)


def _errno_of(e: BaseException) -> Optional[int]:
    """The system error number of a failed write: h5py's OSError carries it in its message
    ("errno = 28, error message = 'No space left on device'")."""
    if getattr(e, "errno", None):
        return e.errno
    import re

    m = re.search(r"errno = (\d+)", str(e))
    return int(m.group(1)) if m else None


def _why(e: BaseException) -> str:
    """What a failed write's error says, shortly: the system's words where it gave an errno."""
    n = _errno_of(e)
    if n:
        return f"{os.strerror(n)} (errno {n})"
    return str(e) or type(e).__name__


def stopped_reason(exc: BaseException) -> str:
    """`Type: message (at file:line in function)` of an exception, the innermost frame of its
    traceback: what attr `stopped` holds."""
    msg = str(exc).strip().splitlines()
    out = f"{type(exc).__name__}: {msg[0]}" if msg and msg[0] else type(exc).__name__
    if len(msg) > 1:
        out += " ..."
    tb = traceback.extract_tb(exc.__traceback__) if exc.__traceback__ is not None else []
    if tb:
        fr = tb[-1]
        out += f" (at {os.path.basename(fr.filename)}:{fr.lineno} in {fr.name})"
    return out


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(np.all(np.asarray(a) == np.asarray(b))) and type(a) is type(b)
    except Exception:  # noqa: BLE001 - not comparable: written again
        return False


def _process_identity() -> Dict[str, Any]:
    """Root attrs that say which process writes the file, so a reader on the same machine can
    tell a recording still being written from one whose writer died: host name, pid, and on
    Linux the boot id and the process's start time (clock ticks since boot), which a reused pid
    does not share."""
    out: Dict[str, Any] = {"writer_host": socket.gethostname(), "writer_pid": os.getpid()}
    try:
        with open("/proc/sys/kernel/random/boot_id") as fh:
            out["writer_boot_id"] = fh.read().strip()
        with open("/proc/self/stat") as fh:
            # Field 22 (starttime); fields after the parenthesised command name start at 3.
            out["writer_start"] = int(fh.read().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        pass
    return out


# Writers with a timer thread: their locks are taken around a fork, so a child never starts
# with HDF5 in the middle of a flush.
_LIVE: "weakref.WeakSet[EpisodeWriter]" = weakref.WeakSet()


def _before_fork() -> None:
    for w in list(_LIVE):
        w._lock.acquire()


def _after_fork() -> None:
    for w in list(_LIVE):
        try:
            w._lock.release()
        except RuntimeError:
            pass


if hasattr(os, "register_at_fork"):
    os.register_at_fork(before=_before_fork, after_in_parent=_after_fork, after_in_child=_after_fork)


def place(a: np.ndarray, positions: Sequence[int], n: int) -> np.ndarray:
    """[..., k, k] -> [..., n, n]: row and column i of `a` go to positions[i]; zeros elsewhere."""
    k = a.shape[-1]
    if a.shape[-2] != k or len(positions) != k:
        raise ValueError(f"{len(positions)} positions for a [..., {a.shape[-2]}, {k}] map")
    out = np.zeros(a.shape[:-2] + (n, n), dtype=a.dtype)
    idx = np.asarray(positions, dtype=np.int64)
    out[..., idx[:, None], idx[None, :]] = a
    return out


def token_mask(positions: Optional[Sequence[int]], n: int) -> np.ndarray:
    """uint8 [n]: 1 where this step has a token."""
    m = np.zeros(n, dtype=np.uint8)
    m[np.arange(n) if positions is None else np.asarray(positions, dtype=np.int64)] = 1
    return m


def _stack_padded(arrs: List[np.ndarray]) -> np.ndarray:
    """np.stack, zero-padding each array to the largest extent along every axis (the steps of a
    `VARSHAPE_PREFIX` dataset)."""
    shapes = {a.shape for a in arrs}
    if len(shapes) == 1:
        return np.stack(arrs)
    big = tuple(max(s[i] for s in shapes) for i in range(arrs[0].ndim))
    out = np.zeros((len(arrs),) + big, dtype=arrs[0].dtype)
    for i, a in enumerate(arrs):
        out[(i,) + tuple(slice(0, x) for x in a.shape)] = a
    return out


# A step's dataset larger than this is chunked a layer (its first axis) at a time, one step per
# chunk along T all the same (FORMAT.md): a π0 step's attention, 18 x 8 x 867 x 867 float16, is
# 217 MB, a chunk of 12 MB a layer; readers decode the layers in parallel.
BIG_STEP_BYTES = 16 << 20


def step_chunks(shape: Sequence[int], itemsize: int) -> tuple:
    """The chunk shape of a per-step dataset whose step has `shape`: the whole step, or one
    entry of its first axis (a layer) where the step is larger than `BIG_STEP_BYTES`."""
    shape = tuple(max(1, int(x)) for x in shape)
    size = itemsize
    for x in shape:
        size *= x
    if len(shape) >= 2 and size > BIG_STEP_BYTES:
        return (1, 1) + shape[1:]
    return (1,) + shape


def _sum_squares(a: np.ndarray) -> tuple:
    """(sum of the squares of `a`'s entries, in float64; their count), a layer (first axis) at
    a time where `a` is large, so a π0 step's gradient needs no float64 copy of itself."""
    a = np.asarray(a)
    if a.ndim < 2 or a.size * 8 <= BIG_STEP_BYTES:
        return float(np.square(a.astype(np.float64)).sum()), int(a.size)
    s2 = 0.0
    for part in a:
        x = np.asarray(part, dtype=np.float64).ravel()
        s2 += float(x @ x)
    return s2, int(a.size)


def kept_axis_datasets(f) -> List[str]:
    """The paths of a file's datasets along the kept steps (FORMAT.md `steps/kept`): `steps/kept`
    and the attention and gradient tensors, in a file that has `steps/kept`; none otherwise."""
    if "steps/kept" not in f:
        return []
    out = ["steps/kept"]
    steps = f["steps"]
    if "attn" in steps:
        out += [f"steps/attn/{k}" for k in steps["attn"] if k in _ATTN_KINDS]
    if "grad" in steps:
        for t in steps["grad"]:
            node = steps["grad"][t]
            if hasattr(node, "keys"):
                out += [f"steps/grad/{t}/{k}" for k in node if k in _ATTN_KINDS]
    return out


def per_step_datasets(f) -> List[Any]:
    """The [T, ...] datasets of an open episode file (h5py): under /steps (but /steps/inputs'
    attrs-only groups) and /frames."""
    import h5py

    along_k = {"/" + p for p in kept_axis_datasets(f)}
    out: List[Any] = []
    for top in ("steps", "frames"):
        if top in f:
            f[top].visititems(lambda _, o: out.append(o) if isinstance(o, h5py.Dataset) and o.ndim > 0
                              and o.name not in along_k else None)
    return out


def readable_steps(f) -> int:
    """How many steps an episode file holds whole (h5py, open): the first T steps for which
    every per-step dataset has stored the chunk of the step's first element (and, for a step of
    several chunks, of its last). Datasets along the kept steps (`steps/kept`) are not per-step:
    `readable_kept` counts them. A file whose writer
    closed it holds them all; one whose writer was killed, or whose disk filled up, may have a
    dataset extended past its last stored chunk (which reads as zeros, the fill value).
    FORMAT.md, "Recordings that stopped"."""
    sets = per_step_datasets(f)
    if not sets:
        return 0
    t = min(ds.shape[0] for ds in sets)
    for ds in sets:
        if ds.chunks is None or any(x == 0 for x in ds.shape[1:]):
            continue
        per_step = 1
        for n, c in zip(ds.shape[1:], ds.chunks[1:]):
            per_step *= -(-n // c)
        if per_step == 1 and ds.chunks[0] == 1 and ds.id.get_num_chunks() >= ds.shape[0]:
            continue  # a chunk per step, all stored
        t = _first_unstored(ds, t)
    return t


def _step_corners(ds) -> List[tuple]:
    """The chunk coordinates within one step of `ds` that say it is stored: the chunk of the
    step's first element and, for a step of several chunks (a layer each), of its last chunk
    (HDF5 writes a step's chunks in order)."""
    first = (0,) * (ds.ndim - 1)
    last = tuple(((n - 1) // c) * c for n, c in zip(ds.shape[1:], ds.chunks[1:]))
    return [first] if last == first else [first, last]


def _first_unstored(ds, t: int) -> int:
    corners = _step_corners(ds)
    for k in range(t):
        if any(ds.id.get_chunk_info_by_coord((k,) + c).byte_offset is None for c in corners):
            return k
    return t


def readable_kept(f, t: Optional[int] = None) -> int:
    """How many entries along the kept steps (`steps/kept`) an episode file holds whole, among
    its first `t` readable steps (default `readable_steps(f)`): the first K whose step is below
    t and whose tensors' chunks are stored. 0 in a file without `steps/kept`."""
    paths = kept_axis_datasets(f)
    if not paths:
        return 0
    t = readable_steps(f) if t is None else t
    kept = f["steps/kept"]
    k = min(f[p].shape[0] for p in paths)
    idx = kept[:k] if k else np.zeros(0, dtype=np.int64)
    k = int(np.searchsorted(idx, t)) if k else 0
    for p in paths:
        ds = f[p]
        if ds.chunks is not None and all(x > 0 for x in ds.shape[1:]):
            k = min(k, _first_unstored(ds, k))
    return k


def _hdf5_library(probe: int):
    """The HDF5 library h5py runs on (ctypes), or None where it cannot be found: of the HDF5
    libraries the process has loaded (another package may bring its own), the one to which
    `probe`, an identifier h5py made, is valid."""
    import ctypes
    import re

    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "/" in line}
    except OSError:
        return None
    for p in sorted(paths):
        if not re.match(r"libhdf5(_serial|_openmpi|_mpich)?([-.]|$)", os.path.basename(p)):
            continue
        try:
            lib = ctypes.CDLL(p)
            lib.H5Iis_valid.argtypes = [ctypes.c_int64]
            lib.H5Iis_valid.restype = ctypes.c_int
            if lib.H5Iis_valid(probe) > 0:
                return lib
        except (OSError, AttributeError):
            continue
    return None


def mark_stopped(path: str | os.PathLike, reason: str) -> int:
    """Marks an HDF5 episode whose writer died without closing it (killed: its worker process
    gone) as stopped, with `reason` (`stopped`; `last_step`, the last readable step), so every
    reader says why. The marking is made on a copy, checked (the same steps, the last one
    equal), then put in place of the file: a marking that fails leaves the file as it was.
    HDF5 refuses to open such a file for writing (its superblock says a writer has it); the copy
    is opened as `h5clear -s --increment=0` does (the file access property `clear_status_flags`,
    then the end of the file's space set to its length). Returns the
    steps the file holds; raises OSError (the file unchanged) where it cannot mark it."""
    import ctypes
    import shutil

    import h5py

    path = os.fspath(path)
    with h5py.File(path, "r", swmr=True) as f:
        n = readable_steps(f)
        if f["meta"].attrs.get("complete", False) or "stopped" in f["meta"].attrs:
            return n
        last = {d.name: d[n - 1] for d in per_step_datasets(f)} if n else {}
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    lib = _hdf5_library(fapl.id)
    if lib is None:
        raise OSError(f"{path}: cannot find the HDF5 library to mark the file")
    tmp = path + ".marking"
    try:
        shutil.copyfile(path, tmp)
        fapl.set_libver_bounds(h5py.h5f.LIBVER_V110, h5py.h5f.LIBVER_LATEST)
        clear = ctypes.c_uint32(1)  # (an hbool_t of 1 or 4 bytes reads it as true)
        lib.H5Pset.argtypes = [ctypes.c_int64, ctypes.c_char_p, ctypes.c_void_p]
        lib.H5Pset.restype = ctypes.c_int
        if lib.H5Pset(fapl.id, b"clear_status_flags", ctypes.byref(clear)) < 0:
            raise OSError(f"{path}: HDF5 has no clear_status_flags property")
        fid = h5py.h5f.open(os.fsencode(tmp), h5py.h5f.ACC_RDWR, fapl=fapl)
        # A SWMR writer's superblock may name an end of file short of what its flushed metadata
        # points to (the file is longer); HDF5 would cut the file there at the close. The end is
        # set to the file's length first, as `h5clear --increment=0` does.
        lib.H5Fincrement_filesize.argtypes = [ctypes.c_int64, ctypes.c_uint64]
        lib.H5Fincrement_filesize.restype = ctypes.c_int
        if lib.H5Fincrement_filesize(fid.id, 0) < 0:
            fid.close()
            raise OSError(f"{path}: HDF5 could not set the file's end")
        with h5py.File(fid) as f:
            f["meta"].attrs["stopped"] = str(reason)
            if n:
                f["meta"].attrs["last_step"] = np.int64(n - 1)
        with h5py.File(tmp, "r") as f:
            if readable_steps(f) != n or any(not np.array_equal(f[k][n - 1], v) for k, v in last.items()):
                raise OSError(f"{path}: the marked copy does not hold the same steps")
        os.replace(tmp, path)
    except Exception as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if isinstance(e, OSError):
            raise
        raise OSError(f"{path}: marking it stopped failed: {_why(e)}") from e
    return n


class Tokens:
    """The /tokens group: labels and, optionally, modality, camera, readout, mask, step offsets,
    patches (and the patch grid) and chunk indices (the position of each action token in a
    predicted chunk, -1 for the others); for an encoder-decoder model, `decoder` = {"label": [Q
    labels], "readout": q} describes its Q decoder queries (`/tokens/decoder`, FORMAT.md)."""

    def __init__(
        self,
        label: Sequence[str],
        modality: Optional[Sequence[str]] = None,
        camera: Optional[Sequence[str]] = None,
        readout: Optional[int] = None,
        mask: Optional[str] = None,
        step_offset: Optional[Sequence[int]] = None,
        patch: Optional[Sequence[Sequence[int]]] = None,
        patch_grid: Optional[Sequence[int]] = None,
        decoder: Optional[Mapping[str, Any]] = None,
        chunk_index: Optional[Sequence[int]] = None,
    ):
        self.label = [str(x) for x in label]
        n = len(self.label)
        if n == 0:
            raise FormatError("tokens: `label` is empty; a sequence needs at least one token")
        self.modality = None if modality is None else [str(x) for x in modality]
        self.camera = None if camera is None else [str(x) for x in camera]
        for name, col in (("modality", self.modality), ("camera", self.camera)):
            if col is not None and len(col) != n:
                raise FormatError(f"tokens: `{name}` has {len(col)} entries, `label` has {n}")
        if self.modality is not None:
            bad = [m for m in self.modality if m not in MODALITIES]
            if bad:
                raise FormatError(f"tokens: modality {bad!r} is not one of {MODALITIES}")
        self.readout = n - 1 if readout is None else int(readout)
        if not 0 <= self.readout < n:
            raise FormatError(f"tokens: readout {self.readout} is outside 0..{n - 1}")
        if mask is not None and mask not in ("causal", "none"):
            raise FormatError(f"tokens: mask must be 'causal' or 'none', not {mask!r}")
        self.mask = mask
        self.step_offset = None if step_offset is None else [int(x) for x in step_offset]
        self.patch = None if patch is None else np.asarray(patch, dtype=np.int64).reshape(n, 2)
        self.patch_grid = None if patch_grid is None else [int(x) for x in patch_grid]
        self.decoder: Optional[Dict[str, Any]] = None
        if decoder is not None:
            unknown = sorted(set(decoder) - {"label", "readout"})
            if unknown or "label" not in decoder:
                raise FormatError(f"tokens: decoder takes 'label' (and 'readout'), got {sorted(decoder)}")
            dl = [str(x) for x in decoder["label"]]
            if not dl:
                raise FormatError("tokens: decoder `label` is empty")
            dr = int(decoder.get("readout", 0))
            if not 0 <= dr < len(dl):
                raise FormatError(f"tokens: decoder readout {dr} is outside 0..{len(dl) - 1}")
            self.decoder = {"label": dl, "readout": dr}
        self.chunk_index = None
        if chunk_index is not None:
            ci = np.asarray(chunk_index, dtype=np.int64).reshape(-1)
            if ci.shape != (n,):
                raise FormatError(f"tokens: `chunk_index` has {ci.size} entries, `label` has {n}")
            if (ci < -1).any():
                raise FormatError("tokens: `chunk_index` holds -1 (not an action of the chunk) or positions >= 0")
            self.chunk_index = ci

    def __len__(self) -> int:
        return len(self.label)

    def as_tree(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {"label": list(self.label), "readout": self.readout}
        if self.modality is not None:
            out["modality"] = list(self.modality)
        if self.camera is not None:
            out["camera"] = list(self.camera)
        if self.mask is not None:
            out["mask"] = self.mask
        if self.step_offset is not None:
            out["step_offset"] = np.asarray(self.step_offset, dtype=np.int64)
        if self.patch is not None:
            out["patch"] = self.patch
        if self.patch_grid is not None:
            out["patch_grid"] = np.asarray(self.patch_grid, dtype=np.int64)
        if self.decoder is not None:
            out["decoder"] = {"label": list(self.decoder["label"]), "readout": self.decoder["readout"]}
        if self.chunk_index is not None:
            out["chunk_index"] = self.chunk_index
        return out


def _as_tokens(tokens: Any) -> Tokens:
    if isinstance(tokens, Tokens):
        return tokens
    if isinstance(tokens, Mapping):
        return Tokens(**tokens)
    return Tokens(label=list(tokens))


def _meta_value(key: str, v: Any):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    if isinstance(v, str):
        return v
    if v is None:
        return None
    raise FormatError(f"meta: `{key}` is a {type(v).__name__}; /meta holds strings and numbers")


class EpisodeWriter:
    """Writes one episode file.

    Parameters
    ----------
    path: the file to write (".pkl"/".pickle" picks the pickle format unless `kind` says).
    tokens: `Tokens`, a dict of its arguments, or a list of labels.
    meta: /meta attrs (str, int, float or bool).
    targets: the target names in viewer order, with `descriptions` for each.
    frames_origin: `upper` or `lower` per camera (a str applies to all cameras).
    names: column names per series, e.g. {"proprio": [...], "action": [...]}.
    attn_dtype: float dtype for attention and gradients (float32 by default).
    token_mask: steps may have fewer tokens than `tokens` lays out (history that fills up), or
        some of them are padding (π0's empty cameras and padded prompt): `append` takes each
        step's `positions` (its attention is [L, H, k, k] and is written there, zeros elsewhere)
        or its `mask` ([N], 0 = padding, the attention [L, H, N, N] as it is), and writes
        `steps/token_mask`.
    reduced: (HDF5) the file holds reduced steps (FORMAT.md `steps/reduced`): `append` takes each
        step's reduced datasets (`reduced=`, paths under `steps/reduced/`), and the step's
        attention and gradients are written only where `keep_full` says so (`append(keep=True)`),
        into datasets along the kept steps (`steps/kept`). The attrs of `steps/reduced` and of
        its datasets are given with `set_attrs` before the first step.
    keep_full: (with `reduced`) some steps keep their full tensors: `steps/kept` and the
        `attn/<kind>`, `grad/<target>/<kind>` datasets of K entries are made (empty until a step
        is kept). False: the file holds no attention tensor at all.
    kept_compression: the filter of the kept full tensors: "gzip" (at `compression_level`),
        "lzf" (h5py's, several times faster to write), or None.
    durable: (HDF5) write the file under `path` from the start in SWMR mode, readable and
        consistent after every flush (the module's docstring); False: write `path + ".part"`
        and rename it at `close`, nothing readable before (and a killed process leaves nothing
        readable; an exception still keeps the steps, as `stop` says).
    flush_interval: (durable HDF5) seconds between flushes, at step boundaries: after a step,
        when this long has passed since the last flush (0: after every step). A step left
        unflushed this long (the next one is slow) is flushed by a timer. What a kill loses is
        at most the steps of the last interval.
    fsync: (durable HDF5) also ask the OS to put each flush on the disk (`os.fsync`): what a
        power loss or a kernel crash would otherwise lose, and what a reader on another machine
        of a network file system sees sooner. Off by default: a killed process loses nothing
        the OS was given.

    After `close`, `warnings` holds {target: message} for the targets `checks` found degenerate
    (also written as attr `warning` on /steps/grad/<target>, and raised as `TargetWarning`).
    A write that fails (a full disk) raises `WriteError`, naming the file and the steps it keeps.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        tokens: Any,
        meta: Optional[Mapping[str, Any]] = None,
        targets: Sequence[str] = (),
        descriptions: Optional[Mapping[str, str]] = None,
        frames_origin: Any = "upper",
        names: Optional[Mapping[str, Sequence[str]]] = None,
        kind: Optional[str] = None,
        attn_dtype: Any = np.float32,
        compression_level: int = 4,
        token_mask: bool = False,
        durable: bool = True,
        flush_interval: float = 1.0,
        fsync: bool = False,
        reduced: bool = False,
        keep_full: bool = False,
        kept_compression: Optional[str] = "gzip",
    ):
        self.path = os.fspath(path)
        if kind is None:
            kind = "pickle" if self.path.endswith((".pkl", ".pickle")) else "hdf5"
        if kind not in ("hdf5", "pickle"):
            raise FormatError(f"kind must be 'hdf5' or 'pickle', not {kind!r}")
        self.kind = kind
        self.tokens = _as_tokens(tokens)
        self.meta = {k: _meta_value(k, v) for k, v in (meta or {}).items()}
        self.meta = {k: v for k, v in self.meta.items() if v is not None}
        for k in _STATUS_KEYS:
            if k in self.meta:
                raise FormatError(f"meta: `{k}` is the writer's (whether the recording finished)")
        self.targets = list(targets)
        if len(set(self.targets)) != len(self.targets):
            raise FormatError(f"targets: duplicate names in {self.targets}")
        for t in self.targets:
            if not t or "/" in t:
                raise FormatError(f"target name {t!r} must be non-empty and contain no '/'")
        self.descriptions = dict(descriptions or {})
        self.frames_origin = frames_origin
        self.names = {k: [str(x) for x in v] for k, v in (names or {}).items()}
        self.attn_dtype = np.dtype(attn_dtype)
        self.compression_level = compression_level
        self.token_mask = bool(token_mask)
        self.reduced = bool(reduced)
        self.keep_full = bool(keep_full)
        if self.keep_full and not self.reduced:
            raise FormatError("keep_full is for reduced files (reduced=True); a file of full tensors keeps every step")
        if self.reduced and kind != "hdf5":
            raise FormatError(f"{self.path}: reduced steps are written to HDF5 files only (a pickle is written whole "
                              "at the end, and a π0-size episode does not fit in memory)")
        if kept_compression not in ("gzip", "lzf", None):
            raise FormatError(f"kept_compression must be 'gzip', 'lzf' or None, not {kept_compression!r}")
        self.kept_compression = kept_compression
        self.kept = 0  # steps whose full tensors are stored (reduced files)
        self._kept_ds: Dict[str, Any] = {}
        if flush_interval is None or not flush_interval >= 0:
            raise FormatError(f"flush_interval must be a number of seconds >= 0, not {flush_interval!r}")
        self.flush_interval = float(flush_interval)
        self.durable = bool(durable) and kind == "hdf5"
        self.fsync = bool(fsync)
        self.warnings: Dict[str, str] = {}
        self._values: Dict[str, List[float]] = {t: [] for t in self.targets}
        self._rms: Dict[str, List[float]] = {t: [] for t in self.targets}  # each step's gradient RMS
        self.steps = 0
        # Steps on disk as of the last flush (durable HDF5), and when that was.
        self.flushed = 0
        self._flushed_at = 0.0
        self._keys: Optional[tuple] = None
        self._shapes: Dict[str, tuple] = {}
        self._attrs: Dict[str, Dict[str, Any]] = {}
        # Attrs of datasets given after the first step of a durable file: written after its SWMR
        # session (`set_attrs`), path -> attrs. And the /meta attrs as written with the header.
        self._late: Dict[str, Dict[str, Any]] = {}
        self._meta_written: Dict[str, Any] = {}
        self._closed = False
        self._failed: Optional[WriteError] = None
        self._swmr = False
        self._lock = threading.RLock()
        self._timer: Optional[threading.Thread] = None
        self._wake = threading.Event()
        if self.kind == "hdf5":
            import h5py

            self._h5py = h5py
            self._ds: Dict[str, Any] = {}
            # Written as `<path>.part` until its first step is on disk (durable: then renamed, and
            # from then on the file under `path` always opens with a step or more; else at the end).
            self._tmp = self.path + ".part"
            try:
                self._f = h5py.File(self._tmp, "w", libver=LIBVER) if self.durable else h5py.File(self._tmp, "w")
            except _IO_ERRORS as e:
                raise WriteError(f"{self.path}: cannot create the episode file: {_why(e)}", _errno_of(e)) from e
            if self.durable:
                try:
                    self._write_header(self._f)
                    self._f.flush()
                except _IO_ERRORS as e:
                    self._close_quietly()
                    os.remove(self._tmp)
                    raise WriteError(f"{self.path}: cannot write the episode file: {_why(e)}", _errno_of(e)) from e
        else:
            self._rows: List[Dict[str, np.ndarray]] = []

    # ---- one step -------------------------------------------------------------------------

    def append(
        self,
        attn: Optional[Mapping[str, np.ndarray]],
        grad: Optional[Mapping[str, Mapping[str, np.ndarray]]],
        series: Optional[Mapping[str, Any]] = None,
        frames: Optional[Mapping[str, np.ndarray]] = None,
        t: Optional[int] = None,
        targets: Optional[Mapping[str, float]] = None,
        positions: Optional[Sequence[int]] = None,
        extra: Optional[Mapping[str, np.ndarray]] = None,
        reduced: Optional[Mapping[str, np.ndarray]] = None,
        keep: bool = False,
        mask: Any = None,
        grad_rms: Optional[Mapping[str, float]] = None,
    ) -> None:
        """One step. `attn` = {"self": [L, H, N, N]} (or encoder/decoder/cross);
        `grad` = {target: {"self": [L, H, N, N]}}; `series` = {"proprio": [P], "action": [A],
        "action_chunk": [K, A], "action_features": [D], "reward": x, "success": b, ...};
        `frames` = {camera: uint8 [H, W, 3] or [H, W]}; `targets` = {target: its value at this
        step} (-> steps/target/<name>); `positions` (with `token_mask=True`): where this step's
        k tokens sit among the N, its attention and gradients being [L, H, k, k]; `mask` (with
        `token_mask=True`, instead of `positions`): [N], 0 where the token is padding.

        A reduced file (`reduced=True`): `reduced` = {path under steps/reduced/: this step's
        array}; `keep` = whether the step's full tensors (`attn`, `grad`, given then) are stored;
        otherwise `attn` and `grad` may be None, and `grad_rms` = {target: the RMS of the
        step's gradient entries} says what `steps/grad/<target>/rms` holds (computed from `grad`
        when it is given)."""
        if self._closed:
            raise FormatError(f"{self.path}: the episode is closed")
        n = len(self.tokens)
        if positions is not None and not self.token_mask:
            raise FormatError(f"step {self.steps}: positions given, but the writer was made without token_mask=True")
        if mask is not None and not self.token_mask:
            raise FormatError(f"step {self.steps}: mask given, but the writer was made without token_mask=True")
        if mask is not None and positions is not None:
            raise FormatError(f"step {self.steps}: positions and mask given; a step has one or the other")
        if positions is not None and (len(positions) == 0 or min(positions) < 0 or max(positions) >= n):
            raise FormatError(f"step {self.steps}: positions {list(positions)} outside the {n} tokens 0..{n - 1}")
        if self.reduced:
            if reduced is None:
                raise FormatError(f"step {self.steps}: a reduced file needs each step's reduced datasets (reduced=)")
            if keep and not self.keep_full:
                raise FormatError(f"step {self.steps}: keep=True, but the writer was made without keep_full=True")
            if keep and (attn is None or grad is None):
                raise FormatError(f"step {self.steps}: keep=True needs the step's attn and grad")
        elif reduced is not None or keep:
            raise FormatError(f"step {self.steps}: reduced datasets given, but the writer was made without reduced=True")
        elif attn is None or grad is None:
            raise FormatError(f"step {self.steps}: attn and grad are needed (a file of full tensors)")
        attn = dict(attn or {})
        grad = dict(grad or {}) if grad is not None else None
        if self.token_mask and attn and set(attn) != {"self"}:
            raise FormatError(f"token_mask is for single-stream attention (attn/self), not {sorted(attn)}")
        if self.reduced and attn and set(attn) != {"self"}:
            raise FormatError(f"reduced files are of single-stream attention (attn/self), not {sorted(attn)}")

        def placed(a):
            a = np.asarray(a, dtype=self.attn_dtype)
            return a if positions is None else place(a, positions, n)

        row: Dict[str, np.ndarray] = {}
        full: Dict[str, np.ndarray] = {}  # the step's attention and gradients, as stored
        for kind, a in attn.items():
            if kind not in _ATTN_KINDS:
                raise FormatError(f"attn: unknown kind {kind!r}, expected one of {_ATTN_KINDS}")
            full[f"steps/attn/{kind}"] = placed(a)
        if grad is not None:
            if set(grad) != set(self.targets):
                raise FormatError(
                    f"step {self.steps}: gradients for targets {sorted(grad)}, the episode declares {self.targets}"
                )
            for target, g in grad.items():
                if set(g) != set(attn):
                    raise FormatError(
                        f"step {self.steps}: grad/{target} has {sorted(g)}, attn has {sorted(attn)}"
                    )
                for kind, a in g.items():
                    full[f"steps/grad/{target}/{kind}"] = placed(a)
        if not self.reduced:
            row.update(full)
        else:
            for k, v in reduced.items():
                parts = str(k).split("/")
                if "" in parts:
                    raise FormatError(f"reduced dataset {k!r}: expected a path under steps/reduced/")
                arr = np.asarray(v)
                if arr.dtype.kind != "f":
                    raise FormatError(f"reduced dataset {k!r}: dtype {arr.dtype} is not a float type")
                row[f"steps/reduced/{k}"] = arr
            if full:
                self._check_full(full)
        if self.token_mask:
            if mask is not None:
                m = np.asarray(mask)
                if m.shape != (n,) or m.dtype.kind not in "biu":
                    raise FormatError(f"step {self.steps}: mask of shape {m.shape} and dtype {m.dtype}, expected "
                                      f"[{n}] bool or integer (0 = padding)")
                row["steps/token_mask"] = (m != 0).astype(np.uint8)
            else:
                row["steps/token_mask"] = token_mask(positions, n)
        if targets is not None:
            if set(targets) != set(self.targets):
                raise FormatError(
                    f"step {self.steps}: values for targets {sorted(targets)}, the episode declares {self.targets}"
                )
            for target, v in targets.items():
                row[f"steps/target/{target}"] = np.asarray(float(v), dtype=np.float32)
        for name, v in (series or {}).items():
            if v is None:
                continue
            if name in ("attn", "grad", "relevancy", "target", "token_mask", "reduced", "kept") + EXTRA_GROUPS or (
                    "/" in name and not name.startswith("relevancy/")):
                raise FormatError(f"series name {name!r} is reserved or not a plain name")
            if name == "success":
                arr = np.asarray(bool(np.asarray(v).item()), dtype=np.uint8)
            elif name in ("n_tokens", "t"):
                arr = np.asarray(v, dtype=np.int64)
            else:
                arr = np.asarray(v)
                if arr.dtype == np.bool_:
                    arr = arr.astype(np.uint8)
                elif arr.dtype.kind == "f" and arr.dtype != np.float16:
                    arr = arr.astype(np.float32)
                elif arr.dtype.kind not in "biuf":
                    raise FormatError(f"series {name!r}: dtype {arr.dtype} is not numeric")
            row[f"steps/{name}"] = arr
        for cam, img in (frames or {}).items():
            img = np.asarray(img)
            if img.dtype != np.uint8:
                raise FormatError(f"frames/{cam}: dtype {img.dtype}, expected uint8")
            if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
                raise FormatError(f"frames/{cam}: shape {img.shape}, expected [H, W, 3] or [H, W]")
            row[f"frames/{cam}"] = img
        for k, v in (extra or {}).items():
            parts = k.split("/")
            if len(parts) < 3 or parts[0] != "steps" or parts[1] not in EXTRA_GROUPS or "" in parts:
                raise FormatError(f"extra dataset {k!r}: expected steps/<{'|'.join(EXTRA_GROUPS)}>/<name>...")
            if k in row:
                raise FormatError(f"extra dataset {k!r} is written already")
            arr = np.asarray(v)
            if arr.dtype.kind not in "biuf":
                raise FormatError(f"extra dataset {k!r}: dtype {arr.dtype} is not numeric")
            row[k] = arr
        row["steps/t"] = np.asarray(self.steps if t is None else int(t), dtype=np.int64)
        # Each target's gradient RMS over this step's entries, written per step: the faint check
        # is made on it (and the constant check on the stored target values), so a reader redoes
        # both on a file whose writer never closed it, with the same numbers.
        rms: Dict[str, float] = {}
        for target in self.targets:
            if grad_rms is not None and target in grad_rms:
                rms[target] = float(grad_rms[target])
            elif grad is not None:
                s2, n_ = 0.0, 0
                for kind in attn:
                    s2_, m_ = _sum_squares(full[f"steps/grad/{target}/{kind}"])
                    s2 += s2_
                    n_ += m_
                rms[target] = (s2 / n_) ** 0.5 if n_ else 0.0
            else:
                raise FormatError(f"step {self.steps}: no gradient of target {target!r} and no grad_rms for it")
            row[f"steps/grad/{target}/rms"] = np.asarray(rms[target], dtype=np.float64)
        self._check_row(row)
        if self.kind == "hdf5":
            with self._lock:
                self._write_row(row, full if keep else None)
        else:
            self._rows.append(row)
        for target in self.targets:
            if targets is not None:
                self._values[target].append(float(row[f"steps/target/{target}"]))
            self._rms[target].append(rms[target])
        self.steps += 1
        if keep:
            self.kept += 1
        if self.durable:
            self._maybe_flush()

    def _full_shape(self) -> tuple:
        """(L, H, N) and the type of a reduced file's full tensors: the `steps/reduced` attrs."""
        a = self._attrs.get("steps/reduced", {})
        try:
            shape = (int(a["layers"]), int(a["heads"]), int(a["tokens"]))
            dtype = np.dtype(str(a["dtype"]))
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(f"{self.path}: the attrs of steps/reduced (layers, heads, tokens, dtype) are set before "
                              f"the first step of a reduced file (set_attrs): {e!r} missing") from e
        return shape, dtype

    def _check_full(self, full: Dict[str, np.ndarray]) -> None:
        """A reduced file's full tensors have the shape and type its steps/reduced attrs say."""
        (l, h, n), dtype = self._full_shape()
        for k, v in full.items():
            if v.shape != (l, h, n, n):
                raise FormatError(f"step {self.steps}: {k} has shape {v.shape}; steps/reduced says [L, H, N, N] = "
                                  f"{[l, h, n, n]}")
            if v.dtype != dtype:
                raise FormatError(f"step {self.steps}: {k} is {v.dtype}; steps/reduced says the tensors are {dtype} "
                                  "(the writer's attn_dtype must be the same)")

    def _check_row(self, row: Dict[str, np.ndarray]) -> None:
        keys = tuple(sorted(row))
        if self._keys is None:
            self._keys = keys
            self._shapes = {k: v.shape for k, v in row.items()}
            n = len(self.tokens)
            for k, v in row.items():
                if k.endswith("/self") and v.shape[-2:] != (n, n):
                    raise FormatError(f"{k}: per-step shape {v.shape}, expected [L, H, {n}, {n}] for {n} tokens")
                if k.endswith("/encoder") and v.shape[-1] != n:
                    raise FormatError(f"{k}: per-step shape {v.shape}, expected [Le, H, {n}, {n}]")
                if k.endswith(("/decoder", "/cross")):
                    dec = self.tokens.decoder
                    if dec is None:
                        raise FormatError(f"{k}: an encoder-decoder step needs the decoder queries' labels "
                                          "(tokens decoder={'label': [...], 'readout': q})")
                    q = len(dec["label"])
                    want = (q, q) if k.endswith("/decoder") else (q, n)
                    if v.shape[-2:] != want:
                        raise FormatError(f"{k}: per-step shape {v.shape}, expected [Ld, H, {want[0]}, {want[1]}] "
                                          f"for {q} decoder queries and {n} tokens")
            for name, cols in self.names.items():
                v = row.get(f"steps/{name}")
                width = 1 if v is None or v.ndim == 0 else v.shape[0]
                if v is not None and len(cols) != width:
                    raise FormatError(f"steps/{name}: {len(cols)} names for {width} columns")
            for k in row:
                if k.startswith("frames/"):
                    self._origin(k.split("/", 1)[1])
            return
        if keys != self._keys:
            missing = sorted(set(self._keys) - set(keys))
            extra = sorted(set(keys) - set(self._keys))
            raise FormatError(
                f"step {self.steps}: every step must carry the same datasets; missing {missing}, new {extra}"
            )
        for k, v in row.items():
            if k.startswith(VARSHAPE_PREFIX) and v.ndim == len(self._shapes[k]):
                continue
            if v.shape != self._shapes[k]:
                raise FormatError(
                    f"step {self.steps}: {k} has per-step shape {v.shape}, earlier steps {self._shapes[k]}"
                )

    def _write_row(self, row: Dict[str, np.ndarray], full: Optional[Dict[str, np.ndarray]] = None) -> None:
        if self._failed is not None:
            raise self._failed
        try:
            if not self._ds:
                self._create(row)
            if full is not None:
                # A kept step's full tensors first: where the step is readable (its per-step
                # datasets stored), so is its entry along the kept steps.
                k_ = self.kept
                for k, v in full.items():
                    ds = self._kept_ds[k]
                    ds.resize(k_ + 1, axis=0)
                    ds[k_] = v
                ds = self._kept_ds["steps/kept"]
                ds.resize(k_ + 1, axis=0)
                ds[k_] = self.steps
            for k, v in row.items():
                ds = self._ds[k]
                if k.startswith(VARSHAPE_PREFIX) and v.ndim > 0:
                    grown = tuple(max(a, b) for a, b in zip(ds.shape[1:], v.shape))
                    ds.resize((self.steps + 1,) + grown)
                    ds[(self.steps,) + tuple(slice(0, x) for x in v.shape)] = v
                else:
                    ds.resize(self.steps + 1, axis=0)
                    ds[self.steps] = v
            if self.durable and not self._swmr:
                # Every dataset exists: from here on the file is only extended (SWMR), and
                # readers may open it while it grows.
                self._f.swmr_mode = True
                self._swmr = True
        except _IO_ERRORS as e:
            raise self._fail(e, f"writing step {self.steps}") from e

    def _create(self, row: Dict[str, np.ndarray]) -> None:
        """The datasets of every per-step key (the first row), and what is known of them up front."""
        f = self._f
        for k, v in row.items():
            var = k.startswith(VARSHAPE_PREFIX) and v.ndim > 0
            self._ds[k] = f.create_dataset(
                k,
                shape=(0,) + v.shape,
                maxshape=(None,) * (1 + v.ndim) if var else (None,) + v.shape,
                chunks=step_chunks(v.shape, v.dtype.itemsize),
                dtype=v.dtype,
                compression="gzip",
                compression_opts=self.compression_level,
                shuffle=True,
            )
        if self.keep_full:
            # Along the kept steps (FORMAT.md `steps/kept`): made with the first step, so that a
            # durable (SWMR) file has them from its start; empty until a step is kept.
            (l, h, n), dtype = self._full_shape()
            shape = (l, h, n, n)
            filt: Dict[str, Any] = {}
            if self.kept_compression == "gzip":
                filt = dict(compression="gzip", compression_opts=self.compression_level, shuffle=True)
            elif self.kept_compression == "lzf":
                filt = dict(compression="lzf", shuffle=True)
            names = ["steps/attn/self"] + [f"steps/grad/{t}/self" for t in self.targets]
            for k in names:
                self._kept_ds[k] = f.create_dataset(k, shape=(0,) + shape, maxshape=(None,) + shape,
                                                    chunks=step_chunks(shape, dtype.itemsize), dtype=dtype, **filt)
            self._kept_ds["steps/kept"] = f.create_dataset("steps/kept", shape=(0,), maxshape=(None,), chunks=(1,),
                                                           dtype=np.int64)
        if self.durable:
            self._write_statics(f)

    def _fail(self, e: BaseException, doing: str) -> WriteError:
        """The error of a failed write, kept: every later call raises it again. The file is
        closed at once (HDF5 would try the failed writes again at every call, and at exit)."""
        if self._failed is not None:
            return self._failed
        self._close_quietly()
        kept = self.flushed if self.durable else 0
        what = (f"the file keeps the {kept} step{'s' if kept != 1 else ''} flushed before, readable"
                if self.durable else "nothing of it is readable (durable=False)")
        err = WriteError(f"{self.path}: {doing} failed: {_why(e)}; {what}", _errno_of(e), kept)
        self._failed = err
        return err

    def _close_quietly(self) -> None:
        """Closes the HDF5 file after a failed write, leaving it as it is on disk. HDF5 would try
        its pending writes again at every close and at exit (where a library that cannot close a
        file crashes the process), so the file's descriptor is first pointed at a scratch file
        (unlinked, in /dev/shm where there is one): what could not be written goes there, and
        the library lets go of the file."""
        import tempfile

        f = self._f
        try:
            fd = f.id.get_vfd_handle()
            shm = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
            with tempfile.TemporaryFile(dir=shm) as scratch:
                os.dup2(scratch.fileno(), fd)
        except Exception:  # noqa: BLE001 - closing as it is, then
            pass
        self._ds = {}  # (closing each dataset flushes its chunks: after the dup2)
        try:
            # A flush that failed part way can leave HDF5 1.10's metadata cache with its skip
            # list still enabled; closing then fails ("slist already enabled?"), the file stays
            # half closed and a later close of another file crashes the process (seen 2 times in
            # 16 with a 0.2 s interval, the timer thread's flush failing). One more flush, into
            # the scratch file, ends that state (it may itself fail, saying the same); then the
            # close succeeds (0 crashes in 20).
            f.flush()
        except Exception:  # noqa: BLE001 - the write error is the one to report
            pass
        try:
            f.close()
        except Exception:  # noqa: BLE001 - the write error is the one to report
            pass

    # ---- flushing (durable HDF5) ---------------------------------------------------------------

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if self.flushed == 0 or now - self._flushed_at >= self.flush_interval:
            self.flush()
        elif self._timer is None:
            self._start_timer()

    def flush(self) -> None:
        """Puts every step appended so far on disk, consistent (durable HDF5; else nothing)."""
        if not self.durable or self._closed:
            return
        with self._lock:
            if self._failed is not None:
                raise self._failed
            if self.flushed == self.steps and self.flushed > 0:
                return
            try:
                self._f.flush()
                if self.fsync:
                    os.fsync(self._f.id.get_vfd_handle())
                if self._tmp != self.path:
                    # The first step is on disk: the file takes its name (HDF5 keeps it open).
                    os.replace(self._tmp, self.path)
                    self._tmp = self.path
            except _IO_ERRORS as e:
                raise self._fail(e, f"flushing steps {self.flushed}-{self.steps - 1}") from e
            self.flushed = self.steps
            self._flushed_at = time.monotonic()

    def _start_timer(self) -> None:
        ref = weakref.ref(self)

        def run() -> None:
            while True:
                w = ref()
                if w is None or w._closed or w._failed is not None:
                    return
                wake, interval = w._wake, w.flush_interval
                due = w._flushed_at + interval - time.monotonic()
                del w
                wake.wait(max(due, 0.05))
                w = ref()
                if w is None or w._closed or w._timer is None:
                    return
                wake.clear()
                if w.flushed < w.steps and time.monotonic() - w._flushed_at >= interval:
                    try:
                        w.flush()
                    except (OSError, FormatError):
                        return  # kept in w._failed: the next append raises it
                del w

        self._timer = threading.Thread(target=run, name=f"attnscope flush {os.path.basename(self.path)}", daemon=True)
        _LIVE.add(self)
        self._timer.start()

    def _stop_timer(self) -> None:
        _LIVE.discard(self)
        t, self._timer = self._timer, None  # None: the thread's signal to end
        if t is not None and t is not threading.current_thread():
            self._wake.set()
            t.join(timeout=5)

    def set_attrs(self, path: str, **attrs: Any) -> None:
        """Attributes to write on `path` (a group or a dataset of the file, e.g.
        "steps/spatial"): str, int, float, bool, a list of str, or a list (or 1-d array) of int.
        Given before the first step, they are written with it (durable HDF5: in every file, a
        crashed one too). Given later: at the end (not durable), or, durable HDF5, on a group at
        once, and on a dataset at the end, after the SWMR session is closed (a file that stops
        without an end lacks them). HDF5's SWMR writer cannot always add an attribute to a
        chunked dataset ("Parent entry isn't pinned or protected": when its object header must
        grow); after that failure the library can neither close the file nor exit cleanly (it
        hangs in its metadata cache's retries or crashes), so the writer never asks."""
        for k, v in attrs.items():
            if isinstance(v, np.ndarray):
                if v.dtype.kind not in "iu" or v.ndim != 1:
                    raise FormatError(f"attr {k!r} of {path}: an array attr is a 1-d integer array, not "
                                      f"{v.ndim}-d {v.dtype}")
                v = np.asarray(v, dtype=np.int64)
            elif isinstance(v, (list, tuple)) and v and all(
                    isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_)) for x in v):
                v = np.asarray(v, dtype=np.int64)
            elif isinstance(v, (list, tuple)):
                if not all(isinstance(x, str) for x in v):
                    raise FormatError(f"attr {k!r} of {path}: a list attr holds str only (or int only)")
                v = [str(x) for x in v]
            elif isinstance(v, (np.integer, np.floating, np.bool_)):
                v = v.item()
            elif not isinstance(v, (str, int, float, bool, np.ndarray)):
                raise FormatError(f"attr {k!r} of {path}: {type(v).__name__} is not str, int, float, bool, a list of "
                                  "str or of int")
            self._attrs.setdefault(path, {})[k] = v
        if self.durable and self._ds and not self._closed and self._failed is None:
            # After the first step (SWMR). A group's: written at once (a reader sees them at its
            # next open). A dataset's: after the SWMR session (the docstring).
            if path not in self._f:
                raise FormatError(f"attrs of {path}: the file has no such group or dataset, and a SWMR writer "
                                  "creates none after the first step; set them before it")
            if isinstance(self._f[path], self._h5py.Dataset):
                self._late.setdefault(path, {}).update({k: self._attrs[path][k] for k in attrs})
                return
            with self._lock:
                try:
                    self._write_attrs(self._f, {path: {k: self._attrs[path][k] for k in attrs}})
                except _IO_ERRORS as e:
                    raise self._fail(e, f"writing attrs of {path}") from e

    # ---- the end --------------------------------------------------------------------------

    def _origin(self, cam: str) -> str:
        o = self.frames_origin
        if isinstance(o, Mapping):
            o = o.get(cam, "upper")
        if o not in ("upper", "lower"):
            raise FormatError(f"frames/{cam}: origin must be 'upper' or 'lower', not {o!r}")
        return o

    def close(self) -> str:
        """Writes what is left, marks the episode complete; returns its path."""
        if self._closed:
            return self.path
        if self.steps == 0:
            self.abort()
            raise FormatError(f"{self.path}: no step was recorded; an episode needs at least one")
        self.warnings = self._check_targets()
        if self.kind == "hdf5":
            self._end_hdf5(None)
        else:
            self._closed = True
            self._close_pickle(None)
        for t, msg in self.warnings.items():
            warnings.warn(f"{self.path}: target {t!r}: {msg}", TargetWarning, stacklevel=3)
        return self.path

    def stop(self, exc: Optional[BaseException] = None, reason: Optional[str] = None) -> Optional[str]:
        """Ends an episode that did not finish (an exception in the rollout): the steps appended
        stay in the file, marked `complete = false` with `stopped` = `reason` (by default the
        exception's type, message and where it was raised) and `last_step`. Returns the path, or
        None where nothing was kept (no step was appended: the file is removed)."""
        if self._closed:
            return self.path if os.path.exists(self.path) else None
        if self.steps == 0:
            self.abort()
            return None
        why = reason if reason is not None else stopped_reason(exc) if exc is not None else "stopped"
        self.warnings = self._check_targets()
        if self.kind == "hdf5":
            self._end_hdf5(why)
        else:
            self._closed = True
            self._close_pickle(why)
        return self.path

    def _check_targets(self) -> Dict[str, str]:
        """`checks.target_warnings` on what the file stores: the float32 target values and each
        step's gradient RMS (the episode's: the root of the mean of their squares, summed in step
        order), so a reader computes the same from the file."""
        rms = {t: math.sqrt(sum(r * r for r in v) / len(v)) if v else 0.0 for t, v in self._rms.items()}
        return target_warnings({t: v for t, v in self._values.items() if v}, rms)

    def abort(self) -> None:
        """Drops what was written (nothing is left at `path`)."""
        self._closed = True
        if self.kind == "hdf5":
            self._stop_timer()
            try:
                if self._failed is None:
                    try:
                        self._ds = {}
                        self._f.close()
                    except _IO_ERRORS:
                        self._close_quietly()
            finally:
                if os.path.exists(self._tmp):
                    os.remove(self._tmp)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.stop(exc)

    def _status(self, stopped: Optional[str]) -> Dict[str, Any]:
        """The /meta attrs that say whether the recording finished."""
        if stopped is None:
            return {"complete": True}
        return {"complete": False, "stopped": stopped, "last_step": np.int64(self.steps - 1)}

    def _write_header(self, f) -> None:
        """Root attrs, /meta (with `complete`), /tokens."""
        s = self._h5py.string_dtype("utf-8")
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = np.int64(FORMAT_VERSION)
        if self.durable:
            for k, v in _process_identity().items():
                f.attrs[k] = np.int64(v) if isinstance(v, int) else v
        m = f.require_group("meta")
        for k, v in self.meta.items():
            m.attrs[k] = np.int64(v) if isinstance(v, int) and not isinstance(v, bool) else v
        self._meta_written = dict(self.meta)
        if self.durable:
            m.attrs["complete"] = False
        tok = f.create_group("tokens")
        for k, v in self.tokens.as_tree().items():
            if k in ("readout",):
                tok.attrs[k] = np.int64(v)
            elif k == "mask":
                tok.attrs[k] = v
            elif k == "patch_grid":
                tok.attrs[k] = v
            elif k == "decoder":
                dec = tok.create_group("decoder")
                dec.create_dataset("label", data=np.array(v["label"], dtype=object), dtype=s)
                dec.attrs["readout"] = np.int64(v["readout"])
            elif isinstance(v, list):
                tok.create_dataset(k, data=np.array(v, dtype=object), dtype=s)
            else:
                tok.create_dataset(k, data=v)

    def _write_statics(self, f) -> None:
        """What is known once the first step is: the targets' attrs, column names, frame origins
        and the attrs given by `set_attrs`."""
        s = self._h5py.string_dtype("utf-8")
        steps = f.require_group("steps")
        if self.targets:
            g = steps.require_group("grad")
            g.attrs["targets"] = np.array(self.targets, dtype=object).astype(s)
            for t in self.targets:
                tg = g.require_group(t)
                if t in self.descriptions:
                    tg.attrs["description"] = str(self.descriptions[t])
        for name, cols in self.names.items():
            key = f"steps/{name}"
            if key in f:
                width = f[key].shape[1] if f[key].ndim > 1 else 1
                if len(cols) != width:
                    raise FormatError(f"{key}: {len(cols)} names for {width} columns")
                f[key].attrs["names"] = np.array(cols, dtype=object).astype(s)
        if "frames" in f:
            for cam in f["frames"]:
                f["frames"][cam].attrs["origin"] = self._origin(cam)
            if isinstance(self.frames_origin, str):
                f["frames"].attrs["origin"] = self.frames_origin
        self._write_attrs(f, self._attrs)

    def _write_attrs(self, f, table: Dict[str, Dict[str, Any]]) -> None:
        s = self._h5py.string_dtype("utf-8")
        for path, attrs in table.items():
            node = f[path] if path in f else f.require_group(path)
            for k, v in attrs.items():
                if isinstance(v, list):
                    node.attrs[k] = np.array(v, dtype=object).astype(s)
                elif isinstance(v, int) and not isinstance(v, bool):
                    node.attrs[k] = np.int64(v)
                else:
                    node.attrs[k] = v

    def _write_finals(self, f, stopped: Optional[str]) -> None:
        """What only the end knows: /meta attrs given after the header (`writer.meta[k] = v`
        during the episode: the outcome, timings), the targets' warnings and whether the episode
        finished."""
        for k, v in self.meta.items():
            try:
                v = _meta_value(k, v)
            except FormatError:  # (at the end, kept as words rather than refused)
                v = str(v)
            if v is None or k in _STATUS_KEYS or (k in self._meta_written and _same(self._meta_written[k], v)):
                continue
            f["meta"].attrs[k] = np.int64(v) if isinstance(v, int) and not isinstance(v, bool) else v
        for t in self.targets:
            if t in self.warnings:
                f["steps/grad"][t].attrs["warning"] = self.warnings[t]
        for k, v in self._status(stopped).items():
            f["meta"].attrs[k] = v

    def _end_hdf5(self, stopped: Optional[str]) -> None:
        self._stop_timer()
        with self._lock:
            self._closed = True
            if self._failed is not None:
                # A write failed (a full disk, a lost mount): the file keeps its last flush and
                # is left as it is (marking it would write again); a reader says its writer did
                # not close it.
                if stopped is None:
                    raise self._failed
                return
            if not self.durable:
                self._end_plain(stopped)
                return
            # Still in SWMR mode (HDF5 lets a SWMR writer change attributes): `complete`, written
            # false at the start, is changed in place; the close flushes everything and clears the
            # superblock's note that a writer has the file open.
            try:
                self._write_finals(self._f, stopped)
                self._f.close()
                if self._tmp != self.path:  # (a flush always renames it; not if none ran)
                    os.replace(self._tmp, self.path)
            except _IO_ERRORS as e:
                raise self._fail(e, "marking the episode " + ("complete" if stopped is None else "stopped")) from e
            if self._late:
                # Datasets' attrs given after the first step: in a short session after the SWMR
                # one (set_attrs), the file already marked.
                try:
                    with self._h5py.File(self.path, "r+") as f:
                        self._write_attrs(f, self._late)
                except _IO_ERRORS as e:
                    raise WriteError(f"{self.path}: writing the attrs of {', '.join(sorted(self._late))} after the "
                                     f"episode failed: {_why(e)}; the file keeps its {self.steps} steps",
                                     _errno_of(e), self.steps) from e

    def _end_plain(self, stopped: Optional[str]) -> None:
        """durable=False: everything is written at the end, then the file renamed into place."""
        try:
            self._write_header(self._f)
            self._write_statics(self._f)
            self._write_finals(self._f, stopped)
            self._f.close()
        except _IO_ERRORS as e:
            raise self._fail(e, "writing the file") from e
        os.replace(self._tmp, self.path)

    def tree(self) -> Dict[str, Any]:
        """The nested-dict tree of FORMAT.md's pickle section (pickle writer only)."""
        root: Dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION}
        root["meta"] = dict(self.meta)
        root["tokens"] = self.tokens.as_tree()
        stacked = {k: _stack_padded([r[k] for r in self._rows]) for k in self._rows[0]}
        for k, v in stacked.items():
            parts = k.split("/")
            d = root
            for p in parts[:-1]:
                d = d.setdefault(p, {})
            d[parts[-1]] = v
        if self.targets:
            g = root["steps"].setdefault("grad", {})
            # A list of str is a dataset in the pickle tree: `targets` is the one list in
            # /steps/grad, beside the target dicts.
            g["targets"] = list(self.targets)
            for t in self.targets:
                if t in self.descriptions:
                    g[t]["description"] = str(self.descriptions[t])
                if t in self.warnings:
                    g[t]["warning"] = self.warnings[t]
        # A dataset with attributes is a dict {"data": array, <attr>: ...} (FORMAT.md).
        for name, cols in self.names.items():
            if name in root["steps"]:
                arr = root["steps"][name]
                width = arr.shape[1] if arr.ndim > 1 else 1
                if len(cols) != width:
                    raise FormatError(f"steps/{name}: {len(cols)} names for {width} columns")
                root["steps"][name] = {"data": arr, "names": list(cols)}
        if "frames" in root:
            if isinstance(self.frames_origin, str):
                root["frames"]["origin"] = self._origin("")
            else:
                for cam in list(root["frames"]):
                    root["frames"][cam] = {"data": root["frames"][cam], "origin": self._origin(cam)}
        for path, attrs in self._attrs.items():
            parts = path.split("/")
            d = root
            for p in parts[:-1]:
                d = d.setdefault(p, {})
            node = d.get(parts[-1])
            if isinstance(node, np.ndarray):
                node = d[parts[-1]] = {"data": node}
            elif node is None:
                node = d[parts[-1]] = {}
            node.update({k: (list(v) if isinstance(v, list) else v) for k, v in attrs.items()})
        return root

    def _close_pickle(self, stopped: Optional[str]) -> None:
        tree = self.tree()
        tree["meta"].update({k: (int(v) if isinstance(v, np.integer) else v)
                             for k, v in self._status(stopped).items()})
        tmp = self.path + ".part"
        try:
            with open(tmp, "wb") as fh:
                pickle.dump(tree, fh, protocol=4)
        except OSError as e:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise WriteError(f"{self.path}: writing the pickle failed: {_why(e)}; nothing was written "
                             f"(a pickle is written whole at the end)", _errno_of(e)) from e
        os.replace(tmp, self.path)
