"""MediaPipe's harmless native log lines are dropped; anything else it prints still reaches stderr."""
from __future__ import annotations

import os
import warnings

from handvis.detectors.mediapipe_hands import INSTALL_COMMAND, quiet_native_logs, quiet_protobuf_deprecation

NOISE = [
    b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\n",
    b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR\n",
    b"W0000 00:00:1797437525.428975    7579 inference_feedback_manager.cc:114] Feedback manager requires a "
    b"model with a single signature inference. Disabling support for feedback tensors.\n",
]
REAL = b"E0000 00:00:1797437525.5    7579 calculator_graph.cc:887] INTERNAL: could not open model file\n"


def test_native_noise_is_dropped_and_real_errors_pass(capfd):
    with quiet_native_logs():
        for line in NOISE + [REAL]:
            os.write(2, line)  # what native code does: straight to file descriptor 2
    err = capfd.readouterr().err
    assert "could not open model file" in err
    assert "XNNPACK" not in err and "InitializeLog" not in err and "Feedback manager" not in err
    os.write(2, NOISE[0])  # outside the block nothing is filtered
    assert "XNNPACK" in capfd.readouterr().err


def test_only_the_protobuf_deprecation_warning_is_silenced():
    """Also inside a caller that records every warning (as `handvis predict` does)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with quiet_protobuf_deprecation():
            warnings.warn("SymbolDatabase.GetPrototype() is deprecated. Please use message_factory.GetMessageClass()",
                          UserWarning)
            warnings.warn("something else is wrong", UserWarning)
        warnings.warn("SymbolDatabase.GetPrototype() is deprecated.", UserWarning)  # outside: not ours to hide
    assert [str(w.message) for w in caught] == ["something else is wrong", "SymbolDatabase.GetPrototype() is deprecated."]


def test_install_command_avoids_jax_and_opencv_contrib():
    assert "--no-deps mediapipe==0.10.14" in INSTALL_COMMAND and "protobuf>=4.25.3,<5" in INSTALL_COMMAND



READABLE = "/work/shared/data/real-hands/images/readable/rock_055f8be9.jpg"


def test_handvis_predict_prints_none_of_mediapipes_start_up_lines(tmp_path):
    """MediaPipe's graphs start their TFLite models in background threads that log after the
    constructor returns; the body detector waits for them inside its filter (one blank image per
    graph), so a run shows only handvis's own lines. Before, ``handvis predict`` on this photo
    printed 9-10 "Feedback manager" lines."""
    import subprocess
    import sys
    from pathlib import Path

    import pytest

    pytest.importorskip("mediapipe")
    if not Path(READABLE).is_file():
        pytest.skip("real-hands images not in /work/shared/data")
    run = subprocess.run([sys.executable, "-m", "handvis", "predict", READABLE, "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "hands" in run.stdout + run.stderr                     # it did find the photo's hands
    out = run.stdout + run.stderr
    assert "Feedback manager" not in out and "InitializeLog" not in out and "XNNPACK" not in out, out
