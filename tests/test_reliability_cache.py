"""Weights in a read-only cache are usable and the cache is never written; a file that is no
checkpoint at all is called exactly that, never met with advice to run its code (reliability
round 3)."""
from __future__ import annotations

import hashlib
import os
import random
import stat

import pytest
import torch

from handvis import cli
from handvis.errors import CheckpointError, UnsafeCheckpointError
from handvis.io import weight_cache as C
from handvis.io import weights as W
from handvis.models.backbones.registry import weights_ref
from handvis.models.net import load_model
from tests.test_reliability_weights import unsafe_checkpoint


def snapshot(folder):
    """Every file in ``folder`` with its size, mtime and mode: what "nothing was written" means."""
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns, stat.S_IMODE(p.stat().st_mode))
            for p in sorted(folder.iterdir())}


@pytest.fixture
def read_only_cache(tmp_path, monkeypatch):
    """A cache holding two published files (one with a known sha256, one with the record of its download,
    made stale by a copy), then made read-only: 0o444 files in a 0o555 folder."""
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("HANDVIS_CACHE", str(cache))
    monkeypatch.setenv("HANDVIS_OFFLINE", "1")
    monkeypatch.setattr(C, "_verified", {})  # a fresh process: nothing verified yet
    known = b"known weights " * 1000
    entry = C.HubFile(name="ro-known.bin", sources=(C.Source(url="http://127.0.0.1:9/ro-known.bin"),),
                      sha256=hashlib.sha256(known).hexdigest())
    monkeypatch.setitem(C.REGISTRY, entry.name, entry)
    (cache / entry.name).write_bytes(known)
    unknown = b"downloaded once " * 1000
    (cache / "best.pt").write_bytes(unknown)  # best.pt: no published sha256, so the download recorded one
    (cache / "best.pt.sha256").write_text(f"{hashlib.sha256(unknown).hexdigest()}  best.pt  {len(unknown)}  1\n")
    for p in cache.iterdir():
        p.chmod(0o444)
    cache.chmod(0o555)
    yield cache
    cache.chmod(0o755)
    for p in cache.iterdir():
        p.chmod(0o644)


def test_a_read_only_cache_holding_the_weights_is_used_without_writing(read_only_cache):
    cache = read_only_cache
    before = snapshot(cache)
    for _ in range(2):  # the second use is answered from this process's record (no re-hash, no sidecar)
        assert C.resolve("ro-known.bin") == cache / "ro-known.bin"
        assert C.resolve("best.pt") == cache / "best.pt"
    assert weights_ref(cache / "ro-known.bin", "ro-known.bin")["sha256"] == C.REGISTRY["ro-known.bin"].sha256
    # As root, chmod stops no write: the real property is that nothing in the folder was created or changed.
    assert snapshot(cache) == before, "the read-only cache was written to"
    if os.geteuid() != 0:
        with pytest.raises(PermissionError):  # the fixture really is read-only for this user
            (cache / "probe").write_bytes(b"")


def test_a_corrupt_file_in_a_read_only_cache_is_still_caught(read_only_cache, monkeypatch):
    cache = read_only_cache
    entry = C.REGISTRY["ro-known.bin"]
    monkeypatch.setitem(C.REGISTRY, "ro-known.bin", C.HubFile(name=entry.name, sources=entry.sources,
                                                              sha256="0" * 64))
    before = snapshot(cache)
    with pytest.raises(CheckpointError, match="does not match the published"):
        C.resolve("ro-known.bin")
    assert snapshot(cache) == before


def test_a_writable_cache_still_keeps_the_sidecar(tmp_path, monkeypatch):
    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path))
    monkeypatch.setattr(C, "_verified", {})
    (tmp_path / "best.pt").write_bytes(b"x" * 100)
    C.resolve("best.pt")
    assert (tmp_path / "best.pt.sha256").read_text().split()[0] == C.sha256_file(tmp_path / "best.pt")
    assert C.writable_dir(tmp_path)
    tmp_path.chmod(0o555)
    try:
        assert not C.writable_dir(tmp_path)  # for root too: its mode says read-only
    finally:
        tmp_path.chmod(0o755)


# ----------------------------------------------------------------------------- not a checkpoint at all

NOT_CHECKPOINTS = {
    "random.pt": bytes(random.Random(7).getrandbits(8) for _ in range(4096)),
    "notes.pt": b"these are my notes about the model\nnot weights\n",
    "empty.pt": b"",
    "image.pt": b"\x89PNG\r\n\x1a\n" + b"\x00" * 64,
}


@pytest.mark.parametrize("name", sorted(NOT_CHECKPOINTS))
def test_a_file_that_is_no_checkpoint_is_called_that(tmp_path, name, capsys):
    path = tmp_path / name
    path.write_bytes(NOT_CHECKPOINTS[name])
    for call in (lambda: W.read_checkpoint(path), lambda: load_model(path), lambda: load_model(str(path))):
        with pytest.raises(CheckpointError) as exc:
            call()
        msg = str(exc.value)
        assert not isinstance(exc.value, UnsafeCheckpointError)
        assert f"{name} is not a PyTorch checkpoint" in msg and "\n" not in msg
        assert ("it starts with" in msg) or ("empty" in msg)
        assert "trust" not in msg.replace(str(tmp_path), "").lower() and "HANDVIS_TRUST" not in msg
    code = cli.main(["convert", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and f"{name} is not a PyTorch checkpoint" in err
    assert "trust" not in err.replace(str(tmp_path), "").lower()
    assert err.count("\n") == 1 and "Traceback" not in err


def test_the_text_a_file_starts_with_is_shown(tmp_path):
    (tmp_path / "x.pt").write_text("<!DOCTYPE html><html>Sign in to continue</html>\n")  # a login page saved as .pt
    with pytest.raises(CheckpointError, match=r"x.pt is not a PyTorch checkpoint \(it starts with text '<!DOCTYPE"):
        W.read_checkpoint(tmp_path / "x.pt")
    (tmp_path / "lfs.pt").write_text("version https://git-lfs.github.com/spec/v1\noid sha256:abc\nsize 12\n")
    with pytest.raises(CheckpointError, match="lfs.pt is not a PyTorch checkpoint but a Git LFS pointer"):
        load_model(tmp_path / "lfs.pt")


def test_trust_advice_only_for_a_valid_pickle_that_weights_only_refuses(tmp_path):
    with pytest.raises(UnsafeCheckpointError, match="trust_checkpoint=True"):
        W.read_checkpoint(unsafe_checkpoint(tmp_path / "unsafe.pt"))
    (tmp_path / "fake.pt").write_bytes(b"\x80\x02" + bytes(range(256)) * 4)  # a pickle's start, then garbage
    with pytest.raises(CheckpointError) as exc:
        W.read_checkpoint(tmp_path / "fake.pt")
    msg = str(exc.value).replace(str(tmp_path), "")  # (the test's own folder name has "trust" in it)
    assert not isinstance(exc.value, UnsafeCheckpointError) and "trust_checkpoint" not in msg
    assert "HANDVIS_TRUST" not in msg and "corrupt" in msg
    good = tmp_path / "good.pt"
    torch.save({"w": torch.zeros(2)}, good)
    assert W.checkpoint_kind(good) == "zip" and torch.equal(W.read_checkpoint(good)["w"], torch.zeros(2))
    legacy = tmp_path / "legacy.pt"
    torch.save({"w": torch.ones(2)}, legacy, _use_new_zipfile_serialization=False)
    assert W.checkpoint_kind(legacy) == "pickle" and torch.equal(W.read_checkpoint(legacy)["w"], torch.ones(2))
    from safetensors.torch import save_file

    st = tmp_path / "weights.pt"  # safetensors under another suffix is read as what it is
    save_file({"w": torch.full((2,), 3.0)}, str(st))
    assert W.checkpoint_kind(st) == "safetensors" and torch.equal(W.read_checkpoint(st)["w"], torch.full((2,), 3.0))
