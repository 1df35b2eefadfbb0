"""Convert MediaPipe's hand landmark network (hand_landmark_full.tflite) to handvis assets.

Dev-time only; run once and commit the result.  At run time handvis rebuilds the
network in PyTorch from the files written here (see handvis.models.mediapipe_hand)
and never needs TFLite, mediapipe or the network.

Writes
  src/handvis/assets/mediapipe_hand/graph.json          layer list (op, tensors, shapes, stride, activation)
  src/handvis/assets/mediapipe_hand/model.safetensors   weights in PyTorch layouts (OIHW, fp16 as stored)
  tests/data/mediapipe_hand_golden.npz                  interpreter outputs for fixed inputs (needs ai_edge_litert)

Needs (in a scratch venv, not the package's): `tflite` (flatbuffer schema), numpy,
safetensors; `ai-edge-litert==2.3.0` and opencv for the golden fixture.

    python tools/convert_mediapipe_hand.py                 # pip-downloads mediapipe==0.10.14 (--no-deps)
    python tools/convert_mediapipe_hand.py --wheel W.whl   # or --tflite hand_landmark_full.tflite
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

MEDIAPIPE_VERSION = "0.10.14"
TFLITE_MEMBER = "mediapipe/modules/hand_landmark/hand_landmark_full.tflite"
TFLITE_SHA256 = "11c272b891e1a99ab034208e23937a8008388cf11ed2a9d776ed3d01d0ba00e3"
REPO = Path(__file__).resolve().parents[1]
ASSETS = REPO / "src" / "handvis" / "assets" / "mediapipe_hand"
FIXTURE = REPO / "tests" / "data" / "mediapipe_hand_golden.npz"

# Graph outputs by name, checked against the FC weight names below.
OUTPUT_NAMES = {"Identity": "landmarks", "Identity_1": "hand_flag",
                "Identity_2": "handedness", "Identity_3": "world_landmarks"}
HEAD_WEIGHT_TAG = {"landmarks": "conv_landmarks", "hand_flag": "conv_handflag",
                   "handedness": "conv_handedness", "world_landmarks": "conv_world_landmarks"}
GOLDEN_SEEDS = (0, 1)
GOLDEN_CHANNELS = np.arange(0, 1152, 18)  # 64 channels of the 7x7 map kept verbatim


# ---------------------------------------------------------------- finding the file

def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def read_tflite(tflite: Path | None, wheel: Path | None) -> bytes:
    """The model bytes, from a .tflite, a wheel, or a fresh `pip download`; sha-checked."""
    if tflite is not None:
        data = tflite.read_bytes()
    else:
        if wheel is None:
            tmp = Path(tempfile.mkdtemp(prefix="mpwheel_"))
            subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "-q",
                            f"mediapipe=={MEDIAPIPE_VERSION}", "-d", str(tmp)], check=True)
            wheel = next(tmp.glob("mediapipe-*.whl"))
        with zipfile.ZipFile(wheel) as zf:
            data = zf.read(TFLITE_MEMBER)
    digest = sha256(data)
    if digest != TFLITE_SHA256:
        sys.exit(f"unexpected sha256 {digest} (want {TFLITE_SHA256}); is this mediapipe {MEDIAPIPE_VERSION}?")
    return data


# ---------------------------------------------------------------- parsing

def parse(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """Walk the flatbuffer: (graph description, weights in PyTorch layouts).

    Weights are read straight from the flatbuffer buffers (not from an interpreter,
    whose XNNPACK delegate makes the dequantized fp16 tensors read back as garbage).
    """
    import tflite

    model = tflite.Model.GetRootAsModel(data, 0)
    sg = model.Subgraphs(0)
    opname = {v: k for k, v in vars(tflite.BuiltinOperator).items() if not k.startswith("_")}
    np_dtype = {tflite.TensorType.FLOAT32: np.float32, tflite.TensorType.FLOAT16: np.float16,
                tflite.TensorType.INT32: np.int32}

    def tname(t: int) -> str:
        return sg.Tensors(t).Name().decode()

    def shape(t: int) -> list[int]:
        return [int(s) for s in sg.Tensors(t).ShapeAsNumpy()]

    def const(t: int) -> np.ndarray | None:
        tensor = sg.Tensors(t)
        buf = model.Buffers(tensor.Buffer())
        if buf is None or buf.DataLength() == 0:
            return None
        return np.frombuffer(buf.DataAsNumpy().tobytes(), dtype=np_dtype[tensor.Type()]).reshape(shape(t))

    # DEQUANTIZE(fp16 const) -> fp32 tensor: resolve to the stored fp16 array
    consts: dict[int, np.ndarray] = {}
    ops = []
    for i in range(sg.OperatorsLength()):
        op = sg.Operators(i)
        code = model.OperatorCodes(op.OpcodeIndex())
        name = opname[max(code.BuiltinCode(), code.DeprecatedBuiltinCode())]
        ins, outs = [int(t) for t in op.InputsAsNumpy()], [int(t) for t in op.OutputsAsNumpy()]
        if name == "DEQUANTIZE":
            arr = const(ins[0])
            assert arr is not None and arr.dtype == np.float16, tname(ins[0])
            consts[outs[0]] = arr
        else:
            ops.append((i, name, ins, outs, op))

    def weight(t: int) -> np.ndarray:
        if t in consts:
            return consts[t]
        arr = const(t)
        if arr is None:
            raise ValueError(f"tensor {t} {tname(t)} is not a constant")
        return arr

    act_name = {tflite.ActivationFunctionType.NONE: "none", tflite.ActivationFunctionType.RELU: "relu",
                tflite.ActivationFunctionType.RELU6: "relu6"}
    graph_in, graph_out = int(sg.Inputs(0)), [int(t) for t in sg.OutputsAsNumpy()]
    key = {graph_in: "input"}  # tflite tensor id -> name used in graph.json

    def ref(t: int) -> str:
        return key.setdefault(t, f"t{t}")

    layers, weights = [], {}
    n_conv = 0
    features = None
    for i, name, ins, outs, op in ops:
        bo = op.BuiltinOptions()
        if name in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            opt = tflite.Conv2DOptions() if name == "CONV_2D" else tflite.DepthwiseConv2DOptions()
            opt.Init(bo.Bytes, bo.Pos)
            assert opt.Padding() == tflite.Padding.SAME, f"op {i}: only SAME padding is handled"
            assert opt.DilationHFactor() == opt.DilationWFactor() == 1, f"op {i}: dilation"
            assert opt.StrideH() == opt.StrideW(), f"op {i}: non-square stride"
            w = weight(ins[1])
            if name == "CONV_2D":  # OHWI -> OIHW
                w_t = np.ascontiguousarray(w.transpose(0, 3, 1, 2))
                groups = 1
            else:  # 1HWC -> C1HW (depth multiplier 1)
                assert opt.DepthMultiplier() == 1, f"op {i}: depth multiplier"
                w_t = np.ascontiguousarray(w.transpose(3, 0, 1, 2))
                groups = w_t.shape[0]
            lname = f"conv{n_conv}"
            n_conv += 1
            weights[f"{lname}.weight"] = w_t
            weights[f"{lname}.bias"] = weight(ins[2])
            in_ch = shape(ins[0])[3]
            layers.append({"op": "conv", "name": lname, "inputs": [ref(ins[0])], "output": ref(outs[0]),
                           "in_channels": in_ch, "out_channels": int(w_t.shape[0]),
                           "kernel": int(w_t.shape[2]), "stride": int(opt.StrideH()), "groups": groups,
                           "padding": "same", "activation": act_name[opt.FusedActivationFunction()],
                           "out_shape_nhwc": shape(outs[0]), "tflite_name": tname(outs[0])})
        elif name == "ADD":
            opt = tflite.AddOptions()
            opt.Init(bo.Bytes, bo.Pos)
            assert shape(ins[0]) == shape(ins[1]), f"op {i}: broadcasting add"
            layers.append({"op": "add", "inputs": [ref(ins[0]), ref(ins[1])], "output": ref(outs[0]),
                           "activation": act_name[opt.FusedActivationFunction()]})
        elif name == "MEAN":
            axes = sorted(int(a) for a in const(ins[1]).ravel())
            assert axes == [1, 2], f"op {i}: MEAN over {axes}"
            features = ref(ins[0])
            layers.append({"op": "global_avg_pool", "inputs": [features], "output": ref(outs[0])})
        elif name == "FULLY_CONNECTED":
            opt = tflite.FullyConnectedOptions()
            opt.Init(bo.Bytes, bo.Pos)
            head = None
            out_t = outs[0]
            # the head is named by the graph output it feeds (directly or via LOGISTIC)
            for j, n2, ins2, outs2, _ in ops:
                if n2 == "LOGISTIC" and ins2[0] == out_t:
                    out_t = outs2[0]
            head = OUTPUT_NAMES[tname(out_t)]
            wname = tname(ins[1]) + tname(ins[2]) + tname(outs[0])
            assert HEAD_WEIGHT_TAG[head] in wname, f"op {i}: head {head} but tensors say {wname}"
            weights[f"{head}.weight"] = weight(ins[1])
            weights[f"{head}.bias"] = weight(ins[2])
            layers.append({"op": "linear", "name": head, "inputs": [ref(ins[0])], "output": ref(outs[0]),
                           "in_features": int(weights[f"{head}.weight"].shape[1]),
                           "out_features": int(weights[f"{head}.weight"].shape[0]),
                           "activation": act_name[opt.FusedActivationFunction()]})
        elif name == "LOGISTIC":
            layers.append({"op": "sigmoid", "inputs": [ref(ins[0])], "output": ref(outs[0])})
        else:
            raise ValueError(f"op {i}: {name} is not handled by this converter")

    outputs = {}
    for t in graph_out:
        outputs[OUTPUT_NAMES[tname(t)]] = ref(t)
    graph = {
        "source": {"package": f"mediapipe=={MEDIAPIPE_VERSION}", "file": TFLITE_MEMBER,
                   "sha256": TFLITE_SHA256, "license": "Apache-2.0"},
        "input": {"name": "input", "shape_nchw": [1, 3] + shape(graph_in)[1:3], "channels": "RGB",
                  "range": [0.0, 1.0]},
        "features": features,
        "feature_shape_nchw": [1, shape_of(layers, features)[3]] + shape_of(layers, features)[1:3],
        "outputs": outputs,
        "layers": layers,
    }
    return graph, weights


def shape_of(layers: list[dict], tensor: str) -> list[int]:
    for layer in layers:
        if layer["output"] == tensor:
            return layer["out_shape_nhwc"]
    raise KeyError(tensor)


def dump_graph(graph: dict) -> str:
    """JSON with one layer per line, so diffs of a re-conversion stay readable."""
    head = {k: v for k, v in graph.items() if k != "layers"}
    body = json.dumps(head, indent=1)[:-2]
    lines = ",\n  ".join(json.dumps(layer) for layer in graph["layers"])
    return f'{body},\n "layers": [\n  {lines}\n ]\n}}\n'


# ---------------------------------------------------------------- golden fixture

def golden_inputs() -> dict[str, np.ndarray]:
    """Fixed inputs (N, 224, 224, 3) float32 in [0, 1]; regenerated identically by the test."""
    out = {f"seed{s}": np.random.default_rng(s).random((1, 224, 224, 3), dtype=np.float32) for s in GOLDEN_SEEDS}
    out["hand"] = cartoon_hand(224)[None].astype(np.float32) / 255.0
    return out


def cartoon_hand(size: int = 224) -> np.ndarray:
    """(size, size, 3) uint8 RGB: skin-coloured palm ellipse + 5 thick fingers on a grey background."""
    import cv2

    s = size / 224.0
    img = np.full((size, size, 3), (90, 110, 130), np.uint8)
    skin = (224, 172, 140)
    c = (int(112 * s), int(140 * s))
    cv2.ellipse(img, c, (int(42 * s), int(50 * s)), 0, 0, 360, skin, -1, cv2.LINE_AA)
    tips = [(40, 110), (78, 40), (108, 28), (138, 36), (166, 62)]
    bases = [(78, 140), (92, 100), (110, 94), (128, 98), (146, 110)]
    for (bx, by), (tx, ty), width in zip(bases, tips, (20, 17, 18, 17, 15)):
        cv2.line(img, (int(bx * s), int(by * s)), (int(tx * s), int(ty * s)), skin, int(width * s), cv2.LINE_AA)
    return img


def interpreter(model_path: str, xnnpack: bool = False):
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    kw = {} if xnnpack else {"experimental_op_resolver_type": OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES,
                             "experimental_preserve_all_tensors": True}
    interp = Interpreter(model_path=model_path, **kw)
    interp.allocate_tensors()
    return interp


def run_reference(interp, graph: dict, x_nhwc: np.ndarray) -> dict[str, np.ndarray]:
    """Interpreter outputs for one (1, 224, 224, 3) input: 4 heads + the 7x7 map (NHWC)."""
    interp.set_tensor(interp.get_input_details()[0]["index"], x_nhwc)
    interp.invoke()
    out = {head: interp.get_tensor(int(t[1:])).copy() for head, t in graph["outputs"].items()}
    out["features"] = interp.get_tensor(int(graph["features"][1:])).copy()
    return out


def write_golden(model_path: str, graph: dict, path: Path) -> None:
    interp = interpreter(model_path)
    arrays = {"channels": GOLDEN_CHANNELS, "hand_image": cartoon_hand(224)}
    for name, x in golden_inputs().items():
        ref = run_reference(interp, graph, x)
        feat = ref.pop("features")[0]  # (7, 7, 1152)
        for head, v in ref.items():
            arrays[f"{name}/{head}"] = v.reshape(-1).astype(np.float32)
        arrays[f"{name}/input_sum"] = np.float64(x.astype(np.float64).sum())
        arrays[f"{name}/feat_mean_c"] = feat.mean(axis=(0, 1)).astype(np.float32)  # (1152,)
        arrays[f"{name}/feat_max_c"] = feat.max(axis=(0, 1)).astype(np.float32)
        arrays[f"{name}/feat_sub"] = np.ascontiguousarray(feat[:, :, GOLDEN_CHANNELS].transpose(2, 0, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".npz", delete=False) as f:
        np.savez_compressed(f, **arrays)
    Path(f.name).chmod(0o644)
    Path(f.name).replace(path)


# ---------------------------------------------------------------- main

NOTICE = """\
The files graph.json and model.safetensors in this folder are a format conversion of
hand_landmark_full.tflite (sha256 {sha}) from the mediapipe {version} wheel
(file {member}), Copyright The MediaPipe Authors, released under the Apache License 2.0
(https://www.apache.org/licenses/LICENSE-2.0).

Changes: the weights were read from the TFLite flatbuffer and stored in PyTorch layouts
(OIHW convolution kernels, fp16 values unchanged); the graph was written as a JSON layer
list. No weights were retrained or altered. Converted by tools/convert_mediapipe_hand.py.
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--tflite", type=Path, help="hand_landmark_full.tflite")
    src.add_argument("--wheel", type=Path, help=f"mediapipe-{MEDIAPIPE_VERSION} wheel")
    p.add_argument("--out", type=Path, default=ASSETS)
    p.add_argument("--fixture", type=Path, default=FIXTURE)
    p.add_argument("--no-fixture", action="store_true", help="skip the golden fixture (no ai_edge_litert)")
    args = p.parse_args(argv)

    from safetensors.numpy import save_file

    data = read_tflite(args.tflite, args.wheel)
    graph, weights = parse(data)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "graph.json").write_text(dump_graph(graph))
    save_file(weights, str(args.out / "model.safetensors"),
              # one key: safetensors orders several keys at random, and re-runs should be byte-identical
              metadata={"source": f"mediapipe=={MEDIAPIPE_VERSION} {TFLITE_MEMBER} sha256:{TFLITE_SHA256} "
                                  "Apache-2.0"})
    (args.out / "NOTICE").write_text(NOTICE.format(sha=TFLITE_SHA256, version=MEDIAPIPE_VERSION, member=TFLITE_MEMBER))
    for f in args.out.iterdir():
        f.chmod(0o644)  # safetensors/tempfile write 0600; package data should be world-readable
    n_params = sum(w.size for w in weights.values())
    print(f"{len(graph['layers'])} layers, {len(weights)} tensors, {n_params} parameters -> {args.out}")

    if not args.no_fixture:
        with tempfile.NamedTemporaryFile(suffix=".tflite", delete=False) as f:
            f.write(data)
        write_golden(f.name, graph, args.fixture)
        Path(f.name).unlink()
        print(f"golden fixture -> {args.fixture}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
