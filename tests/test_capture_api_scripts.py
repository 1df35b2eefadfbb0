"""``run_capture`` / ``detect_all`` from a user's own script: detection runs in spawned worker
processes, which import the calling script again. A script that calls capture at its top level (no
``if __name__ == "__main__":``) or code piped on stdin must still get its detections, with one warning,
not a traceback per worker."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mediapipe")

SCRIPT = """
from handvis.capture.detect import detect_all
dets = detect_all({videos!r}, ["a", "b"], None, None, None, False, 2)
print("DETECTED", [d.num_frames for d in dets])
"""


def _videos(tmp_path: Path) -> list[str]:
    import cv2

    out = []
    for name in ("a", "b"):
        path = tmp_path / f"{name}.mp4"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (96, 64))
        for i in range(3):
            w.write(np.full((64, 96, 3), 40 * i, np.uint8))
        w.release()
        out.append(str(path))
    return out


def _run(args, tmp_path, stdin=None):
    return subprocess.run([sys.executable, *args], input=stdin, capture_output=True, text=True, timeout=300,
                          cwd=tmp_path, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})


def test_a_script_calling_capture_at_its_top_level_gets_its_detections_with_one_warning(tmp_path):
    script = tmp_path / "unguarded.py"
    script.write_text(SCRIPT.format(videos=_videos(tmp_path)))
    run = _run([str(script)], tmp_path)
    assert run.returncode == 0, run.stderr
    assert "DETECTED [3, 3]" in run.stdout
    assert run.stdout.count("DETECTED") == 1                      # the workers did not run the script's capture
    assert "if __name__ == \"__main__\":" in run.stderr and "Traceback" not in run.stderr, run.stderr


def test_code_piped_on_stdin_is_detected_in_this_process(tmp_path):
    run = _run(["-"], tmp_path, stdin=SCRIPT.format(videos=_videos(tmp_path)))
    assert run.returncode == 0, run.stderr
    assert "DETECTED [3, 3]" in run.stdout and "Traceback" not in run.stderr, run.stderr
