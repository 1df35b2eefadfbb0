"""The PyTorch rebuild of MediaPipe's hand landmark network matches the TFLite original."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.numpy import load_file

from handvis.errors import ShapeError, WeightsNotFoundError
from handvis.models.mediapipe_hand import (
    MediaPipeHandBackbone,
    SameConv2d,
    _same_pad,
    assets_dir,
    crop_to_input,
    load_mediapipe_hand_backbone,
)

GOLDEN = Path(__file__).parents[1] / "data" / "mediapipe_hand_golden.npz"
TFLITE_SHA256 = "11c272b891e1a99ab034208e23937a8008388cf11ed2a9d776ed3d01d0ba00e3"
HEADS = ("landmarks", "hand_flag", "handedness", "world_landmarks")


@pytest.fixture(scope="module")
def model() -> MediaPipeHandBackbone:
    torch.manual_seed(0)
    return load_mediapipe_hand_backbone()


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    with np.load(GOLDEN) as z:
        return {k: z[k] for k in z.files}


def golden_inputs(golden: dict) -> dict[str, np.ndarray]:
    """The converter's fixed inputs, (1, 224, 224, 3) float32 in [0, 1] (see tools/convert_mediapipe_hand.py)."""
    out = {f"seed{s}": np.random.default_rng(s).random((1, 224, 224, 3), dtype=np.float32) for s in (0, 1)}
    out["hand"] = golden["hand_image"][None].astype(np.float32) / 255.0
    return out


def nchw(x_nhwc: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x_nhwc)).permute(0, 3, 1, 2).contiguous()


def run(model, x_nhwc: np.ndarray):
    with torch.no_grad():
        return model(nchw(x_nhwc), return_landmarks=True)


def test_builds_from_shipped_assets(model):
    assert model.feat_dim == 1152 and model.input_size == (224, 224)
    assert not model.training
    folder = assets_dir()
    assert (folder / "LICENSE").is_file() and "Apache" in (folder / "NOTICE").read_text()
    size = sum(p.stat().st_size for p in folder.iterdir())
    assert size < 6.5e6
    # every stored fp16 weight is in the module, upcast exactly (as TFLite's DEQUANTIZE does)
    stored = load_file(str(folder / "model.safetensors"))
    params = dict(model.named_parameters())
    assert set(stored) == set(params)
    for name, w in stored.items():
        p = params[name]
        assert p.dtype == torch.float32 and not p.requires_grad
        np.testing.assert_array_equal(p.numpy(), w.astype(np.float32), err_msg=name)


def test_shapes_finite_deterministic_batch_independent(model):
    x = torch.rand(3, 3, 224, 224, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        feats, heads = model(x, return_landmarks=True)
        again = model(x)
        single = model(x[1:2])
    assert feats.shape == (3, 1152, 7, 7)
    assert heads["landmarks"].shape == (3, 21, 3) and heads["world_landmarks"].shape == (3, 21, 3)
    assert heads["hand_flag"].shape == (3,) and heads["handedness"].shape == (3,)
    for t in (feats, *heads.values()):
        assert torch.isfinite(t).all()
    assert feats.min() >= 0 and feats.max() <= 6  # the map is taken after ReLU6
    assert torch.equal(feats, again)
    torch.testing.assert_close(single[0], feats[1], atol=1e-4, rtol=0)  # kernels differ per batch size
    for k in ("hand_flag", "handedness"):
        assert ((heads[k] >= 0) & (heads[k] <= 1)).all()


def test_same_padding_is_tflite_asymmetric():
    assert _same_pad(224, 3, 2) == (0, 1)  # odd pixel goes bottom/right, as in TFLite
    assert _same_pad(28, 5, 2) == (1, 2)
    assert _same_pad(7, 5, 1) == (2, 2)
    assert _same_pad(225, 3, 2) == (1, 1)


@pytest.mark.parametrize("n", [14, 15, 28])
@pytest.mark.parametrize("k", [3, 5])
def test_same_conv_equals_explicitly_padded_conv(n, k):
    torch.manual_seed(n * k)
    conv = SameConv2d(6, 6, k, 2, 6, "relu6")
    x = torch.randn(2, 6, n, n)
    (left, right), (top, bottom) = _same_pad(n, k, 2), _same_pad(n, k, 2)
    want = F.relu6(F.conv2d(F.pad(x, (left, right, top, bottom)), conv.weight, conv.bias, 2, 0, 1, 6))
    with torch.no_grad():
        got = conv(x)
    assert got.shape == want.shape == (2, 6, -(-n // 2), -(-n // 2))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", ["seed0", "seed1", "hand"])
def test_matches_golden_interpreter_outputs(model, golden, name):
    x = golden_inputs(golden)[name]
    # the regenerated input is the one the converter fed the interpreter
    assert abs(x.astype(np.float64).sum() - float(golden[f"{name}/input_sum"])) < 1e-6 * x.size
    feats, heads = run(model, x)
    for head in HEADS:
        got = heads[head].numpy().reshape(-1)
        want = golden[f"{name}/{head}"]
        tol = 1e-4 * max(1.0, float(np.abs(want).max()))
        np.testing.assert_allclose(got, want, rtol=0, atol=tol, err_msg=head)
    f = feats[0].numpy()  # (1152, 7, 7)
    np.testing.assert_allclose(f.mean(axis=(1, 2)), golden[f"{name}/feat_mean_c"], rtol=0, atol=1e-4)
    np.testing.assert_allclose(f.max(axis=(1, 2)), golden[f"{name}/feat_max_c"], rtol=0, atol=1e-4)
    np.testing.assert_allclose(f[golden["channels"]], golden[f"{name}/feat_sub"], rtol=0, atol=1e-4)


def test_drawn_hand_is_a_hand_and_noise_is_not(model, golden):
    inputs = golden_inputs(golden)
    _, hand = run(model, inputs["hand"])
    _, noise = run(model, inputs["seed0"])
    assert hand["hand_flag"].item() > 0.5 > noise["hand_flag"].item()
    # mirroring the image flips MediaPipe's left/right decision
    _, mirrored = run(model, inputs["hand"][:, :, ::-1])
    assert (hand["handedness"].item() - 0.5) * (mirrored["handedness"].item() - 0.5) < 0
    # landmarks live in 224-pixel input coordinates
    xy = hand["landmarks"][0, :, :2]
    assert (xy > 0).all() and (xy < 224).all()


def test_crop_to_input():
    crop = np.full((256, 256, 3), 51, np.uint8)
    x = crop_to_input(crop)
    assert x.shape == (1, 3, 224, 224) and x.dtype == torch.float32
    torch.testing.assert_close(x, torch.full_like(x, 0.2))
    batch = np.random.default_rng(0).integers(0, 256, (2, 256, 256, 3), dtype=np.uint8)
    xb = crop_to_input(batch)
    assert xb.shape == (2, 3, 224, 224) and 0 <= xb.min() and xb.max() <= 1
    # channel order is kept (RGB in, RGB out)
    red = np.zeros((224, 224, 3), np.uint8)
    red[..., 0] = 255
    assert crop_to_input(red)[0, 0].min() == 1 and crop_to_input(red)[0, 1:].max() == 0
    with pytest.raises(ShapeError):
        crop_to_input(crop.astype(np.float32))
    with pytest.raises(ShapeError):
        crop_to_input(crop[..., :2])


def test_bfloat16_is_close_to_float32(model, golden):
    x = nchw(golden_inputs(golden)["hand"])
    m16 = load_mediapipe_hand_backbone(dtype=torch.bfloat16)
    with torch.no_grad():
        f32, f16 = model(x), m16(x.to(torch.bfloat16)).float()
    assert f16.shape == f32.shape
    rel = (f16 - f32).norm() / f32.norm()
    assert rel < 0.1


def test_missing_assets_raise(tmp_path):
    with pytest.raises(WeightsNotFoundError, match="graph.json"):
        load_mediapipe_hand_backbone(assets=tmp_path)
    (tmp_path / "graph.json").write_text((assets_dir() / "graph.json").read_text())
    with pytest.raises(WeightsNotFoundError, match="model.safetensors"):
        load_mediapipe_hand_backbone(assets=tmp_path)


def _find_tflite() -> Path | None:
    env = os.environ.get("HANDVIS_MEDIAPIPE_TFLITE")
    if env:
        return Path(env)
    spec = importlib.util.find_spec("mediapipe")
    if spec and spec.submodule_search_locations:
        p = Path(list(spec.submodule_search_locations)[0]) / "modules" / "hand_landmark" / "hand_landmark_full.tflite"
        if p.is_file():
            return p
    return None


def test_matches_tflite_interpreter(model):
    if importlib.util.find_spec("ai_edge_litert") is None:
        pytest.skip("ai_edge_litert not installed (pip install ai-edge-litert==2.3.0)")
    path = _find_tflite()
    if path is None or not path.is_file():
        pytest.skip("hand_landmark_full.tflite not found (set HANDVIS_MEDIAPIPE_TFLITE or install mediapipe==0.10.14)")
    assert hashlib.sha256(path.read_bytes()).hexdigest() == TFLITE_SHA256
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    # without default delegates: XNNPACK would also run but make weight tensors unreadable
    interp = Interpreter(model_path=str(path), experimental_preserve_all_tensors=True,
                         experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    interp.allocate_tensors()
    graph = json.loads((assets_dir() / "graph.json").read_text())
    rng = np.random.default_rng(42)
    yy, xx = np.mgrid[0:224, 0:224] / 223.0
    inputs = [rng.random((1, 224, 224, 3), dtype=np.float32),
              np.stack([xx, yy, 1 - xx * yy], -1)[None].astype(np.float32)]
    for x in inputs:
        interp.set_tensor(interp.get_input_details()[0]["index"], x)
        interp.invoke()
        feats, heads = run(model, x)
        ref = interp.get_tensor(int(graph["features"][1:]))
        np.testing.assert_allclose(feats.permute(0, 2, 3, 1).numpy(), ref, rtol=0, atol=1e-4)
        for head in HEADS:
            want = interp.get_tensor(int(graph["outputs"][head][1:])).reshape(-1)
            tol = 1e-4 * max(1.0, float(np.abs(want).max()))
            np.testing.assert_allclose(heads[head].numpy().reshape(-1), want, rtol=0, atol=tol, err_msg=head)
