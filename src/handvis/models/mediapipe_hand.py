"""MediaPipe's hand landmark network (hand_landmark_full, mediapipe 0.10.14) as a PyTorch lite backbone.

The network is a MobileNetV2-style stack of inverted-residual blocks (1x1 expand, depthwise
3x3/5x5, 1x1 project, ReLU6, residual adds) ending in a (B, 1152, 7, 7) map, a global
average pool and four linear heads.  It was trained by Google on real hands, which makes
its last map a cheap hand-aware feature for the visibility head.

Nothing here needs TFLite or mediapipe: the layer list (``graph.json``) and the fp16
weights (``model.safetensors``) ship in ``handvis/assets/mediapipe_hand/`` (Apache-2.0,
see NOTICE there); ``tools/convert_mediapipe_hand.py`` made them from the .tflite once.

Input: (B, 3, 224, 224) float RGB in [0, 1], i.e. pixel / 255 with no mean/std step: the
model's own TFLite metadata gives normalisation mean 0, std 255 and input range [0, 1].  Use
:func:`crop_to_input` for the project's 256x256 uint8 crops.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from handvis.errors import CheckpointError, ShapeError, WeightsNotFoundError

__all__ = ["MediaPipeHandBackbone", "load_mediapipe_hand_backbone", "crop_to_input", "assets_dir"]

INPUT_SIZE = (224, 224)
_ACTIVATIONS = {"none": None, "relu": F.relu_, "relu6": lambda t: F.relu6(t, inplace=True)}


def assets_dir() -> Path:
    """Folder holding graph.json, model.safetensors and NOTICE."""
    return Path(str(resources.files("handvis") / "assets" / "mediapipe_hand"))


class SameConv2d(nn.Conv2d):
    """Conv2d with TFLite 'SAME' padding and a fused activation.

    TFLite pads ``max((ceil(n/s) - 1) * s + k - n, 0)`` pixels per axis and puts the odd one
    at the end (bottom/right); for stride 2 on even sizes that is (a, a + 1), which symmetric
    PyTorch padding cannot express.  Rather than copying the input into a padded tensor, those
    layers pad symmetrically by a + 1 and run a (k+1)x(k+1) kernel whose first row and column
    are zero: it reads exactly TFLite's window (bit-identical) and is faster than the copy.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int, groups: int,
                 activation: str):
        symmetric = stride == 1 and kernel % 2 == 1
        super().__init__(in_channels, out_channels, kernel, stride=stride, groups=groups,
                         padding=kernel // 2 if symmetric else 0)
        self._explicit_pad = not symmetric
        self.activation = activation
        self._act = _ACTIVATIONS[activation]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self._explicit_pad:
            y = super().forward(x)
        else:
            left, right = _same_pad(x.shape[-1], self.kernel_size[1], self.stride[1])
            top, bottom = _same_pad(x.shape[-2], self.kernel_size[0], self.stride[0])
            if right == left + 1 and bottom == top + 1:
                w = F.pad(self.weight, (1, 0, 1, 0))
                y = F.conv2d(x, w, self.bias, self.stride, (top + 1, left + 1), 1, self.groups)
            else:
                y = F.conv2d(F.pad(x, (left, right, top, bottom)), self.weight, self.bias, self.stride,
                             0, 1, self.groups)
        return y if self._act is None else self._act(y)


def _same_pad(n: int, k: int, s: int) -> tuple[int, int]:
    total = max((-(-n // s) - 1) * s + k - n, 0)
    return total // 2, total - total // 2


class MediaPipeHandBackbone(nn.Module):
    """(B, 3, 224, 224) RGB in [0, 1] -> (B, 1152, 7, 7) features (+ MediaPipe's hand heads).

    ``forward(x)`` returns the last spatial map (TFLite tensor 159, after ReLU6).
    ``forward(x, return_landmarks=True)`` returns ``(features, heads)`` where ``heads`` is a dict:

    - ``landmarks`` (B, 21, 3): x, y in pixels of the 224x224 input, z relative depth
      (same scale as x), MediaPipe joint order = OpenPose order (0 wrist, 1-4 thumb, ...).
    - ``hand_flag`` (B,): probability that the input shows a hand.
    - ``handedness`` (B,): MediaPipe's raw handedness score, the probability of label
      "Left" (index 0 of its handedness.txt).  MediaPipe's labels assume a mirrored
      (selfie) image, so on an unmirrored image a score > 0.5 means a right hand.
    - ``world_landmarks`` (B, 21, 3): metric 3D joints (metres) around the hand centre.

    Built from a layer list (see graph.json); run the layers in order, keeping each
    intermediate only until its last reader.
    """

    feat_dim = 1152
    input_size = INPUT_SIZE
    # NHWC activations: oneDNN's depthwise convolutions run about 2x faster on CPU than NCHW
    channels_last = True

    def __init__(self, graph: dict):
        super().__init__()
        self.graph_source = graph.get("source", {})
        convs, heads = {}, {}
        for layer in graph["layers"]:
            if layer["op"] == "conv":
                convs[layer["name"]] = SameConv2d(layer["in_channels"], layer["out_channels"], layer["kernel"],
                                                  layer["stride"], layer["groups"], layer["activation"])
            elif layer["op"] == "linear":
                if layer["activation"] != "none":
                    raise CheckpointError(f"unexpected activation {layer['activation']!r}", field=layer["name"])
                heads[layer["name"]] = nn.Linear(layer["in_features"], layer["out_features"])
        # attribute names equal the safetensors key prefixes (conv0.weight, landmarks.bias, ...)
        for name, module in {**convs, **heads}.items():
            self.add_module(name, module)
        self._features = graph["features"]
        self._outputs = dict(graph["outputs"])
        self._backbone_program = self._compile(graph["layers"], [self._features], stop_at=self._features)
        self._full_program = self._compile(graph["layers"], [self._features, *self._outputs.values()])
        self._layers = graph["layers"]
        self._tap_programs: dict[tuple[str, ...], list[tuple]] = {}

    @staticmethod
    def _compile(layers: list[dict], keep: list[str], stop_at: str | None = None) -> list[tuple]:
        """(op, module name, inputs, output, tensors to free after) per layer, in order."""
        if stop_at is not None:
            end = next(i for i, layer in enumerate(layers) if layer["output"] == stop_at) + 1
            layers = layers[:end]
        last_use = {}
        for i, layer in enumerate(layers):
            for t in layer["inputs"]:
                last_use[t] = i
        program = []
        for i, layer in enumerate(layers):
            free = tuple(t for t in layer["inputs"] if last_use[t] == i and t not in keep)
            act = layer.get("activation", "none")
            program.append((layer["op"], layer.get("name"), tuple(layer["inputs"]), layer["output"], act, free))
        return program

    def forward(self, x: torch.Tensor, return_landmarks: bool = False):
        if x.ndim != 4 or x.shape[1] != 3:
            raise ShapeError(f"expected (B, 3, H, W) RGB input, got {tuple(x.shape)}")
        env = self._run(x, self._full_program if return_landmarks else self._backbone_program)
        features = env[self._features].contiguous()  # (B, 1152, 7, 7), plain NCHW strides for callers
        if not return_landmarks:
            return features
        return features, self._heads(env, x.shape[0])

    def forward_taps(self, x: torch.Tensor, taps: tuple[str, ...]) -> tuple[dict, dict]:
        """(MediaPipe's heads, {tensor name: (B, C, h, w) intermediate map}) in one pass.

        ``taps`` name tensors of graph.json (e.g. ``t120``, the 28x28x40 block output);
        the programme keeping them is compiled once per set of names.
        """
        if x.ndim != 4 or x.shape[1] != 3:
            raise ShapeError(f"expected (B, 3, H, W) RGB input, got {tuple(x.shape)}")
        key = tuple(taps)
        program = self._tap_programs.get(key)
        if program is None:
            program = self._compile(self._layers, [self._features, *self._outputs.values(), *key])
            self._tap_programs[key] = program
        env = self._run(x, program)
        return self._heads(env, x.shape[0]), {t: env[t].contiguous() for t in key}

    def _heads(self, env: dict, b: int) -> dict[str, torch.Tensor]:
        o = self._outputs
        return {
            "landmarks": env[o["landmarks"]].reshape(b, 21, 3),
            "hand_flag": env[o["hand_flag"]].reshape(b),
            "handedness": env[o["handedness"]].reshape(b),
            "world_landmarks": env[o["world_landmarks"]].reshape(b, 21, 3),
        }

    def _run(self, x: torch.Tensor, program: list[tuple]) -> dict[str, torch.Tensor]:
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        env = {"input": x}
        for op, name, inputs, output, act, free in program:
            args = [env[t] for t in inputs]
            for t in free:
                del env[t]
            if op == "conv" or op == "linear":
                y = getattr(self, name)(args[0])
            elif op == "add":
                y = args[0] + args[1]
                if _ACTIVATIONS[act] is not None:
                    y = _ACTIVATIONS[act](y)
            elif op == "global_avg_pool":
                y = args[0].mean(dim=(2, 3))
            elif op == "sigmoid":
                y = torch.sigmoid(args[0])
            else:  # graph.json is ours; an unknown op means a converter/module mismatch
                raise CheckpointError(f"unknown op {op!r} in graph.json", path=assets_dir() / "graph.json")
            env[output] = y
        return env


def load_mediapipe_hand_backbone(device: str | torch.device = "cpu", dtype: torch.dtype | None = None,
                                 assets: str | Path | None = None) -> MediaPipeHandBackbone:
    """Build :class:`MediaPipeHandBackbone` from the shipped assets, in eval mode, gradients off.

    Args:
        device: where to put it.
        dtype: parameter dtype; default float32 (the stored fp16 weights are upcast exactly,
            matching TFLite's DEQUANTIZE).  torch.bfloat16 works too (inputs must match).
        assets: folder with graph.json + model.safetensors (default: the packaged copy).

    Expects input (B, 3, 224, 224) float RGB in [0, 1]; see :func:`crop_to_input`.
    """
    from safetensors.torch import load_file

    folder = Path(assets) if assets is not None else assets_dir()
    graph_path, weights_path = folder / "graph.json", folder / "model.safetensors"
    for p in (graph_path, weights_path):
        if not p.is_file():
            raise WeightsNotFoundError("MediaPipe hand assets missing", path=p)
    try:
        graph = json.loads(graph_path.read_text())
        model = MediaPipeHandBackbone(graph)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"malformed layer list ({e})", path=graph_path) from None
    try:
        state = load_file(str(weights_path))
    except Exception as e:  # safetensors raises its own error types for bad headers
        raise CheckpointError(f"cannot read weights ({e})", path=weights_path) from None
    missing, unexpected = model.load_state_dict({k: v.float() for k, v in state.items()}, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"weights do not fit graph.json (missing {missing[:3]}, unexpected {unexpected[:3]})",
                              path=weights_path)
    model = model.to(device=device, dtype=dtype or torch.float32, memory_format=torch.channels_last).eval()
    model.requires_grad_(False)
    return model


def crop_to_input(crops: np.ndarray | torch.Tensor, device: str | torch.device = "cpu",
                  dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Project crops -> network input.

    Args:
        crops: uint8 RGB, (H, W, 3) or (B, H, W, 3) (numpy or torch), normally 256x256.
    Returns:
        (B, 3, 224, 224) float in [0, 1]: bilinear resize (half-pixel centres, like
        cv2.INTER_LINEAR and MediaPipe's own crop) then /255.  Landmarks predicted on it are
        in 224-pixel units: multiply by W/224 for crop pixels.
    """
    x = torch.as_tensor(crops)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ShapeError(f"expected (H, W, 3) or (B, H, W, 3) RGB crops, got {tuple(x.shape)}")
    if x.dtype != torch.uint8:
        raise ShapeError(f"expected uint8 crops, got {x.dtype}")
    x = x.to(device).permute(0, 3, 1, 2).float()
    if tuple(x.shape[-2:]) != INPUT_SIZE:
        x = F.interpolate(x, size=INPUT_SIZE, mode="bilinear", align_corners=False, antialias=False)
    return (x / 255.0).clamp_(0.0, 1.0).to(dtype)
