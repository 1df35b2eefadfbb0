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
