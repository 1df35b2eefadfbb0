"""Write files so that a killed run never leaves a half file that looks whole.

Everything is written to a temporary name in the same folder, flushed, fsynced
and then renamed over the target (rename is atomic on POSIX filesystems).
Folders that must change as one unit (a training checkpoint: weights, config
and optimizer state) are written whole under a temporary name and swapped in
with :func:`replace_dir`; :func:`recover_dir` and :func:`remove_stale_temps`
clean up after a killed run.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` on success.

    Use it for writers that want a file name (``torch.save``, ``np.save``,
    ``cv2.imwrite``). On an exception the temporary file is removed and the
    old ``path`` (if any) is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes(path: str | Path, data: bytes) -> None:
    """Atomically write ``data`` to ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    """Atomically write UTF-8 ``text`` to ``path``."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any, *, indent: int | None = 2) -> None:
    """Atomically write ``obj`` as JSON (NaN is written as null)."""
    write_text(path, json.dumps(_nan_to_none(obj), indent=indent) + "\n")


def _nan_to_none(obj: Any) -> Any:
    """NaN floats -> None, recursively (JSON has no NaN)."""
    if isinstance(obj, float) and obj != obj:
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_none(v) for v in obj]
    return obj


# --------------------------------------------------------------------------- folders as one unit

def _fsync_dir(folder: Path) -> None:
    """Make a rename inside ``folder`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def staging_dir(folder: str | Path) -> Path:
    """An empty ``.<name>.tmp`` folder next to ``folder``: write a whole new version there, then
    :func:`replace_dir` it over ``folder``."""
    folder = Path(folder)
    tmp = folder.with_name(f".{folder.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp


def replace_dir(new: str | Path, folder: str | Path) -> None:
    """Put the complete folder ``new`` in place of ``folder`` (two renames; see :func:`recover_dir`).

    The old version is first renamed to ``.<name>.old``: a kill between the two
    renames leaves no ``folder`` but a complete ``.<name>.old``, which
    :func:`recover_dir` puts back. So a reader only ever sees a whole old or a
    whole new version, never a mix of the two.
    """
    new, folder = Path(new), Path(folder)
    old = folder.with_name(f".{folder.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if folder.exists():
        os.rename(folder, old)
    os.rename(new, folder)
    _fsync_dir(folder.parent)
    shutil.rmtree(old, ignore_errors=True)


def recover_dir(folder: str | Path) -> None:
    """Undo what a kill inside :func:`replace_dir` left: the last whole version back at ``folder``."""
    folder = Path(folder)
    old = folder.with_name(f".{folder.name}.old")
    if old.exists() and not folder.exists():
        os.rename(old, folder)
    for leftover in (old, folder.with_name(f".{folder.name}.tmp")):
        if leftover.exists():
            shutil.rmtree(leftover, ignore_errors=True)


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Delete what killed writers left in ``folder``: ``.*.tmp*`` files and ``.*.tmp`` / ``.*.old`` folders.

    Only for folders handvis owns (run folders, feature caches): these are the
    names :func:`atomic_path`, :func:`staging_dir` and ``save_pretrained`` use.
    Returns what was removed.
    """
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        name = entry.name
        if not name.startswith("."):
            continue
        if entry.is_dir() and (name.endswith(".tmp") or name.endswith(".old")):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
        elif entry.is_file() and ".tmp" in name:
            entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed


def ensure_writable_dir(folder: str | Path, *, field: str) -> Path:
    """Create ``folder`` and check that files can be written in it; ConfigError naming ``field`` otherwise.

    Checked before the work starts, so a read-only or mistyped output folder costs no
    traceback and no lost hour.
    """
    from handvis.errors import ConfigError

    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".handvis_write_test.", suffix=".tmp", dir=folder)
        os.close(fd)
        # Another process may already have swept the probe away (rank 0's remove_stale_temps under
        # torchrun): the write worked, which is all this checks.
        Path(probe).unlink(missing_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot write there ({exc.strerror or exc})", path=folder, field=field) from None
    return folder


@contextlib.contextmanager
def exclusive(folder: str | Path, what: str, *, lock_file: str | None = ".lock") -> Iterator[None]:
    """Hold an advisory lock on ``folder/.lock`` (released by the OS if the process dies).

    A second process on the same folder gets a ConfigError at once instead of both
    writing the same checkpoints. ``lock_file=None`` locks the folder itself, which adds no
    file to it (for folders that are a dataset). A no-op where ``fcntl`` is missing (Windows).
    """
    from handvis.errors import ConfigError

    try:
        import fcntl
    except ImportError:
        yield
        return
    if lock_file is None:
        fd = os.open(folder, os.O_RDONLY)
    else:
        fd = os.open(Path(folder) / lock_file, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ConfigError(f"another {what} is using this folder; wait for it or use another one",
                              path=folder) from None
        yield
    finally:
        os.close(fd)
