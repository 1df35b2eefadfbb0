"""ONNX export of TFLite-style convolutions: pre-padded weights, and a file ONNX Runtime loads.

The full 'synth' model (whose padded-weight graph ONNX Runtime refused before ``prepadded_convs``)
takes minutes to export, so it is checked by hand (README); here a small net of the same layers
goes through the same path.
"""
from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from handvis.inference.export import export_model, prepadded_convs
from handvis.models.mediapipe_hand import SameConv2d


class SmallNet(torch.nn.Module):
    """Stride-2 SAME convolutions (the ones that pad their weight) and a 21-logit output."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.config = SimpleNamespace(presence=False)
        self.body = torch.nn.Sequential(SameConv2d(3, 8, 3, 2, 1, "relu"), SameConv2d(8, 8, 3, 2, 8, "relu6"),
                                        SameConv2d(8, 21, 5, 2, 1, "none"))

    def forward_outputs(self, x):
        return {"visible": self.body(x).mean(dim=(2, 3))}

    def forward(self, x):
        return self.forward_outputs(x)["visible"]


def test_prepadded_convs_keep_the_outputs_and_restore_the_modules():
    net = SmallNet().eval()
    x = torch.randn(2, 3, 256, 256)
    with torch.inference_mode():
        expected = net.forward_outputs(x)["visible"]
    with prepadded_convs(net, x):
        assert any("forward" in vars(m) for m in net.modules())  # patched
        with torch.inference_mode():
            got = net.forward_outputs(x)["visible"]
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)
    assert not any("forward" in vars(m) or "_weight_padded" in m._buffers for m in net.modules())


@pytest.mark.slow  # about a minute on 2 busy cores (torch.export + onnxscript); skipped without the extra
def test_onnx_export_loads_in_onnx_runtime(tmp_path):
    for name in ("onnx", "onnxscript", "onnxruntime"):
        pytest.importorskip(name, reason="the onnx extra is not installed (pip install -e '.[onnx]')")
    out = export_model(SmallNet().eval(), tmp_path / "small.onnx", "onnx")  # raises if ORT refuses or differs
    import onnxruntime as ort

    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    (logits,) = sess.run(None, {"crops": torch.randn(3, 3, 256, 256).numpy()})  # another batch size
    assert logits.shape == (3, 21)
