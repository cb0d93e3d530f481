"""writer.copy_object: an HDF5 object copied with its attributes, in a way HDF5 1.10 survives."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import h5py
import numpy as np

from attnscope_recorder.writer import LIBVER, copy_attrs, copy_object


def _build(path):
    with h5py.File(path, "w", libver=LIBVER) as f:
        g = f.create_group("meta")
        for i in range(12):  # more than 8: dense attribute storage
            g.attrs[f"s{i:02d}"] = "x" * i
        g.attrs["names"] = np.array(["a", "bb"], dtype=h5py.string_dtype())
        g.attrs["fixed"] = np.bytes_(b"abc")
        g.attrs["n"] = np.int64(3)
        g.attrs["f32"] = np.float32(0.5)
        g.attrs["empty"] = h5py.Empty("f4")
        d = g.create_dataset("sub/data", data=np.arange(12, dtype=np.float32).reshape(3, 4), chunks=(1, 4),
                             compression="gzip", shuffle=True)
        for i in range(10):
            d.attrs[f"d{i}"] = f"v{i}"
        f.attrs["root"] = "r"


def _same(a, b):
    problems = []

    def chk(p, o):
        q = b[p]
        if sorted(o.attrs) != sorted(q.attrs):
            problems.append(f"{p}: attributes {sorted(o.attrs)} != {sorted(q.attrs)}")
        for k in o.attrs:
            if o.attrs.get_id(k).dtype != q.attrs.get_id(k).dtype:
                problems.append(f"{p}@{k}: type {o.attrs.get_id(k).dtype} != {q.attrs.get_id(k).dtype}")
            x, y = o.attrs[k], q.attrs[k]
            if isinstance(x, h5py.Empty) != isinstance(y, h5py.Empty) or (
                    not isinstance(x, h5py.Empty) and np.asarray(x).tolist() != np.asarray(y).tolist()):
                problems.append(f"{p}@{k}: {x!r} != {y!r}")
        if isinstance(o, h5py.Dataset) and (o.chunks != q.chunks or o.compression != q.compression
                                            or o.shuffle != q.shuffle or not np.array_equal(o[()], q[()])):
            problems.append(f"{p}: data or layout differs")

    chk("meta", a["meta"])
    a["meta"].visititems(lambda p, o: chk("meta/" + p, o))
    return problems


def test_copy_object_keeps_every_attribute_with_its_type_and_the_layout(tmp_path):
    _build(tmp_path / "a.h5")
    with h5py.File(tmp_path / "a.h5", "r") as a, h5py.File(tmp_path / "b.h5", "w", libver=LIBVER) as b:
        copy_attrs(a, b)
        copy_object(a["meta"], b, "meta")
    with h5py.File(tmp_path / "a.h5", "r") as a, h5py.File(tmp_path / "b.h5", "r") as b:
        assert _same(a, b) == [] and b.attrs["root"] == "r"


def test_copy_object_does_not_crash_where_hdf5s_object_copy_does(tmp_path):
    # In a child process: HDF5 before 1.14.4 segfaults on h5py's plain copy of this group (the
    # child's exit status says which copy crashed, and the library's version).
    _build(tmp_path / "a.h5")
    code = textwrap.dedent('''
        import sys, h5py
        from attnscope_recorder.writer import copy_object
        with h5py.File(sys.argv[1], "r") as a, h5py.File(sys.argv[2], "w") as b:
            if sys.argv[3] == "plain":
                a.copy(a["meta"], b, name="meta")
            else:
                copy_object(a["meta"], b, "meta")
    ''')
    run = lambda how: subprocess.run([sys.executable, "-c", code, str(tmp_path / "a.h5"), str(tmp_path / how), how],
                                     capture_output=True, text=True, timeout=120)
    ours = run("ours")
    assert ours.returncode == 0, f"copy_object under HDF5 {h5py.version.hdf5_version}: rc {ours.returncode}, {ours.stderr}"
    plain = run("plain")
    old = tuple(h5py.version.hdf5_version_tuple) < (1, 14, 4)
    # The test sees the bug where it is: the library's own copy crashes there (and not elsewhere).
    assert (plain.returncode != 0) == old, (h5py.version.hdf5_version, plain.returncode, plain.stderr)
