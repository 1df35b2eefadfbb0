"""``--dtype auto``: bf16 only where the device runs it natively, else fp32; an explicit bf16 where it
is emulated gets one warning (reliability round 3). No timing here: benchmarks/dtype_auto.py measures."""
from __future__ import annotations

import warnings

import pytest
import torch

from handvis import cli
from handvis.errors import ConfigError
from handvis.io import devices as D
from handvis.inference.pipeline import HandVisibilityPipeline
from handvis.models.net import load_model
from tests.helpers import tiny_net


@pytest.mark.parametrize("capability, native", [
    ("AVX2", False), ("DEFAULT", False), ("AVX512", False), ("NO AVX", False), ("", False),
    ("AVX512 AVX512_BF16", True), ("AVX512_BF16", True), ("avx512-bf16", True), ("AMX_BF16", True),
    ("AVX512 AMX_TILE", True), ("avx2,amx_bf16", True),
])
def test_auto_picks_bf16_only_on_a_cpu_that_runs_it(capability, native):
    assert D.auto_dtype("cpu", cpu_capability=capability) == (torch.bfloat16 if native else torch.float32)
    assert D.cpu_runs_natively(torch.bfloat16, capability) is native
    assert D.cpu_runs_natively(torch.float32, capability)


def test_auto_on_cuda_follows_its_bf16_support_and_mps_is_fp32():
    assert D.auto_dtype(torch.device("cuda"), cuda_bf16=True) == torch.bfloat16
    assert D.auto_dtype(torch.device("cuda"), cuda_bf16=False) == torch.float32
    assert D.auto_dtype(torch.device("mps")) == torch.float32


def test_this_machines_capability_string_is_what_auto_reads(monkeypatch):
    cap = D.cpu_capability()
    assert cap.split()[0] == torch.backends.cpu.get_cpu_capability()
    assert D.auto_dtype("cpu") == D.auto_dtype("cpu", cpu_capability=cap)
    assert D.resolve_dtype("auto", "cpu") == D.auto_dtype("cpu")
    monkeypatch.setattr(D, "cpu_capability", lambda: "AVX512 AVX512_BF16 AMX_TILE")
    assert D.resolve_dtype("auto") == torch.bfloat16
    monkeypatch.setattr(D, "cpu_capability", lambda: "AVX2")
    assert D.resolve_dtype("AUTO", "cpu") == torch.float32


def test_explicit_bf16_where_it_is_emulated_warns_once(monkeypatch):
    monkeypatch.setattr(D, "cpu_capability", lambda: "AVX2")
    monkeypatch.setattr(D, "_warned", set())
    with pytest.warns(D.EmulatedDtypeWarning, match=r"dtype bf16: this CPU \(AVX2\) has no native bf16") as rec:
        assert D.resolve_dtype("bf16", "cpu") == torch.bfloat16
        assert D.resolve_dtype(torch.bfloat16, "cpu") == torch.bfloat16  # the second time: quiet
    assert len([w for w in rec if issubclass(w.category, D.EmulatedDtypeWarning)]) == 1
    assert "\n" not in str(rec[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        D.resolve_dtype("fp32", "cpu")
        D.resolve_dtype("auto", "cpu")
        monkeypatch.setattr(D, "cpu_capability", lambda: "AVX512 AVX512_BF16")
        monkeypatch.setattr(D, "_warned", set())
        D.resolve_dtype("bf16", "cpu")  # native: no warning


def test_auto_in_the_python_api_and_bad_dtypes(monkeypatch):
    monkeypatch.setattr(D, "cpu_capability", lambda: "AVX2")
    net = load_model("lite", dtype="auto")
    assert net.backbone_dtype == torch.float32
    pipe = HandVisibilityPipeline(tiny_net(), None, dtype="auto")
    assert pipe.dtype == torch.float32
    monkeypatch.setattr(D, "cpu_capability", lambda: "AMX_BF16")
    assert HandVisibilityPipeline(tiny_net(), None, dtype="auto").dtype == torch.bfloat16
    for bad in ("fp8", 16, torch.int8):
        with pytest.raises(ConfigError, match="auto, fp32, bf16 or fp16") as exc:
            D.resolve_dtype(bad)
        assert exc.value.field == "dtype"


def test_the_inference_verbs_default_to_auto_and_warn_on_one_line(tmp_path, model_dir, capsys, monkeypatch):
    import argparse

    from handvis.cli import predict as predict_cli
    from handvis.cli import serve as serve_cli

    for module in (predict_cli, serve_cli):
        p = argparse.ArgumentParser()
        module.add_arguments(p)
        defaults = p.parse_args(["x"] if module is predict_cli else [])
        assert defaults.dtype == "auto"
    monkeypatch.setattr(D, "cpu_capability", lambda: "AVX2")
    monkeypatch.setattr(D, "_warned", set())
    from tests.test_reliability_predict import write
    from tests.test_pipeline import scene

    write(tmp_path / "a.png", scene(0)[0])
    code = cli.main(["predict", str(tmp_path / "a.png"), "--out", str(tmp_path / "out"), "--model", str(model_dir),
                     "--detector", "whole", "--dtype", "bf16"])
    err = capsys.readouterr().err
    assert code == 0
    lines = [line for line in err.splitlines() if "emulated" in line]
    assert lines == ["handvis predict: warning: dtype bf16: this CPU (AVX2) has no native bf16, so it is emulated "
                     "and runs several times slower than fp32; dtype auto (--dtype auto) picks fp32 here"], err


def test_resumed_runs_from_before_auto_still_match(tmp_path, monkeypatch):
    import argparse

    from handvis.cli import predict as predict_cli

    monkeypatch.setattr(D, "cpu_capability", lambda: "AVX2")
    p = argparse.ArgumentParser()
    predict_cli.add_arguments(p)
    assert predict_cli.run_settings(p.parse_args(["v.mp4"]))["dtype"] is None  # what the default recorded before
    assert predict_cli.run_settings(p.parse_args(["v.mp4", "--dtype", "bf16"]))["dtype"] == "bf16"
    monkeypatch.setattr(D, "cpu_capability", lambda: "AMX_BF16")
    assert predict_cli.run_settings(p.parse_args(["v.mp4"]))["dtype"] == "bf16"  # another precision: refused
