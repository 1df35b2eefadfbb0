"""Worker processes started with spawn, and the caller's script they import again.

handvis starts its parallel workers (capture's detection, synth's renders) with spawn: fresh
interpreters, because MediaPipe and torch do not survive fork. Spawn imports the caller's ``__main__``
again in every worker. Two common ways that goes wrong, and what this module lets the callers do:

- code piped on stdin (``python - < script.py``): its "file" ``<stdin>`` cannot be imported again and
  every worker dies at start. :func:`main_reimportable` says so beforehand; the caller runs in-process.
- a script that calls handvis at its top level, without ``if __name__ == "__main__":``: each worker,
  importing it, reaches the same call and would start a capture or a synth of its own. The parent
  marks its workers (:func:`marking_workers`); the call, reached inside a worker that is still being
  started, ends that worker quietly instead (:func:`refuse_in_starting_worker`) and leaves a note the
  parent can see (:func:`workers_refused`), so it can stop the pool and carry on in-process.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["main_reimportable", "marking_workers", "refuse_in_starting_worker", "workers_refused"]

_MARK = "HANDVIS_SPAWNED_WORKER"      # set while a pool starts workers: where a refusing worker leaves its note


def main_reimportable() -> bool:
    """Whether spawned workers can import the caller's ``__main__`` again: a script file, ``-m``, an
    interactive session or a notebook (no file: multiprocessing skips it), but not code read from
    stdin, whose "file" ``<stdin>`` does not exist."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    return path is None or getattr(main, "__spec__", None) is not None or Path(path).is_file()


@contextlib.contextmanager
def marking_workers() -> Iterator[Path]:
    """While open, processes spawned from here are marked as handvis workers; yields the note file a
    refusing worker creates (see :func:`workers_refused`)."""
    previous = os.environ.get(_MARK)
    with tempfile.TemporaryDirectory(prefix="handvis-workers-") as folder:
        note = Path(folder) / "refused"
        os.environ[_MARK] = str(note)
        try:
            yield note
        finally:
            if previous is None:
                os.environ.pop(_MARK, None)
            else:
                os.environ[_MARK] = previous


def refuse_in_starting_worker(what: str) -> None:
    """Call at the start of a public entry point that starts workers: inside one of handvis's own
    workers that spawn is still starting (so the caller's script is being imported again and has
    reached this call at its top level), leave the note and end this worker with one line."""
    note = os.environ.get(_MARK)
    starting = getattr(multiprocessing.current_process(), "_inheriting", False)   # spawn's bootstrap
    if note and (starting or multiprocessing.parent_process() is not None):
        with contextlib.suppress(OSError):
            Path(note).touch()
        raise SystemExit(f"handvis: worker {os.getpid()}: the calling script starts {what} at its top level; "
                         "not running it again here")


def workers_refused(note: Path) -> bool:
    """Whether a worker of this pool found the caller's script starting handvis at its top level."""
    return note.exists()
