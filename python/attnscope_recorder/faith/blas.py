"""Which BLAS the process's torch multiplies matrices with, and a warning where it is the
reference one.

Debian's torch (python3-torch, the .venv-torch and .venv-baku venvs) calls the system's
libblas.so.3. Installed with --no-install-recommends, that is netlib's reference BLAS
(libblas3, /usr/lib/<triplet>/blas/libblas.so.3), and the evaluation's cost is the trunk's matrix
products: measured here, the bundled policy's trunk forward over IG's 50 points takes 629 ms of
CPU with it and 40 ms with Debian's OpenBLAS (libopenblas0-serial, one thread), its two
backwards 830 ms and 74 ms. PyPI's torch brings its own (MKL) and maps no libblas.so.3."""

from __future__ import annotations

import ctypes
import os
from typing import Iterable, Optional

# Symbols only an optimised BLAS exports (OpenBLAS, BLIS, MKL, ATLAS).
_OPTIMISED = ("openblas_get_config", "bli_info_get_version_str", "MKL_Get_Version", "ATL_buildinfo")


def mapped_libblas(maps: Optional[Iterable[str]] = None) -> Optional[str]:
    """The resolved path of the libblas.so* this process has mapped (/proc/self/maps), or None
    (none mapped, or no /proc)."""
    if maps is None:
        try:
            with open("/proc/self/maps") as fh:
                maps = fh.read().splitlines()
        except OSError:
            return None
    lines = list(maps)
    for line in lines:
        parts = line.split()
        if len(parts) >= 6 and os.path.basename(parts[-1]).startswith("libblas.so"):
            return os.path.realpath(parts[-1])
    return None


def is_reference(path: str) -> bool:
    """Whether the library at `path` is netlib's reference BLAS: Debian's directory for it
    (.../blas/libblas.so.3) and none of an optimised BLAS's symbols."""
    if os.path.basename(os.path.dirname(path)) != "blas":
        return False
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return False
    return not any(hasattr(lib, s) for s in _OPTIMISED)


def warning(maps: Optional[Iterable[str]] = None) -> Optional[str]:
    """A sentence for the log where torch runs on the reference BLAS, else None."""
    path = mapped_libblas(maps)
    if path is None or not is_reference(path):
        return None
    return (f"torch's matrix products run on the reference BLAS ({path}): the evaluation is about 15x slower "
            "than with an optimised BLAS (on Debian: apt-get install libopenblas0-serial, one thread)")
