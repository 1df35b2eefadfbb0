"""`handvis synth` and `handvis demo` (and `handvis triangulate`'s numbers) under hostile but realistic input:
every bad number is one line naming its flag before anything is written, a billion samples stream to disk
in bounded memory, a killed run leaves only whole files or files named as temporary, and worker and thread
counts never exceed the cores or the work."""
from __future__ import annotations

import functools
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

from handvis import cli
from handvis.synth import writer as sw
from tests.test_cli_arguments import assert_refused

SYNTH = [sys.executable, "-m", "handvis", "synth"]
SMALL = ["--size", "32", "--seed", "1", "--val-frac", "0", "--test-frac", "0"]  # every image in TRAIN_synth_img
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _limit_memory(limit: int = 2 << 30) -> None:
    """In the child: a regression that holds every sample (or starts every thread) fails at once
    instead of filling the shared machine (synth needs about 0.7 GB of address space, demo 1.1 GB)."""
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _is_temp(name: str) -> bool:
    return name.startswith(".") and ".tmp" in name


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


@pytest.mark.parametrize("args, flag", [
    (["--n", "1", "--seed", "-1"], "--seed"),
    (["--n", "1", "--size", "100000"], "--size"), (["--n", "1", "--size", "31"], "--size"),
    (["--n", "1", "--size", "0"], "--size"),
    (["--multiview-scenes", "1", "--mv-size", "100000x240"], "--mv-size"),
    (["--multiview-scenes", "1", "--mv-size", "320x0"], "--mv-size"),
    (["--n", "1", "--workers", "-2"], "--workers"), (["--n", "1", "--quality", "0"], "--quality"),
    (["--n", "1", "--val-frac", "nan"], "--val-frac"), (["--n", "1", "--test-frac", "inf"], "--test-frac"),
    (["--n", "-1"], "--n"), (["--multiview-scenes", "-5"], "--multiview-scenes"),
    (["--multiview-scenes", "1", "--views", "9"], "--views")])
def test_synth_refuses_bad_numbers_before_making_its_folder(tmp_path, args, flag):
    assert_cli_refuses(["synth", *args], flag, tmp_path / "synth")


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


def test_library_writers_refuse_a_negative_seed_and_huge_images(tmp_path):
    from handvis.errors import ConfigError
    from handvis.inference.demo import render_demo

    with pytest.raises(ConfigError, match="seed"):
        sw.write_hint_dataset(tmp_path, 1, seed=-1, size=32)
    with pytest.raises(ConfigError, match="size"):
        sw.write_hint_dataset(tmp_path, 1, size=100_000)
    with pytest.raises(ConfigError, match="width/height"):
        sw.write_multiview_dataset(tmp_path, 1, width=320, height=100_000)
    with pytest.raises(ConfigError, match="seed"):
        render_demo(out=tmp_path / "demo", scenes=1, seed=-1)
    with pytest.raises(ConfigError, match="scenes"):
        render_demo(out=tmp_path / "demo", scenes=10**9)
    assert not any(p.is_file() for p in tmp_path.rglob("*"))


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs a folder nobody may write in (Linux /sys)")
@pytest.mark.parametrize("argv", [["synth", "--n", "1"], ["demo", "--scenes", "1"],
                                  ["triangulate", "--simulate", "2", "--no-plot"]])
def test_an_out_nobody_may_write_in_is_refused(capsys, argv):
    locked = "/sys/handvis-out"  # sysfs refuses new folders even to root, unlike a chmod 500 folder
    assert_refused(cli.main([*argv, "--out", locked]), capsys, "--out", locked)


# ------------------------------------------------------------------------------ workers and threads

@pytest.mark.parametrize("requested, work, cores, used", [
    (1000, 5, 4, 4), (1000, 5, 64, 5), (0, 3, 8, 3), (0, 100, 8, 8), (1, 100, 8, 1), (3, 1, 8, 1), (2, 0, 8, 1)])
def test_workers_are_capped_at_the_cores_and_the_work(requested, work, cores, used):
    assert sw.capped_workers(requested, work, cores=cores) == used


def test_synth_with_1000_workers_for_2_images_starts_at_most_2_and_says_so(tmp_path):
    out = tmp_path / "synth"
    proc = subprocess.run([*SYNTH, "--out", str(out), "--n", "2", "--workers", "1000", *SMALL],
                          capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 0, proc.stderr
    used = min(2, sw.usable_cores())
    assert f"images: {used} worker process" in proc.stdout and "--workers 1000 capped at" in proc.stdout, proc.stdout
    assert len(list((out / "TRAIN_synth_img").glob("*.jpg"))) == 2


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


# ------------------------------------------------------------------------------ streaming

def test_run_parallel_consumes_its_indices_lazily(tmp_path):
    """The index generator is never more than the in-flight window ahead of the files written."""
    fn = sw.functools.partial(sw.write_hint_sample, str(tmp_path), 1, size=32, val_frac=0.0, test_frac=0.0)
    folder = tmp_path / "TRAIN_synth_img"
    workers, n = 2, 24
    ahead = []

    def indices():
        for i in range(n):
            ahead.append(i - len(list(folder.glob("*.json"))) if folder.exists() else i)
            yield i

    assert sw.run_parallel(fn, indices(), workers=workers) == n  # no len(): chunks of one
    assert len(list(folder.glob("*.json"))) == n
    assert max(ahead) <= sw.IN_FLIGHT_PER_WORKER * workers + 1, ahead


def _peak_rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmHWM for {pid}")


def _start_and_kill(out: Path, n: int, images: int) -> int:
    """Start `handvis synth --n n`, wait until ``images`` images are written, kill it; its peak RSS in kB."""
    proc = subprocess.Popen([*SYNTH, "--out", str(out), "--n", str(n), "--workers", "2", *SMALL],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, start_new_session=True,
                            preexec_fn=_limit_memory)
    folder = out / "TRAIN_synth_img"
    deadline = time.monotonic() + 300  # a guard against a hang, not a measurement
    try:
        while not folder.is_dir() or len([p for p in folder.glob("*.jpg") if not _is_temp(p.name)]) < images:
            if proc.poll() is not None:
                raise AssertionError(f"exited {proc.returncode} early: {proc.stderr.read().decode()[-2000:]}")
            assert time.monotonic() < deadline, "no images written"
            time.sleep(0.05)
        return _peak_rss_kb(proc.pid)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # the workers too: they share its session
        except ProcessLookupError:  # it died already (and the assertion above says why)
            pass
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_a_billion_images_stream_in_the_memory_of_twenty_and_a_kill_leaves_only_whole_files(tmp_path):
    images = 6
    small = _start_and_kill(tmp_path / "n20", 20, images)
    big_out = tmp_path / "n1e9"
    big = _start_and_kill(big_out, 10**9, images)
    assert big <= small + 16 * 1024, (big, small)  # kB: the same memory whatever --n is

    # What the kill left: whole images and annotations, or files named as temporary.
    left = _files(big_out)
    whole = {k: v for k, v in left.items() if not _is_temp(Path(k).name)}
    assert len([k for k in whole if k.endswith(".jpg")]) >= images
    for name, data in whole.items():
        if name.endswith(".jpg"):
            assert data.endswith(b"\xff\xd9") and cv2.imread(str(big_out / name)) is not None, name
        else:
            assert name.endswith(".json"), name
            assert len(json.loads(data)["keypoints"]) == 21, name

    # Resuming finishes the job, removes the temporary files, and gives the files a clean run gives.
    written = sorted(int(Path(k).name[:7]) for k in whole if k.endswith(".jpg"))
    n = max(written) + 1
    resume = subprocess.run([*SYNTH, "--out", str(big_out), "--n", str(n), *SMALL], capture_output=True, text=True,
                            env=ENV, timeout=600)
    assert resume.returncode == 0, resume.stderr
    clean = tmp_path / "clean"
    assert subprocess.run([*SYNTH, "--out", str(clean), "--n", str(n), *SMALL], env=ENV, timeout=600,
                          capture_output=True).returncode == 0
    after = _files(big_out)
    assert not [k for k in after if _is_temp(Path(k).name)]
    expected = _files(clean)
    assert {k: after[k] for k in expected} == expected


def test_ctrl_c_stops_a_parallel_synth_with_one_line(tmp_path):
    """Ctrl-C reaches the whole process group; the workers used to print a traceback each."""
    out = tmp_path / "synth"
    proc = subprocess.Popen([*SYNTH, "--out", str(out), "--n", "100000", "--workers", "2", *SMALL],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            start_new_session=True, preexec_fn=_limit_memory)
    folder = out / "TRAIN_synth_img"
    deadline = time.monotonic() + 300  # a guard against a hang, not a measurement
    while not folder.is_dir() or not any(p.suffix == ".json" for p in folder.iterdir()):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() is not None else "hung"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.strip() and "synth images" not in line]
    assert proc.returncode == 130 and lines == ["handvis synth: interrupted"], err[-3000:]


def test_a_resumed_run_removes_the_temporary_files_a_killed_one_left(tmp_path):
    hint = tmp_path / "TRAIN_synth_img"
    hint.mkdir()
    stale = [hint / ".0000000_r.jpg.abc123.tmp.jpg", hint / ".0000000_r.json.def456.tmp.json"]
    scene_images = tmp_path / sw.MULTIVIEW_DIR / "scene_00000" / "images"
    scene_images.mkdir(parents=True)
    stale.append(scene_images / ".000000_cam0.jpg.xyz.tmp.jpg")
    for path in stale:
        path.write_bytes(b"half a file")
    assert sw.write_hint_dataset(tmp_path, 2, seed=1, size=32, val_frac=0.0, test_frac=0.0) == 2
    assert sw.write_multiview_dataset(tmp_path, 1, n_views=2, seed=1, width=32, height=32) == 1
    assert not any(p.exists() for p in stale)
    assert not [p for p in tmp_path.rglob("*") if _is_temp(p.name)]


def test_a_second_synth_on_the_same_folder_is_refused(tmp_path, capsys):
    import fcntl

    out = tmp_path / "out"
    out.mkdir()
    held = os.open(out, os.O_RDONLY)  # another `handvis synth` writing there right now
    try:
        fcntl.flock(held, fcntl.LOCK_EX)
        assert_refused(cli.main(["synth", "--out", str(out), "--n", "1", *SMALL]), capsys, "another handvis synth")
    finally:
        os.close(held)
    assert not (out / "TRAIN_synth_img").exists()
    assert cli.main(["synth", "--out", str(out), "--n", "1", *SMALL]) == 0  # once it is gone, synth works
    assert sorted(p.name for p in out.iterdir()) == ["TRAIN_synth_img"]  # and the lock adds no file


def test_chunked_parallel_output_equals_serial_output(tmp_path):
    """Chunks of 2 (n=40 on 2 workers) and 1 give the files a serial run gives, byte for byte."""
    kw = dict(seed=3, size=32, val_frac=0.3, test_frac=0.3)
    assert sw.write_hint_dataset(tmp_path / "serial", 40, workers=1, **kw) == 40
    assert sw.write_hint_dataset(tmp_path / "parallel", 40, workers=2, **kw) == 40
    serial, parallel = _files(tmp_path / "serial"), _files(tmp_path / "parallel")
    assert serial == parallel and len([k for k in serial if k.endswith(".jpg")]) == 40


# ------------------------------------------------------------------------------ a full disk

def _small_disk(limit: int) -> None:
    """In the child: files may not grow past ``limit`` bytes, as on a nearly full disk (EFBIG, not a kill)."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


@pytest.mark.parametrize("workers", ["1", "2"])
def test_synth_on_a_full_disk_is_one_line_naming_out_and_leaves_no_temp_files(tmp_path, workers):
    out = tmp_path / "synth"
    proc = subprocess.run([*SYNTH, "--out", str(out), "--n", "20", "--size", "64", "--workers", workers],
                          capture_output=True, text=True, env=ENV, timeout=300,
                          preexec_fn=functools.partial(_small_disk, 1500))  # a 64 px JPEG is larger
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "--out" in lines[0] and "File too large" in lines[0], lines[0]
    assert not [p for p in out.rglob("*") if _is_temp(p.name)]


def test_demo_on_a_full_disk_is_one_line_naming_out_and_writes_no_empty_overlay(tmp_path, model_dir):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "handvis", "demo", "--scenes", "1", "--views", "2", "--model",
                           str(model_dir), "--out", str(out)], capture_output=True, text=True, env=ENV, timeout=600,
                          preexec_fn=functools.partial(_small_disk, 2000))  # an overlay is some 30 KB
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "--out" in lines[0] and "File too large" in lines[0], lines[0]
    # Before, cv2.imwrite only returned False and an empty overlay took the final name.
    assert not [p for p in out.rglob("*") if p.is_file()]


def _ignores_sigint(pid: int) -> bool:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigIgn:"):
            return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))
    raise AssertionError(f"no SigIgn line for {pid}")


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads /proc")
def test_pool_workers_ignore_ctrl_c_before_they_finish_starting():
    """A worker still importing when Ctrl-C came printed a traceback (seen on a loaded machine): the
    workers must ignore SIGINT from their start, not only once their initializer has run."""
    import multiprocessing as mp

    from handvis.synth.writer import _start_pool

    before = signal.getsignal(signal.SIGINT)
    pool = _start_pool(mp.get_context("spawn"), 2)
    try:
        pids = [p.pid for p in pool._pool]
        assert len(pids) == 2 and all(_ignores_sigint(pid) for pid in pids)   # read at once, while they import
        assert signal.getsignal(signal.SIGINT) is before                       # the parent's Ctrl-C is back
    finally:
        pool.terminate()
        pool.join()
