"""Broken weights are told apart from unsafe ones, and every argument is honoured or refused
(issue 13 points 9-11)."""
from __future__ import annotations

import argparse
import io
import json
import random
import zipfile

import pytest
import torch

from handvis import cli
from handvis.io import weights as W
from handvis.errors import CheckpointError, ConfigError, UnsafeCheckpointError
from handvis.models.heads import VisibilityHead
from handvis.models.net import ModelConfig, build_model, load_model


def unsafe_checkpoint(path):
    """An HVD-layout best.pt that also pickles an argparse.Namespace (weights_only refuses it)."""
    torch.save({"model": VisibilityHead(64).state_dict(), "config": {"model": {"backbone": "wilor"}},
                "head_only": True, "args": argparse.Namespace(model="wilor")}, path)
    return path


GARBAGE = [bytes(random.Random(seed).randrange(256) for _ in range(4096)) for seed in range(6)]


@pytest.mark.parametrize("content", GARBAGE                                          # random bytes
                         + [b"\x80\x02" + g for g in GARBAGE]                      # a legacy pickle's start
                         + [b""])
def test_a_corrupt_file_is_corrupt_not_unsafe(tmp_path, content):
    path = tmp_path / "broken.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError) as exc:
        W.read_checkpoint(path)
    assert not isinstance(exc.value, UnsafeCheckpointError)
    msg = str(exc.value)
    assert "broken.pt" in msg and ("corrupt" in msg or "truncated" in msg)
    assert "--trust-checkpoint" not in msg and "trust_checkpoint=True" not in msg  # trusting it would not help


def test_a_zip_with_a_garbage_pickle_is_corrupt(tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("archive/data.pkl", GARBAGE[0][:500])
        zf.writestr("archive/version", "3\n")
    (tmp_path / "z.pt").write_bytes(buf.getvalue())
    with pytest.raises(CheckpointError) as exc:
        W.read_checkpoint(tmp_path / "z.pt")
    assert not isinstance(exc.value, UnsafeCheckpointError)


def test_an_unsafe_pickle_is_still_unsafe_and_trust_loads_it(tmp_path):
    path = unsafe_checkpoint(tmp_path / "unsafe.pt")
    with pytest.raises(UnsafeCheckpointError):
        W.read_checkpoint(path)
    assert "model" in W.read_checkpoint(path, trust_checkpoint=True)
    legacy = tmp_path / "legacy.pt"
    torch.save({"a": torch.zeros(1), "n": argparse.Namespace(x=1)}, legacy, _use_new_zipfile_serialization=False)
    with pytest.raises(UnsafeCheckpointError):
        W.read_checkpoint(legacy)


def test_commands_name_only_flags_they_have(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HANDVIS_OFFLINE", "1")
    monkeypatch.delenv(W.TRUST_ENV, raising=False)
    unsafe = unsafe_checkpoint(tmp_path / "unsafe.pt")
    (tmp_path / "data").mkdir()
    # evaluate has --trust-checkpoint: the message names it.
    code = cli.main(["evaluate", str(unsafe), "--root", str(tmp_path / "data"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "--trust-checkpoint" in err and W.TRUST_ENV in err
    # train and extract do not: only the environment variable and the Python argument.
    for verb in ("train", "extract"):
        code = cli.main([verb, "hint", "model.backbone=resnet18", f"model.backbone_weights={unsafe}",
                         f"data.root={tmp_path / 'data'}", f"out={tmp_path / 'run'}", "--quiet"])
        err = capsys.readouterr().err
        assert code == 2 and W.TRUST_ENV in err and "--trust-checkpoint" not in err, err


def test_an_argument_that_cannot_be_honoured_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="head"):
        load_model("synth", head="/nonexistent")
    torch.manual_seed(0)
    folder = build_model(ModelConfig("tiny_cnn"), pretrained=False).save_pretrained(tmp_path / "m",
                                                                                    include_backbone=True)
    with pytest.raises(ConfigError, match="head"):
        load_model(folder, head=tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="backbone"):
        load_model(folder, backbone="resnet18.pth")
    assert load_model(folder).config.backbone == "tiny_cnn"


def test_a_folder_without_config_json_says_so(tmp_path):
    torch.manual_seed(0)
    folder = build_model(ModelConfig("tiny_cnn"), pretrained=False).save_pretrained(tmp_path / "m",
                                                                                    include_backbone=True)
    (folder / "config.json").unlink()
    with pytest.raises(CheckpointError) as exc:
        load_model(folder)
    assert "config.json" in str(exc.value) and "no such checkpoint file" not in str(exc.value)
    run = tmp_path / "run" / "seed0"
    (run / "best").mkdir(parents=True)
    (run / "best" / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="training run folder.*best"):
        load_model(run)


@pytest.mark.parametrize("key, value", [("hidden_dim", "abc"), ("hidden_dim", 0), ("dropout", "x"),
                                        ("presence", "yes"), ("backbone", 5), ("backbone_kwargs", [1])])
def test_wrong_types_in_config_json_name_the_field(tmp_path, key, value):
    torch.manual_seed(0)
    folder = build_model(ModelConfig("tiny_cnn"), pretrained=False).save_pretrained(tmp_path / "m",
                                                                                    include_backbone=True)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["model"][key] = value
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError) as exc:
        load_model(folder)
    assert f"model.{key}" in str(exc.value) and "config.json" in str(exc.value)


@pytest.mark.parametrize("key, value", [("hidden_dim", "abc"), ("dropout", "abc"), ("backbone", 3)])
def test_wrong_types_in_a_checkpoint_config_name_the_field(tmp_path, key, value):
    torch.save({"model": VisibilityHead(64).state_dict(), "config": {"model": {"backbone": "wilor", key: value}},
                "head_only": True}, tmp_path / "best.pt")
    with pytest.raises(CheckpointError) as exc:
        load_model(tmp_path / "best.pt")
    assert f"config.model.{key}" in str(exc.value) and "best.pt" in str(exc.value)


# ----------------------------------------------------------------------------- downloads (issue 14, point 5)

def test_an_unreachable_network_fails_fast_without_the_hub_client(tmp_path, monkeypatch):
    import socket

    from handvis.io import weight_cache as cache

    from handvis.models import hub
    from handvis.errors import WeightsNotFoundError

    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path))
    for var in ("HANDVIS_OFFLINE", "HF_HUB_OFFLINE", "HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy",
                "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)
    tried = []

    def no_network(address, timeout=None, *a, **k):
        tried.append((address, timeout))
        raise socket.gaierror(-3, "Temporary failure in name resolution")
    monkeypatch.setattr(socket, "create_connection", no_network)
    monkeypatch.setattr(cache, "_fetch", lambda *a, **k: pytest.fail("the client must not be tried (it retries)"))
    with pytest.raises(WeightsNotFoundError) as exc:
        hub.download("detector.pt")
    msg = str(exc.value)
    assert "cannot reach huggingface.co:443" in msg and "HANDVIS_OFFLINE=1" in msg
    assert len(tried) == 2 and all(t <= 5 for _, t in tried)  # one short attempt per source, no retry loop


def test_offline_yolo_names_the_missing_package_before_the_weights(tmp_path, monkeypatch):
    from handvis.detectors import make_detector, ultralytics_available

    if ultralytics_available():
        pytest.skip("ultralytics is installed here")
    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path))
    monkeypatch.setenv("HANDVIS_OFFLINE", "1")
    with pytest.raises(ConfigError, match="ultralytics") as exc:
        make_detector("yolo")
    assert "detector.pt" not in str(exc.value)
