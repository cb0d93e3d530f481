"""faith/blas.py: the BLAS torch runs on, and the warning on the reference one."""

from __future__ import annotations

import os

import pytest
import torch  # noqa: F401  (maps the BLAS Debian's torch links)

from attnscope_recorder.faith import blas

REF = "/usr/lib/x86_64-linux-gnu/blas/libblas.so.3"


def _maps(*paths):
    return [f"7f00000{i}000-7f00000{i}fff r-xp 00000000 08:01 {100 + i}    {p}" for i, p in enumerate(paths)]


def test_the_mapped_libblas_is_found_among_other_libraries():
    assert blas.mapped_libblas(_maps("/usr/lib/libc.so.6", "/opt/x/libblas.so.3", "[heap]")) == "/opt/x/libblas.so.3"
    assert blas.mapped_libblas(_maps("/usr/lib/libc.so.6", "/opt/numpy.libs/libopenblas64_p.so")) is None
    assert blas.mapped_libblas([]) is None and blas.warning([]) is None


@pytest.mark.skipif(not os.path.exists(REF), reason="no Debian reference BLAS (libblas3) here")
def test_the_reference_blas_is_named_and_another_directory_is_not():
    w = blas.warning(_maps(REF))
    assert w is not None and "reference BLAS" in w and os.path.realpath(REF) in w and "libopenblas0-serial" in w
    assert not blas.is_reference("/opt/x/libblas.so.3")


def test_this_process_is_warned_exactly_when_its_blas_is_debians_reference_one():
    path = blas.mapped_libblas()
    ref = path is not None and os.path.basename(os.path.dirname(path)) == "blas" and blas.is_reference(path)
    assert (blas.warning() is not None) == ref
