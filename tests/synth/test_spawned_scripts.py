"""``write_hint_dataset(..., workers=2)`` from a user's script. Spawned workers import the calling
script again: one that calls synth at its top level used to make every worker start a synth of its
own (a traceback each) while the pool replaced them forever, a hang; code piped on stdin made every
worker die at start, the same hang. Now both finish, with the same files as a clean run and one
warning."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = """
from handvis.synth.writer import write_hint_dataset
print("WROTE", write_hint_dataset({out!r}, 20, workers=2, size=64))
"""
GUARDED = """
from handvis.synth.writer import write_hint_dataset
if __name__ == "__main__":
    print("WROTE", write_hint_dataset({out!r}, 20, workers=2, size=64))
"""


def _files(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and not p.name.startswith(".")}


def _run(tmp_path: Path, text: str, via_stdin: bool = False):
    script = tmp_path / f"script_{len(list(tmp_path.iterdir()))}.py"
    script.write_text(text)
    args = [sys.executable, "-"] if via_stdin else [sys.executable, str(script)]
    return subprocess.run(args, input=text if via_stdin else None, capture_output=True, text=True, timeout=240,
                          cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_a_script_that_synths_at_top_level_or_from_stdin_finishes_with_a_clean_runs_files(tmp_path):
    clean = _run(tmp_path, GUARDED.format(out=str(tmp_path / "clean")))
    assert clean.returncode == 0 and "WROTE 20" in clean.stdout, clean.stderr
    expected = _files(tmp_path / "clean")
    assert len(expected) == 40                                  # 20 images + 20 labels
    for name, via_stdin in (("top", False), ("stdin", True)):
        run = _run(tmp_path, SCRIPT.format(out=str(tmp_path / name)), via_stdin)
        assert run.returncode == 0, run.stderr
        assert run.stdout.count("WROTE 20") == 1, run.stdout    # once: no worker ran the script's synth
        assert "rendering in this process" in run.stderr and "Traceback" not in run.stderr, run.stderr
        assert _files(tmp_path / name) == expected
