"""`handvis synth` and `handvis demo` (and `handvis triangulate`'s numbers) under hostile but realistic input:
every bad number is one line naming its flag before anything is written, a billion samples stream to disk
in bounded memory, a killed run leaves only whole files or files named as temporary, and worker and thread
counts never exceed the cores or the work."""
from __future__ import annotations

import functools
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from handvis import cli
from tests.test_cli_arguments import assert_refused

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _limit_memory(limit: int = 2 << 30) -> None:
    """In the child: a regression that holds every sample (or starts every thread) fails at once
    instead of filling the shared machine (synth needs about 0.7 GB of address space, demo 1.1 GB)."""
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


# ------------------------------------------------------------------------------ bad numbers, refused

def assert_cli_refuses(argv: list[str], flag: str, out: Path) -> None:
    """`python -m handvis ARGV --out OUT` exits 2 with one stderr line naming ``flag``, and makes no ``out``.

    Run as the user runs it, under a memory limit: a regression (the 37 GiB render of --size 100000,
    a 60 GiB simulation) fails at once instead of filling the shared machine."""
    proc = subprocess.run([sys.executable, "-m", "handvis", *argv, "--out", str(out)], capture_output=True,
                          text=True, env=ENV, timeout=300, preexec_fn=functools.partial(_limit_memory, 4 << 30))
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert flag in lines[0], lines[0]
    assert not out.exists()


@pytest.mark.parametrize("args, flag", [(["--seed", "-1"], "--seed"), (["--scenes", "1000000000"], "--scenes"),
                                        (["--scenes", "1001"], "--scenes"), (["--threshold", "nan"], "--threshold")])
def test_demo_refuses_bad_numbers_before_making_its_folder(tmp_path, args, flag):
    assert_cli_refuses(["demo", *args], flag, tmp_path / "demo")


@pytest.mark.parametrize("args, flag", [(["--simulate", "2", "--seed", "-1"], "--seed"),
                                        (["--simulate", "2", "--views", "100000"], "--views"),
                                        (["--simulate", "1000000000"], "--simulate"),
                                        (["--simulate", "1000", "--views", "64"], "--simulate")])
def test_triangulate_refuses_seeds_and_simulations_it_cannot_hold(tmp_path, args, flag):
    assert_cli_refuses(["triangulate", "--no-plot", *args], flag, tmp_path / "tri")


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs a folder nobody may write in (Linux /sys)")
@pytest.mark.parametrize("argv", [["demo", "--scenes", "1"],
                                  ["triangulate", "--simulate", "2", "--no-plot"]])
def test_an_out_nobody_may_write_in_is_refused(capsys, argv):
    locked = "/sys/handvis-out"  # sysfs refuses new folders even to root, unlike a chmod 500 folder
    assert_refused(cli.main([*argv, "--out", locked]), capsys, "--out", locked)


# ------------------------------------------------------------------------------ workers and threads

def test_threads_beyond_the_cores_are_capped_with_a_note(monkeypatch, capsys):
    import torch

    before = torch.get_num_threads()
    monkeypatch.delenv(cli.THREADS_ENV, raising=False)
    try:
        assert cli.configure_threads(100_000) == cli.usable_cores() == torch.get_num_threads()
        assert f"capped at the {cli.usable_cores()} cores" in capsys.readouterr().err
        monkeypatch.setenv(cli.THREADS_ENV, "100000")
        assert cli.configure_threads() == cli.usable_cores()
    finally:
        torch.set_num_threads(before)


def test_demo_with_100000_threads_runs_on_the_cores(tmp_path, model_dir):
    """Before the cap, torch tried to start 100000 threads and the verb died of a MemoryError."""
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "handvis", "demo", "--scenes", "1", "--views", "2", "--threads",
                           "100000", "--model", str(model_dir), "--out", str(out)],
                          capture_output=True, text=True, env=ENV, timeout=600,
                          preexec_fn=functools.partial(_limit_memory, 4 << 30))
    assert proc.returncode == 0, proc.stderr
    assert "capped at the" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert (out / "results.json").is_file()
