"""A model as a self-contained file (what `handvis export` writes) as a self-contained file for deployment without handvis.

Formats:
- ``torchscript``: ``torch.jit.trace`` of the whole network (crop tensor in, logits out); load it with
  ``torch.jit.load`` anywhere PyTorch runs (C++ too).
- ``pt2``: ``torch.export`` program (``torch.export.load``), the format PyTorch's compilers take.
- ``onnx``: for ONNX Runtime, TensorRT, OpenVINO (needs ``onnx``, ``onnxscript``; ``onnxruntime``
  checks the file when installed: the ``onnx`` extra, see ONNX_INSTALL).

Every format takes the (B, 3, 256, 256) RGB crop of ``handvis.crop`` as float32 in 0..255 (left hands
mirrored; the model normalises it itself) and returns visibility logits (B, 21), plus presence logits (B, 21) when the
model has that output. The export is checked against the eager model before it is written.
"""
from __future__ import annotations

import warnings
from contextlib import contextmanager
from pathlib import Path

import torch

from handvis.io.atomic import atomic_path
from handvis.errors import ConfigError, HandvisError

FORMATS = ("torchscript", "pt2", "onnx")
# The file name ending `handvis export` gives each format, and the endings that mean one format only.
SUFFIXES = {"torchscript": ".torchscript.pt", "pt2": ".pt2", "onnx": ".onnx"}
FORMAT_OF_SUFFIX = {".pt2": "pt2", ".onnx": "onnx", ".pt": "torchscript"}
# onnx 1.23+ needs protobuf>=6, which breaks MediaPipe 0.10.14 (protobuf<5); 1.22 works with protobuf 4.25.
ONNX_INSTALL = ('pip install "onnx>=1.17,<1.23" onnxscript onnxruntime '
                '(in a handvis checkout: pip install -e ".[onnx]")')


class _Exportable(torch.nn.Module):
    """The network as a plain function of the crop tensor: logits (B, 21)[, presence (B, 21)]."""

    def __init__(self, net):
        super().__init__()
        self.net = net
        self.presence = bool(getattr(net.config, "presence", False))

    def forward(self, x: torch.Tensor):
        out = self.net.forward_outputs(x)
        return (out["visible"], out["presence"]) if self.presence else out["visible"]


@contextmanager
def prepadded_convs(module: torch.nn.Module, example: torch.Tensor):
    """While active, TFLite-style SAME convolutions use a pre-padded weight instead of padding it per call.

    ``SameConv2d`` (the MediaPipe backbone) pads its *weight* inside ``forward`` for stride-2
    layers; torch's ONNX exporter turns that into Pad nodes on initializers, which ONNX
    Runtime 1.32 refuses ("not a graph input" / "RemoveEdge"). With the crop size fixed
    (256x256), the padded weight is a constant: computed once here from a run on ``example``,
    used by the same convolution. Outputs are unchanged; the modules are restored on exit.
    """
    import torch.nn.functional as F  # noqa: PLC0415

    from handvis.models.mediapipe_hand import SameConv2d, _same_pad  # noqa: PLC0415

    shapes: dict[torch.nn.Module, tuple[int, int]] = {}
    convs = [m for m in module.modules() if isinstance(m, SameConv2d) and m._explicit_pad]
    hooks = [m.register_forward_pre_hook(lambda m, inp: shapes.__setitem__(m, tuple(inp[0].shape[-2:])))
             for m in convs]
    try:
        with torch.inference_mode():
            module(example)
    finally:
        for h in hooks:
            h.remove()
    patched = []
    for m, (h, w) in shapes.items():
        left, right = _same_pad(w, m.kernel_size[1], m.stride[1])
        top, bottom = _same_pad(h, m.kernel_size[0], m.stride[0])
        if right != left + 1 or bottom != top + 1:
            continue  # this layer pads its input, which exports fine
        m.register_buffer("_weight_padded", F.pad(m.weight.detach(), (1, 0, 1, 0)).clone(), persistent=False)

        def forward(x, m=m, pad=(top + 1, left + 1)):
            y = F.conv2d(x, m._weight_padded, m.bias, m.stride, pad, 1, m.groups)
            return y if m._act is None else m._act(y)

        m.forward = forward
        patched.append(m)
    try:
        yield
    finally:
        for m in patched:
            del m.forward  # back to the class's forward
            del m._buffers["_weight_padded"]


def probability_difference(expected, got) -> float:
    """Largest difference between two models' probabilities, from their logits (one tensor or a tuple).

    Compared as probabilities, what users act on: ONNX Runtime's kernels move the lite model's
    logits by up to 2.5e-4 on random crops, which is under 1e-4 in probability.
    """
    exp = expected if isinstance(expected, tuple) else (expected,)
    out = got if isinstance(got, tuple) else (got,)
    return max(float((torch.sigmoid(a.float()) - torch.sigmoid(b.float())).detach().abs().max())
               for a, b in zip(exp, out))


def check_output(path: str | Path, fmt: str, *, field: str = "path") -> None:
    """ConfigError for an output the export cannot write or would mislabel: an unknown format, a
    folder, or a name ending in another format's suffix (``lite.onnx`` holding a pt2 program)."""
    if fmt not in FORMATS:
        raise ConfigError(f"unknown format {fmt!r}; choose one of {FORMATS}", field="format")
    path = Path(path)
    if path.is_dir():
        raise ConfigError("is a folder; give a file name", path=path, field=field)
    named = FORMAT_OF_SUFFIX.get(path.suffix.lower())
    if named is not None and named != fmt:
        raise ConfigError(f"the suffix {path.suffix} is that of {named} files, not {fmt}; name it "
                          f"{path.stem}{SUFFIXES[fmt]}, or export as {named}", path=path, field=field)


def export_model(net, path: str | Path, fmt: str = "pt2", *, batch: int = 2, atol: float = 1e-4) -> Path:
    """Write ``net`` to ``path`` in ``fmt``; raise if the exported model's probabilities differ from
    the eager model's by more than ``atol``."""
    check_output(path, fmt)
    module = _Exportable(net.eval()).eval()
    # crops as float in 0..255 (what the exported model takes; uint8 crops .float() first)
    example = torch.rand(batch, 3, 256, 256, generator=torch.Generator().manual_seed(0)) * 255
    with torch.inference_mode():
        expected = module(example)
    path = Path(path)
    with atomic_path(path) as tmp:
        if fmt == "torchscript":
            with torch.no_grad(), warnings.catch_warnings():
                # Shape checks inside the network become constants: right for fixed 256x256 crops.
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                traced = torch.jit.trace(module, example, check_trace=False)
            traced.save(str(tmp))
            got = torch.jit.load(str(tmp))(example)
        elif fmt == "pt2":
            batch_dim = torch.export.Dim("batch", min=1, max=4096)
            program = torch.export.export(module, (example,), dynamic_shapes={"x": {0: batch_dim}})
            torch.export.save(program, str(tmp))
            got = torch.export.load(str(tmp)).module()(example)
        else:
            try:
                import onnx  # noqa: F401
                import onnxscript  # noqa: F401 (torch's ONNX exporter is built on it)
            except ImportError as exc:
                raise HandvisError(f"ONNX export needs {exc.name}: {ONNX_INSTALL}") from None
            names = ["visibility_logits"] + (["presence_logits"] if module.presence else [])
            batch_dim = torch.export.Dim("batch", min=1, max=4096)
            with prepadded_convs(module, example), warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                torch.onnx.export(module, (example,), str(tmp), input_names=["crops"], output_names=names,
                                  dynamo=True, dynamic_shapes={"x": {0: batch_dim}}, verbose=False)
            got = None  # checked by onnxruntime when installed (below)
            try:
                import onnxruntime as ort
            except ImportError:
                pass
            else:
                try:
                    sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
                except Exception as exc:  # noqa: BLE001 (ORT raises its own untyped errors)
                    # A graph ONNX Runtime refuses (seen before prepadded_convs). Nothing is written.
                    raise HandvisError(f"ONNX Runtime cannot load the exported graph ({str(exc).splitlines()[0][:200]}); "
                                       "use --format pt2 or torchscript", path=path) from None
                outs = sess.run(None, {"crops": example.numpy()})
                got = tuple(torch.from_numpy(o) for o in outs) if module.presence else torch.from_numpy(outs[0])
        if got is not None:
            err = probability_difference(expected, got)
            if err > atol:
                raise HandvisError(f"the exported model's probabilities differ from the eager model's by {err:.2e} "
                                   f"(> {atol})", path=path)
    return path
