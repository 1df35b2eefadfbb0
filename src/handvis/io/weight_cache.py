"""The local cache of published weight files: names, checksums and downloading (no torch here).

Each published file has a short name (``best.pt``, ``wilor_final.ckpt``, ...)
mapped to where it is published (a :class:`HubFile`). The entries are not
written here: each backbone spec registers its files (see
``handvis.models.backbones``) and :mod:`handvis.models.hub` adds the rest, so
:data:`REGISTRY` is complete once ``handvis.models.hub`` is imported. A name
resolves, in order, to

1. an existing local path (if the name is a path),
2. ``$HANDVIS_CACHE/<name>`` (default ``~/.cache/handvis/<name>``),
3. a download into that cache (unless offline: ``HF_HUB_OFFLINE=1`` or
   ``HANDVIS_OFFLINE=1``, or the network is unreachable).

Checksums: an entry may carry its ``sha256`` (or the 8-hex prefix that
torchvision / OpenMMLab put in their file names). When known, a file is
verified on download and on first use. When unknown (we could not read the
real files when writing this), the sha256 of what was downloaded is recorded
in ``<file>.sha256`` and later uses are checked against that record; a
warning says so once per file.

Using the cache never needs to write into it: a read-only cache (a shared lab
folder, a container image) works. The digest of a verified file is remembered
with its size and mtime in ``<file>.sha256`` only where the folder is writable
(write bits set and the filesystem lets us), else for this process only, so an
unchanged multi-GB file is hashed once per process there instead of once ever.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

from handvis.io.atomic import write_text
from handvis.errors import CheckpointError, WeightsNotFoundError


@dataclass(frozen=True)
class Source:
    """One place a file is published."""

    repo_id: str = ""             # Hugging Face repo id
    filename: str = ""            # path inside the repo
    repo_type: str = "model"      # "model" or "space"
    url: str = ""                 # plain URL instead of the Hub

    def describe(self) -> str:
        if self.url:
            return self.url
        kind = "" if self.repo_type == "model" else f"{self.repo_type} "
        return f"Hugging Face {kind}{self.repo_id} file {self.filename}"


@dataclass(frozen=True)
class HubFile:
    name: str
    sources: tuple[Source, ...]
    sha256: str | None = None          # full hex digest, when known
    sha256_prefix: str | None = None   # leading hex digits, when only those are known
    what: str = ""
    licence: str = ""


# name -> entry; filled by register_file (the backbone specs, handvis.models.hub)
REGISTRY: dict[str, HubFile] = {}
_warned_unknown: set[str] = set()


def register_file(entry: HubFile) -> HubFile:
    """Make ``entry`` known by its name; the same name twice must describe the same file."""
    old = REGISTRY.get(entry.name)
    if old is not None and old != entry:
        raise ValueError(f"weight file {entry.name!r} registered twice with different facts")
    REGISTRY[entry.name] = entry
    return entry


def cache_dir() -> Path:
    """``$HANDVIS_CACHE`` or ``~/.cache/handvis``."""
    return Path(os.environ.get("HANDVIS_CACHE") or Path.home() / ".cache" / "handvis").expanduser()


def is_offline() -> bool:
    """True when HF_HUB_OFFLINE or HANDVIS_OFFLINE is set to a true value."""
    truthy = {"1", "true", "yes", "on"}
    return any(os.environ.get(v, "").strip().lower() in truthy for v in ("HF_HUB_OFFLINE", "HANDVIS_OFFLINE"))


def local_path(name: str) -> Path:
    """Where the named file lives (or should be put) in the cache."""
    return cache_dir() / name


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def _read_sidecar(side: Path) -> tuple[str, int, int]:
    """(digest, size, mtime_ns) recorded next to a file; size/mtime -1 when absent."""
    try:
        parts = side.read_text().split()
    except (OSError, UnicodeDecodeError):  # absent or unreadable: no record
        return "", -1, -1
    digest = parts[0].lower() if parts else ""
    try:
        return digest, int(parts[2]), int(parts[3])
    except (IndexError, ValueError):
        return digest, -1, -1


# resolved path -> (size, mtime_ns, sha256) of the files verified in this process
_verified: dict[str, tuple[int, int, str]] = {}


def writable_dir(folder: str | Path) -> bool:
    """Whether handvis may write into ``folder``: it has write bits and the OS allows it. (As root,
    ``os.access`` says yes to a folder made read-only with chmod; its mode still says no.)"""
    try:
        mode = Path(folder).stat().st_mode
    except OSError:
        return False
    return bool(mode & 0o222) and os.access(folder, os.W_OK)


def file_sha256(path: str | Path) -> str:
    """The sha256 of ``path``, from its up-to-date sidecar or this process's record where there is one
    (a multi-GB file is not hashed twice), else hashed now; nothing is written."""
    path = Path(path)
    st = path.stat()
    recorded, size, mtime = _read_sidecar(_sidecar(path))
    if recorded and (size, mtime) == (st.st_size, st.st_mtime_ns):
        return recorded
    seen = _verified.get(str(path.resolve()))
    if seen is not None and seen[:2] == (st.st_size, st.st_mtime_ns):
        return seen[2]
    digest = sha256_file(path)
    _verified[str(path.resolve())] = (st.st_size, st.st_mtime_ns, digest)
    return digest


def verify(path: str | Path, entry: HubFile | None) -> str:
    """Check ``path`` against the known (or recorded) sha256; return its digest.

    The digest is recorded with the file's size and mtime in ``<file>.sha256`` where the
    folder is writable (else in this process only: nothing is written into a read-only
    cache), so an unchanged multi-GB file is not hashed again on every use; a truncated
    or replaced file changes size/mtime and is hashed and compared.
    Raises CheckpointError when it does not match: a corrupt or replaced file.
    """
    path = Path(path)
    side = _sidecar(path)
    st = path.stat()
    recorded, size, mtime = _read_sidecar(side)
    seen = _verified.get(str(path.resolve()))
    if recorded and size == st.st_size and mtime == st.st_mtime_ns:
        digest = recorded  # verified when recorded; the file has not changed since
    elif seen is not None and seen[:2] == (st.st_size, st.st_mtime_ns):
        digest = seen[2]  # verified earlier in this process (a read-only cache keeps no sidecar)
    else:
        digest = sha256_file(path)
    expected = entry.sha256 if entry else None
    if expected and digest != expected.lower():
        raise CheckpointError(f"sha256 {digest} does not match the published {expected}; the file is corrupt "
                              "or not the one expected; delete it and download again", path=path)
    prefix = entry.sha256_prefix if entry else None
    if prefix and not digest.startswith(prefix.lower()):
        raise CheckpointError(f"sha256 {digest} does not start with the published prefix {prefix}; "
                              "delete it and download again", path=path)
    if recorded and recorded != digest:
        raise CheckpointError(f"sha256 {digest} differs from the one recorded at download ({recorded}, "
                              f"in {side.name}); the file changed or is truncated; delete both and "
                              "download again", path=path)
    _verified[str(path.resolve())] = (st.st_size, st.st_mtime_ns, digest)
    written = False
    if (not recorded or size != st.st_size or mtime != st.st_mtime_ns) and writable_dir(path.parent):
        try:
            write_text(side, f"{digest}  {path.name}  {st.st_size}  {st.st_mtime_ns}\n")
            written = True
        except OSError:  # a read-only mount, a full disk: the record is only an optimisation
            pass
    if entry and not (expected or prefix) and entry.name not in _warned_unknown:
        _warned_unknown.add(entry.name)
        if recorded:
            where = f"checked against the sha256 recorded at download ({side})"
        elif written:
            where = f"recorded {digest[:16]}... in {side}"
        else:
            where = f"its sha256 {digest[:16]}... could not be recorded (the cache folder is read-only)"
        warnings.warn(f"{entry.name}: no published sha256 is known; {where}", stacklevel=2)
    return digest


def not_found(name: str, why: str = "", *, asked: bool = False) -> WeightsNotFoundError:
    """The error for a weight file that is not here; ``asked``: the user ran `handvis download`,
    so the advice is where to put a copy, not to run that command."""
    entry = REGISTRY.get(name)
    where = " or ".join(s.describe() for s in entry.sources) if entry else "(no known source)"
    fix = (f"Copy it to {local_path(name)} (or into the folder HANDVIS_CACHE names) from a machine with network "
           f"access, where `handvis download {name}` fetches it." if asked else
           f"Put it at {local_path(name)} (or set HANDVIS_CACHE), or run `handvis download {name}` with network access.")
    msg = f"weight file '{name}' is not available locally{(' (' + why + ')') if why else ''}. Source: {where}. {fix}"
    return WeightsNotFoundError(msg, path=local_path(name))


def download(name: str, *, force: bool = False, asked: bool = False) -> Path:
    """Fetch the named file into the cache (verified) and return its path; ``asked``: called by
    `handvis download` itself (its errors then advise accordingly)."""
    if name not in REGISTRY:
        raise WeightsNotFoundError(f"unknown weight name {name!r}; known: {', '.join(sorted(REGISTRY))}")
    entry = REGISTRY[name]
    dest = local_path(name)
    if dest.exists() and not force:
        verify(dest, entry)
        return dest
    if is_offline():
        raise not_found(name, "offline mode: HF_HUB_OFFLINE or HANDVIS_OFFLINE is set"
                        + ("; unset it to download" if asked else ""), asked=asked)
    errors = []
    for src in entry.sources:
        unreachable = _unreachable(src)
        if unreachable:  # fail in seconds, not after a minute of the client's retries
            errors.append(f"{src.describe()}: {unreachable}")
            continue
        try:
            tmp = _fetch(src, dest)
        except Exception as e:  # network errors come in many types; try the next source
            errors.append(f"{src.describe()}: {type(e).__name__}: {e}")
            continue
        try:
            _sidecar(dest).unlink(missing_ok=True)
            os.replace(tmp, dest)
        finally:
            if Path(tmp).exists():
                Path(tmp).unlink()
        verify(dest, entry)
        return dest
    hint = "" if asked else ". Offline? Set HANDVIS_OFFLINE=1 to skip downloads"
    raise not_found(name, "download failed: " + "; ".join(errors) + hint, asked=asked)


def _host(src: Source) -> tuple[str, int]:
    """(host, port) a source downloads from: its URL, or the Hub endpoint ($HF_ENDPOINT)."""
    from urllib.parse import urlparse

    u = urlparse(src.url or os.environ.get("HF_ENDPOINT", "https://huggingface.co"))
    return u.hostname or "huggingface.co", u.port or (443 if u.scheme == "https" else 80)


def _unreachable(src: Source, timeout: float = 5.0) -> str:
    """'' when the source's host accepts a connection within ``timeout`` seconds, else why not.

    Without a network, Hub clients retry for about a minute ("Retrying in 8s ...") before
    failing; one plain connection attempt tells the same in at most ``timeout`` seconds.
    """
    import socket

    if any(os.environ.get(v) for v in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY",
                                        "all_proxy")):
        return ""  # behind a proxy a direct connection proves nothing: let the client try
    host, port = _host(src)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return ""
    except OSError as e:
        return f"cannot reach {host}:{port} ({type(e).__name__}: {e})"


def _fetch(src: Source, dest: Path) -> Path:
    """Download one source next to ``dest`` (same filesystem) and return the temp file."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    staging = dest.parent / ".staging" / dest.name
    if src.url:
        import torch.hub

        staging.parent.mkdir(parents=True, exist_ok=True)
        torch.hub.download_url_to_file(src.url, str(staging), progress=True)
        return staging
    from huggingface_hub import hf_hub_download

    got = Path(hf_hub_download(repo_id=src.repo_id, filename=src.filename, repo_type=src.repo_type,
                               local_dir=dest.parent / ".staging" / src.repo_id.replace("/", "--")))
    out = staging.with_name(staging.name + ".part")
    shutil.move(str(got), out)
    return out


def resolve(name_or_path: str | os.PathLike, *, download_missing: bool = True) -> Path:
    """A local path for a path or registry name (see module docstring)."""
    p = Path(name_or_path).expanduser()
    if p.exists():
        return p
    name = str(name_or_path)
    cached = local_path(name)
    if name in REGISTRY:
        if cached.exists():
            verify(cached, REGISTRY[name])
            return cached
        if not download_missing:
            raise not_found(name)
        return download(name)
    if cached.exists():
        return cached
    if os.sep in name or name.endswith((".pt", ".pth", ".ckpt", ".safetensors", ".npz")):
        raise WeightsNotFoundError(f"no such file; known names: {', '.join(sorted(REGISTRY))}", path=p)
    raise WeightsNotFoundError(f"{name!r} is neither a file nor a known weight name; known: "
                               f"{', '.join(sorted(REGISTRY))}")
