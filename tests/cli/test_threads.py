"""Thread counts chosen at CLI start for the verbs that run many small forward passes."""
from __future__ import annotations

import pytest
import torch

from handvis import cli
from handvis.errors import HandvisError


@pytest.mark.parametrize("cpus, load, expected", [
    (1, 0.0, 1), (2, 0.0, 1), (2, 3.5, 1), (4, 0.0, 2), (4, 3.0, 1), (8, 0.5, 3), (64, 1.0, 4), (16, 15.0, 1)])
def test_default_threads_is_small_and_follows_free_cores(cpus, load, expected):
    assert cli.default_threads(cpus, load) == expected


@pytest.fixture
def keep_threads(monkeypatch):
    before = torch.get_num_threads()
    for var in ("OMP_NUM_THREADS", cli.THREADS_ENV):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(cli, "usable_cores", lambda: 8)  # the counts below are not capped on a 1-core machine
    yield monkeypatch
    torch.set_num_threads(before)


def test_explicit_beats_env_and_omp_is_never_overridden(keep_threads):
    mp = keep_threads
    mp.setattr(cli, "default_threads", lambda: 1)
    torch.set_num_threads(2)
    assert cli.configure_threads() == 1 and torch.get_num_threads() == 1      # the default
    mp.setenv(cli.THREADS_ENV, "2")
    assert cli.configure_threads() == 2 and torch.get_num_threads() == 2      # $HANDVIS_THREADS
    assert cli.configure_threads(1) == 1 and torch.get_num_threads() == 1     # --threads wins
    mp.delenv(cli.THREADS_ENV)
    mp.setenv("OMP_NUM_THREADS", "2")
    torch.set_num_threads(2)
    assert cli.configure_threads() is None and torch.get_num_threads() == 2   # left to OpenMP's setting
    assert cli.configure_threads(1) == 1                                       # unless --threads is given


@pytest.mark.parametrize("value", ["0", "two"])
def test_bad_thread_counts_are_clear_errors(keep_threads, value):
    keep_threads.setenv(cli.THREADS_ENV, value)
    with pytest.raises(HandvisError, match=cli.THREADS_ENV):
        cli.configure_threads()


def test_threads_option_only_on_the_small_forward_verbs():
    assert "--threads" in cli._verb_parser("demo").format_help()
    assert "--threads" in cli._verb_parser("serve").format_help()
    assert "--threads" not in cli._verb_parser("synth").format_help()
