"""Image-space attribution (issue 15): the spatial maps on a convolutional model whose target
depends only on the image's top-left quarter, against plain autograd; a frame stored upside down
gets its map flipped with it; a camera without a map says so; Grad-CAM spreads where grad x act
localises; the bundled policy's maps and FiLM against hooks and autograd, and its action unchanged."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from attnscope_recorder import Recorder, RecorderError, spatial
from attnscope_recorder.policies import baku_arch as baku

from faith_models import TARGETS, ConvPolicy

torch.set_num_threads(1)

TOKENS = dict(label=["other", "cam", "action"], modality=["other", "image", "action"], camera=["", "cam", ""],
              readout=2, mask="causal")
SPEC = {"cam": dict(module="enc", where="output", pixels="enc")}


def images(steps, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(steps)]


def to_tensor(img):
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div(255.0)[None]


def record_conv(path, origin="upper", steps=3, spec=SPEC, frames=("cam",), pixels=True):
    policy = ConvPolicy().eval()
    rec = Recorder(policy, "attn", TARGETS, spatial=spec, spatial_pixels=pixels)
    rng = np.random.default_rng(1)
    others = [torch.from_numpy(rng.normal(size=(1, 5)).astype(np.float32)) for _ in range(steps)]
    ups = images(steps)
    with rec:
        rec.begin_episode(str(path), tokens=TOKENS, frames_origin=origin)
        for img, o in zip(ups, others):
            stored = img[::-1] if origin == "lower" else img          # as LIBERO stores it: row 0 at the bottom
            with torch.no_grad():
                policy(to_tensor(img), o)                            # the policy sees it upright
            rec.log(frames={c: stored for c in frames})
        rec.end_episode()
    return policy, ups, others


def reference_maps(policy, img, other):
    """grad_x_act, gradcam and input_x_grad of the `action` target by plain autograd: F kept by a
    forward hook, the pixels a leaf."""
    kept = []
    h = policy.enc.register_forward_hook(lambda m, a, o: kept.append(o))
    try:
        x = to_tensor(img).requires_grad_(True)
        with torch.enable_grad():
            out = policy(x, other)
            y = TARGETS["action"][0](out)
            gF, gx = torch.autograd.grad(y, [kept[0], x])
    finally:
        h.remove()
    F, g = kept[0][0].detach().double(), gF[0].double()
    gxa = torch.relu((g * F).sum(0)).numpy()
    gcam = torch.relu((g.mean((1, 2))[:, None, None] * F).sum(0)).numpy()
    ixg = (gx[0].double() * x[0].detach().double()).sum(0).abs().numpy()
    return gxa, gcam, ixg


def outside(m, frac=0.5):
    h, w = m.shape[-2:]
    inside = m[..., : int(h * frac), : int(w * frac)].sum()
    return 1.0 - inside / m.sum()


def test_the_maps_mass_lies_in_the_top_left_quarter_and_equals_autograd(tmp_path):
    p = tmp_path / "conv.h5"
    policy, ups, others = record_conv(p)
    with h5py.File(p, "r") as f:
        g = f["steps/spatial"]
        assert list(g.attrs["methods"]) == ["grad_x_act", "gradcam", "input_x_grad"]
        assert list(g.attrs["cameras"]) == ["cam"] and list(g.attrs["targets"]) == ["action", "action_features"]
        gxa = g["grad_x_act/action/cam"]
        assert gxa.dtype == np.float16 and gxa.shape == (3, 8, 8)
        assert g["input_x_grad/action/cam"].shape == (3, 32, 32)
        a = gxa.attrs
        assert a["module"] == "enc" and a["where"] == "output" and a["origin"] == "upper"
        assert a["frame_height"] == 32 and a["frame_width"] == 32 and a["geometry"] == "full-frame"
        assert g["input_x_grad/action/cam"].attrs["module"] == "enc" and g["input_x_grad/action/cam"].attrs["where"] == "input"
        for t in range(3):
            want = reference_maps(policy, ups[t], others[t])
            for name, w in zip(("grad_x_act", "gradcam", "input_x_grad"), want):
                got = g[f"{name}/action/cam"][t].astype(np.float64)
                np.testing.assert_allclose(got, w, rtol=2e-3, atol=1e-3 * w.max(), err_msg=name)
            for name in ("grad_x_act", "input_x_grad"):
                for target in ("action", "action_features"):
                    m = g[f"{name}/{target}/cam"][t].astype(np.float64)
                    assert m.sum() > 0 and outside(m) == 0.0, (name, target)      # all of it in the top-left quarter
            # Grad-CAM: one weight per channel, and every channel is active everywhere.
            assert outside(g["gradcam/action/cam"][t].astype(np.float64)) > 0.5


def test_a_frame_stored_upside_down_gets_its_map_flipped_with_it(tmp_path):
    record_conv(tmp_path / "up.h5", origin="upper")
    record_conv(tmp_path / "low.h5", origin="lower")
    with h5py.File(tmp_path / "up.h5", "r") as fu, h5py.File(tmp_path / "low.h5", "r") as fl:
        for name in ("grad_x_act", "gradcam", "input_x_grad"):
            up, low = fu[f"steps/spatial/{name}/action/cam"], fl[f"steps/spatial/{name}/action/cam"]
            assert up.attrs["origin"] == "upper" and low.attrs["origin"] == "lower"
            assert low.attrs["input_origin"] == "upper"
            np.testing.assert_array_equal(low[()], up[()][:, ::-1])
            # The stored frame's row 0 is the bottom of the scene: the mass is at the bottom-left.
            if name != "gradcam":
                m = low[()].astype(np.float64)
                h = m.shape[1]
                assert m[:, : h // 2].sum() == 0 and m[:, h // 2:, : m.shape[2] // 2].sum() == m.sum()
        np.testing.assert_array_equal(fl["frames/cam"][()], fu["frames/cam"][()][:, ::-1])


def test_a_camera_without_a_map_says_so(tmp_path):
    p = tmp_path / "two.h5"
    record_conv(p, frames=("cam", "wrist"), pixels=False)
    with h5py.File(p, "r") as f:
        assert list(f["steps/spatial"].attrs["cameras"]) == ["cam"]
        assert "steps/spatial/grad_x_act/action/wrist" not in f and "frames/wrist" in f
        assert list(f["steps/spatial"].attrs["methods"]) == ["grad_x_act", "gradcam"]
    assert spatial.load(str(p), "cam").shape == (3, 8, 8)
    with pytest.raises(RecorderError, match="camera 'wrist' has no spatial map; steps/spatial has maps of cam"):
        spatial.load(str(p), "wrist")
    with pytest.raises(RecorderError, match="no spatial method 'input_x_grad'"):
        spatial.load(str(p), "cam", "input_x_grad")
    from test_format import record

    record(tmp_path / "plain.h5", steps=1)
    with pytest.raises(RecorderError, match=r"no spatial maps \(steps/spatial\)"):
        spatial.load(str(tmp_path / "plain.h5"), "agentview")


def test_spec_messages(tmp_path):
    policy = ConvPolicy()
    with pytest.raises(RecorderError, match="spatial_pixels=True needs pixels="):
        Recorder(policy, "attn", TARGETS, spatial={"cam": "enc"}, spatial_pixels=True)
    with pytest.raises(RecorderError, match="has no module 'encoder'"):
        Recorder(policy, "attn", TARGETS, spatial={"cam": "encoder"})
    rec = Recorder(policy, "attn", TARGETS, spatial={"cam": dict(module="enc", call=1)})
    with rec, pytest.raises(RecorderError, match=r"ran 1 time\(s\) in the step; call 1 was asked for"):
        with torch.no_grad():
            policy(torch.rand(1, 3, 32, 32), torch.randn(1, 5))


def test_gradcam_spreads_where_grad_x_act_localises(tmp_path):
    """The README's example: the same step's maps, the share of each outside the top-left quarter
    the target depends on."""
    p = tmp_path / "conv.h5"
    record_conv(p, steps=4, pixels=False)
    gx = spatial.load(str(p), "cam", "grad_x_act")
    gc = spatial.load(str(p), "cam", "gradcam")
    out_gx = [outside(m.astype(np.float64)) for m in gx]
    out_gc = [outside(m.astype(np.float64)) for m in gc]
    assert max(out_gx) == 0.0
    assert min(out_gc) > 0.5, out_gc


def test_bundled_policy_maps_film_and_unchanged_action(tmp_path):
    torch.manual_seed(0)
    policy = baku.build(seed=0, image_size=64)
    rng = np.random.default_rng(0)
    steps = []
    for _ in range(2):
        steps.append((torch.randn(1, 384), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                      rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), torch.randn(1, 9)))
    plain = []
    for lang, av, eh, pr in steps:
        with torch.no_grad():
            plain.append(policy(lang, baku.image_to_tensor(av, "lower"), baku.image_to_tensor(eh, "lower"), pr)["action_chunk"])
    p = tmp_path / "b.h5"
    got = []
    with baku.recorder(policy, spatial=True, spatial_pixels=True, film=True, replay=True) as rec:
        rec.begin_episode(str(p), tokens=baku.tokens(), frames_origin="lower")
        for lang, av, eh, pr in steps:
            with torch.no_grad():
                got.append(policy(lang, baku.image_to_tensor(av, "lower"), baku.image_to_tensor(eh, "lower"), pr)["action_chunk"])
            rec.log(frames={"agentview": av, "eye_in_hand": eh})
        rec.end_episode()
    for a, b in zip(plain, got):
        assert torch.equal(a, b)
    # The reference: F = the spatial softmax's input, the encoder's lang argument and the
    # trunk's input kept by hooks; plain autograd.
    kept = {}
    hs = [policy.encoder.spatial.register_forward_pre_hook(lambda m, a: kept.__setitem__("F", a[0])),
          policy.encoder.register_forward_pre_hook(lambda m, a: kept.__setitem__("lang", a[1])),
          policy.trunk.register_forward_pre_hook(lambda m, a: kept.__setitem__("tok", a[0]))]
    with h5py.File(p, "r") as f:
        g = f["steps/spatial"]
        assert g["grad_x_act/action/agentview"].shape == (2, 8, 8) and g["input_x_grad/action/agentview"].shape == (2, 64, 64)
        assert g["grad_x_act/action/agentview"].attrs["module"] == "encoder.spatial"
        assert g["grad_x_act/action/eye_in_hand"].attrs["index"] == 1
        try:
            for t, (lang, av, eh, pr) in enumerate(steps):
                kept.clear()
                with torch.enable_grad():
                    out = policy(lang, baku.image_to_tensor(av, "lower"), baku.image_to_tensor(eh, "lower"), pr)
                    y = baku.TARGETS["action"][0](out)
                    gF, gl, gt = torch.autograd.grad(y, [kept["F"], kept["lang"], kept["tok"]])
                for cam, i in (("agentview", 0), ("eye_in_hand", 1)):
                    F, gg = kept["F"][i].detach().double(), gF[i].double()
                    want = torch.relu((gg * F).sum(0)).numpy()[::-1]            # stored as the frame: origin lower
                    np.testing.assert_allclose(g[f"grad_x_act/action/{cam}"][t], want, rtol=5e-3, atol=2e-3 * want.max())
                film = float((gl.double() * kept["lang"].detach().double()).sum())
                tok = (gt[0].double() * kept["tok"][0].detach().double()).sum(-1).numpy()
                np.testing.assert_allclose(f["steps/film/action/film"][t], film, rtol=1e-4)
                np.testing.assert_allclose(f["steps/film/action/tokens"][t], tok, rtol=1e-4, atol=1e-9)
                share = abs(film) / (abs(film) + np.abs(tok[:4]).sum())
                np.testing.assert_allclose(f["steps/film/action/share"][t], share, rtol=1e-4)
        finally:
            for h in hs:
                h.remove()
        assert f["steps/film"].attrs["module"] == "encoder" and f["steps/film"].attrs["tokens_module"] == "trunk"


def test_gradcam_at_the_spatial_softmax_is_zero_by_construction_and_said_so(tmp_path):
    """BAKU's encoder ends in a spatial softmax: at its input every Grad-CAM weight is 0 (a
    softmax over positions ignores a constant per channel), so the map is 0 at every step, and
    the file says why; at the last convolution (the bundled policy's default) the weights are not
    0, and the map equals Grad-CAM computed with plain autograd from a hook on that convolution."""
    import h5py

    from attnscope_recorder.policies import baku_arch as baku

    torch.manual_seed(0)
    policy = baku.build(seed=0, image_size=32)
    rng = np.random.default_rng(0)
    xs = [(torch.randn(1, 384), torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32), torch.randn(1, 9)) for _ in range(2)]
    at_softmax = {c: {k: v for k, v in s.items() if not k.startswith("gradcam")} for c, s in baku.SPATIAL.items()}
    for name, spec in (("conv", baku.SPATIAL), ("softmax", at_softmax)):
        rec = Recorder(policy, baku.ATTENTION_LAYERS, baku.TARGETS, series=baku.SERIES, spatial=spec)
        with rec:
            rec.begin_episode(str(tmp_path / f"{name}.h5"), tokens=baku.tokens())
            for x in xs:
                with torch.no_grad():
                    policy(*x)
                rec.log(frames={"agentview": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)})
            rec.end_episode()
    with h5py.File(tmp_path / "softmax.h5", "r") as f:
        d = f["steps/spatial/gradcam/action/agentview"]
        assert (d[()] == 0).all() and d.attrs["zero_steps"] == 2
        assert "spatial softmax" in d.attrs["degenerate"] and "channel weights" in d.attrs["degenerate"]
        assert "degenerate" not in f["steps/spatial/grad_x_act/action/agentview"].attrs
    with h5py.File(tmp_path / "conv.h5", "r") as f:
        d = f["steps/spatial/gradcam/action/agentview"]
        assert d.attrs["module"] == "encoder.blocks.3.conv2" and "degenerate" not in d.attrs
        got = d[()].astype(np.float64)
    assert (got > 0).any()
    # Plain autograd: keep conv2's output with a forward hook, Grad-CAM by hand.
    kept = []
    h = policy.encoder.blocks[3].conv2.register_forward_hook(lambda m, a, o: kept.append(o))
    try:
        for t, x in enumerate(xs):
            kept.clear()
            out = policy(*x)
            y = 0.5 * out["action"][0].pow(2).sum()
            (g,) = torch.autograd.grad(y, kept[0])
            F_, g_ = kept[0][0].detach().double(), g[0].double()              # agentview: batch element 0
            want = torch.relu((g_.mean(dim=(1, 2))[:, None, None] * F_).sum(0)).numpy()
            # Stored as float16: below 2^-14 its spacing is 2^-24 (subnormals).
            np.testing.assert_allclose(got[t], want, rtol=2e-3, atol=1e-3 * want.max() + 2.0 ** -24)
    finally:
        h.remove()
