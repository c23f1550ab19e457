"""UVLE-Net's ONNX copy and the torch-free CPU runtime (``enhance.backend: opencv``)."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from lowlight_mapper.enhance import api
from lowlight_mapper.enhance.api import area_downscale, get_enhancer
from lowlight_mapper.enhance.config import EnhanceConfig
from lowlight_mapper.enhance.uvle import UVLENet, load_weights, save_weights
from lowlight_mapper.enhance.uvle_onnx import (HASH_KEY, OpenCVMaps, file_sha256, onnx_bytes, shipped_weights_path,
                                               sidecar_for, sidecar_path, write_sidecar)
from lowlight_mapper.errors import ConfigError, InputError


def state(net) -> dict:
    return {k: v.detach().numpy() for k, v in net.state_dict().items()}


def dark_frames(n=3, shape=(240, 320), seed=0):
    """Dark textured frames (mean ~20 grey levels, blobs and noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        base = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 4) * 60
        out.append(np.clip(base + rng.normal(0, 2, shape), 0, 255).astype(np.uint8))
    return out


def test_shipped_onnx_is_the_shipped_weights():
    """The committed uvle_net.onnx is exactly what the encoder makes of the committed uvle_net.pt."""
    pt = shipped_weights_path()
    side = sidecar_for(pt)
    assert side == sidecar_path(pt)
    net, _ = load_weights(pt)
    assert side.read_bytes() == onnx_bytes(state(net), {HASH_KEY: file_sha256(pt)})


@pytest.mark.parametrize("shape", [(8, 1, 30, 40), (1, 1, 17, 23), (2, 1, 120, 160)])
def test_opencv_maps_equal_torch_maps(tmp_path, shape):
    torch.manual_seed(3)
    net = UVLENet().eval()
    p = tmp_path / "net.onnx"
    p.write_bytes(onnx_bytes(state(net)))
    x = np.random.default_rng(1).random(shape, dtype=np.float32)
    with torch.inference_mode():
        ref = net.maps(torch.from_numpy(x)).numpy()
    out = OpenCVMaps(p).maps(x)
    assert out.shape == ref.shape == (shape[0], 8) + shape[2:]
    np.testing.assert_allclose(out, ref, atol=2e-6)
    assert np.abs(ref).max() > 0.05  # not a trivially zero comparison


def test_encoder_is_deterministic_and_checks_shapes():
    torch.manual_seed(0)
    sd = state(UVLENet())
    assert onnx_bytes(sd) == onnx_bytes(dict(sd))
    bad = dict(sd, **{"conv3.weight": np.zeros((32, 32, 5, 5), np.float32)})
    with pytest.raises(ValueError, match="conv3"):
        onnx_bytes(bad)


@pytest.mark.parametrize("size,small", [((96, 128), (6, 8)), ((333, 517), (21, 32)), ((100, 75), (13, 9))])
def test_area_downscale_is_torch_area_interpolation(size, small):
    x = np.random.default_rng(2).random((2, 1) + size, dtype=np.float32)
    ref = torch.nn.functional.interpolate(torch.from_numpy(x), size=small, mode="area").numpy()
    np.testing.assert_allclose(area_downscale(x, *small), ref, atol=1e-6)


@pytest.mark.parametrize("kw", [{}, {"update": "bounded"}, {"temporal_smoothing": 0.5}, {"downscale": 4, "update": "log"},
                                {"iterations": 0}])
def test_backends_give_the_same_frames(kw):
    frames = dark_frames() + dark_frames(2, (133, 211), seed=5)
    a = get_enhancer(EnhanceConfig(backend="opencv", **kw))
    b = get_enhancer(EnhanceConfig(backend="torch", **kw))
    assert (a.backend, b.backend) == ("opencv", "torch")
    ea, eb = a.enhance_grey_batch(frames), b.enhance_grey_batch(frames)
    for x, y, f in zip(ea, eb, frames):
        d = np.abs(x.astype(int) - y.astype(int))
        assert d.max() <= 1 and (d > 0).mean() < 1e-3  # float rounding at a few pixels, nothing more
        if kw.get("iterations", 5):
            assert x.mean() > f.mean() + 5  # and it did enhance


def test_auto_uses_opencv_on_the_cpu_and_never_imports_torch():
    code = ("import sys, numpy as np\n"
            "from lowlight_mapper.enhance import api\n"
            "api._cuda_possible = lambda: False\n"
            "from lowlight_mapper.enhance.api import get_enhancer\n"
            "from lowlight_mapper.enhance.config import EnhanceConfig\n"
            "e = get_enhancer(EnhanceConfig())\n"
            "g = (np.random.default_rng(0).random((480, 640)) * 30).astype(np.uint8)\n"
            "out = e.enhance_grey_batch([g, g])\n"
            "assert out[0].mean() > g.mean() + 10\n"
            "print(e.backend, 'torch' in sys.modules)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["opencv", "False"]


def test_auto_falls_back_to_torch(monkeypatch, tmp_path):
    monkeypatch.setattr(api, "_cuda_possible", lambda: False)
    assert get_enhancer(EnhanceConfig(precision="bf16")).backend == "torch"  # bf16 is torch's
    assert get_enhancer(EnhanceConfig(precision="auto")).backend == "torch"  # (bf16 where oneDNN has it)
    monkeypatch.setattr(api, "_cuda_possible", lambda: True)
    assert get_enhancer(EnhanceConfig()).backend == "torch"  # a GPU may be there: torch decides
    assert get_enhancer(EnhanceConfig(device="cpu")).backend == "opencv"


def test_save_weights_writes_a_matching_copy_and_a_stale_one_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(api, "_cuda_possible", lambda: False)
    torch.manual_seed(4)
    net = UVLENet().eval()
    p = save_weights(net, tmp_path / "w.pt", {"steps": 1})
    assert sidecar_for(p) == tmp_path / "w.onnx"
    cfg = EnhanceConfig(weights=str(p))
    assert get_enhancer(cfg).backend == "opencv"
    frames = dark_frames(2)
    ref = get_enhancer(EnhanceConfig(weights=str(p), backend="torch")).enhance_grey_batch(frames)
    out = get_enhancer(cfg).enhance_grey_batch(frames)
    assert all(np.abs(a.astype(int) - b.astype(int)).max() <= 1 for a, b in zip(out, ref))
    # the .pt replaced by other weights without a new copy: the old copy no longer belongs to it
    torch.manual_seed(5)
    torch.save({"format": "uvle-net", "version": 1, "state_dict": UVLENet().state_dict(), "meta": {}}, p)
    assert sidecar_for(p) is None
    assert get_enhancer(cfg).backend == "torch"
    with pytest.raises(ConfigError, match="w.onnx"):
        get_enhancer(EnhanceConfig(weights=str(p), backend="opencv"))
    write_sidecar(state(load_weights(p)[0]), p)
    assert sidecar_for(p) is not None


def test_bad_onnx_file_is_a_one_line_input_error(tmp_path):
    p = tmp_path / "x.onnx"
    p.write_bytes(b"garbage")
    with pytest.raises(InputError, match="x.onnx"):
        OpenCVMaps(p)


def test_missing_weights_are_an_input_error(tmp_path):
    for backend in ("auto", "opencv", "torch"):
        with pytest.raises(InputError, match="not found"):
            get_enhancer(EnhanceConfig(weights=str(tmp_path / "none.pt"), backend=backend))


def test_opencv_backend_refuses_cuda_and_bf16():
    for kw in ({"device": "cuda"}, {"precision": "bf16"}):
        with pytest.raises(ConfigError, match="opencv"):
            get_enhancer(EnhanceConfig(backend="opencv", **kw))
    with pytest.raises(ConfigError):
        get_enhancer(EnhanceConfig(backend="onnxruntime"))


def test_pipeline_warms_torch_only_for_enhancers_that_run_on_it(monkeypatch):
    from lowlight_mapper.enhance.api import uses_torch

    monkeypatch.setattr(api, "_cuda_possible", lambda: False)
    assert not uses_torch(EnhanceConfig())
    assert not uses_torch(EnhanceConfig(method="clahe"))
    assert uses_torch(EnhanceConfig(backend="torch"))
    assert uses_torch(EnhanceConfig(method="zero-dce"))
    monkeypatch.setattr(api, "_cuda_possible", lambda: True)
    assert uses_torch(EnhanceConfig())
