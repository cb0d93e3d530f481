"""Weight averaging of libero.train's policies (attnscope_recorder.libero.average), on policies
trained here on the committed scripted demonstrations (tests/fixtures/libero_scripted).

- The average of a run's checkpoint and its continuation's is, tensor by tensor, the weighted
  mean computed here separately (in float64, stored in the inputs' dtype); weights (1, 0) give
  the first input back; the averaged policy loads with `baku_arch.build` and its first proprio
  layer (raw proprio: the standardisation folded in) is the mean of the two layers as a function.
- The meta is the last input's, with each input's sha256, weight and steps and without the
  success (the average is a new policy).
- Unrelated runs, another architecture, a NaN weight, a truncated file and bad weights are
  refused, naming the file and what is wrong; the command line prints that and exits 2.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("h5py")

from test_libero_train import _need_minilm, _run  # noqa: E402  (the same fixture runs)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    _need_minilm()
    d = tmp_path_factory.mktemp("avg")
    _run(d / "a", steps=3)
    _run(d / "b", "--init-from", str(d / "a" / "state.pt"), "--snapshot-every", "3", steps=6)
    _run(d / "c", "--seed", "1", steps=3)  # an unrelated run
    return d


def test_mean_tensor_by_tensor_and_meta(runs, tmp_path):
    from attnscope_recorder.libero import average
    from attnscope_recorder.policies import baku_arch as baku

    a, b = str(runs / "a" / "policy.pt"), str(runs / "b" / "policy.pt")
    out = tmp_path / "avg.pt"
    assert average.main.__wrapped__([a, b, "--weights", "1", "3", "--out", str(out)]) == 0
    got = torch.load(out, map_location="cpu")
    A, B = torch.load(a, map_location="cpu"), torch.load(b, map_location="cpu")
    moved = 0
    for k, vb in B["model"].items():
        va, vg = A["model"][k], got["model"][k]
        assert vg.dtype == vb.dtype and vg.shape == vb.shape, k
        if vb.is_floating_point():
            ref = (0.25 * va.double() + 0.75 * vb.double()).to(vb.dtype)
            assert torch.equal(vg, ref), k
            moved += int(not torch.equal(va, vb))
        else:
            assert torch.equal(vg, vb), k
    assert moved > 10  # the two checkpoints differ, so the check is not of equal inputs
    meta = got["meta"]
    assert "success" not in meta and meta["steps"] == B["meta"]["steps"] == 6
    assert [x["weight"] for x in meta["averaged"]] == [0.25, 0.75]
    assert [x["steps"] for x in meta["averaged"]] == [3, 6]
    assert meta["averaged"][0]["sha256"] == hashlib.sha256(open(a, "rb").read()).hexdigest()
    from attnscope_recorder.libero.train import describe

    assert "weights averaged over 2 checkpoints of its lineage (libero.average; steps 3, 6, weights 0.25, 0.75)" \
        in describe(meta, str(out))
    # The averaged policy runs as the rollouts load it; its raw-proprio first layer is the mean map.
    pol = baku.build(checkpoint=str(out))
    pa, pb = baku.build(checkpoint=a), baku.build(checkpoint=b)
    x = torch.randn(8, 9)
    with torch.no_grad():
        y, ya, yb = pol.proprio_proj[0](x), pa.proprio_proj[0](x), pb.proprio_proj[0](x)
    np.testing.assert_allclose(y.numpy(), (0.25 * ya + 0.75 * yb).numpy(), rtol=1e-5, atol=1e-5)
    # Weights (1, 0): the first input's tensors.
    one = average.average([a, b], [1.0, 0.0])
    for k, v in A["model"].items():
        assert torch.equal(one["model"][k], v.to(B["model"][k].dtype)), k


def test_refusals(runs, tmp_path, capsys):
    from attnscope_recorder.libero import average

    a, b, c = (str(runs / x / "policy.pt") for x in "abc")
    with pytest.raises(average.AverageError, match=r"c/policy.pt: not of .*b/policy.pt's lineage"):
        average.average([c, b])
    with pytest.raises(average.AverageError, match="not of .*lineage"):
        average.average([b, a])  # the later run first: a did not continue from b
    assert average.average([c, b], any_lineage=True)["meta"]["averaged"][0]["checkpoint"].endswith("c/policy.pt")
    blob = torch.load(a, map_location="cpu")
    k = next(k for k, v in blob["model"].items() if v.is_floating_point() and v.numel() > 1)
    blob["model"][k] = blob["model"][k].clone()
    blob["model"][k].view(-1)[0] = float("nan")
    torch.save(blob, tmp_path / "nan.pt")
    with pytest.raises(average.AverageError, match=rf"nan.pt: {k} holds NaN"):
        average.average([str(tmp_path / "nan.pt"), b])
    blob = torch.load(a, map_location="cpu")
    blob["config"] = dict(blob["config"], n_layer=blob["config"]["n_layer"] + 1)
    torch.save(blob, tmp_path / "other.pt")
    with pytest.raises(average.AverageError, match=r"another architecture .*\['n_layer'\]"):
        average.average([str(tmp_path / "other.pt"), b])
    data = open(a, "rb").read()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(average.AverageError, match="cut.pt: not a checkpoint torch can read"):
        average.average([str(tmp_path / "cut.pt"), b])
    with pytest.raises(average.AverageError, match="weights must be finite"):
        average.average([a, b], [float("nan"), 1.0])
    with pytest.raises(average.AverageError, match="1 weights for 2"):
        average.average([a, b], [1.0])
    with pytest.raises(average.AverageError, match="at least two"):
        average.average([a])
    assert average.main([c, b, "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("python -m attnscope_recorder.libero.average: ") and "lineage" in err
    assert not os.path.exists(tmp_path / "x.pt")


def test_lineage_from_where_the_files_lie(runs, tmp_path):
    """A copy of a run's policy under another name is still known by the --out its meta names; a
    snapshot of the last run counts as that run; an unrelated checkpoint copied beside the last one
    is not related by lying in the same folder."""
    import shutil

    from attnscope_recorder.libero import average

    shutil.copy(runs / "a" / "policy.pt", tmp_path / "a_copy.pt")
    assert average.average([str(tmp_path / "a_copy.pt"), str(runs / "b" / "policy.pt")])["meta"]["averaged"]
    snaps = sorted((runs / "b" / "snapshots").iterdir())
    assert snaps, "the fixture run takes snapshots"
    assert average.average([str(snaps[0]), str(runs / "b" / "policy.pt")])["meta"]["averaged"][0]["steps"] <= 6
    side = tmp_path / "side"
    side.mkdir()
    shutil.copy(runs / "b" / "policy.pt", side / "b.pt")
    shutil.copy(runs / "c" / "policy.pt", side / "c.pt")
    with pytest.raises(average.AverageError, match="c.pt: not of .*b.pt's lineage"):
        average.average([str(side / "c.pt"), str(side / "b.pt")])
