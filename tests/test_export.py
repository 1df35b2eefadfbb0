"""`handvis export`: exported files reproduce the eager model, for other batch sizes too."""
import pytest
import torch

import handvis
from handvis.errors import ConfigError
from handvis.inference.export import export_model


@pytest.fixture(scope="module")
def net():
    return handvis.load_model("synth")


@pytest.mark.parametrize("fmt", ["torchscript", "pt2"])
def test_export_round_trip(net, tmp_path, fmt):
    path = export_model(net, tmp_path / f"m.{fmt}", fmt)
    x = torch.randn(5, 3, 256, 256, generator=torch.Generator().manual_seed(1))
    loaded = torch.jit.load(str(path)) if fmt == "torchscript" else torch.export.load(str(path)).module()
    with torch.inference_mode():
        vis, pres = loaded(x)
        ref = net.forward_outputs(x)
    torch.testing.assert_close(vis, ref["visible"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(pres, ref["presence"], atol=1e-4, rtol=1e-4)


def test_unknown_format_is_a_clear_error(net, tmp_path):
    with pytest.raises(ConfigError, match="format"):
        export_model(net, tmp_path / "m.x", "tflite")


def test_exports_are_checked_on_probabilities():
    from handvis.inference.export import probability_difference

    logits = torch.tensor([[8.0, 0.0, -6.0]])
    # A kernel's rounding on a confident logit moves the probability by almost nothing: accepted.
    assert probability_difference(logits, logits + torch.tensor([[3e-4, 0, -3e-4]])) < 1e-4
    # A real disagreement at p = 0.5 is caught, in any output of a tuple.
    assert probability_difference((logits, logits), (logits, logits + torch.tensor([[0, 0.05, 0]]))) > 1e-2
