"""The waiting room of `handvis serve`, bounded by bytes: uploads reserve their Content-Length
before a byte of them is read, and one that does not fit beside those already held is answered
503 (with Retry-After), so a burst of small images is served while a flood of large ones cannot
exhaust memory (docs/reliability.md, "Web server")."""
from __future__ import annotations

import os
import threading

from handvis._check import check_int
from handvis.errors import ConfigError

DEFAULT_QUEUE_BYTES = 256 << 20  # uploads received or waiting, at most (and at most 1/4 of the free memory)


def available_memory() -> int | None:
    """Bytes of memory available to new allocations (Linux: MemAvailable), or None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def default_queue_bytes(max_upload_bytes: int = 20 << 20) -> int:
    """The byte budget of the uploads waiting: 256 MB, or a quarter of the available memory where
    that is less; never below one largest upload (it could never be served)."""
    free = available_memory()
    budget = DEFAULT_QUEUE_BYTES if free is None else min(DEFAULT_QUEUE_BYTES, free // 4)
    return max(int(budget), int(max_upload_bytes))


class UploadQueue:
    """At most ``budget`` bytes of uploads held at once (default :func:`default_queue_bytes`)."""

    def __init__(self, budget: int | None = None, max_upload_bytes: int = 20 << 20):
        self.budget = (default_queue_bytes(max_upload_bytes) if budget is None
                       else check_int(budget, "max_queue_bytes", minimum=1))
        if self.budget < max_upload_bytes:
            raise ConfigError(f"the queue's {self.budget / (1 << 20):.1f} MB cannot hold one largest upload "
                              f"of {max_upload_bytes / (1 << 20):.1f} MB (--max-upload-mb); raise it",
                              field="--max-queue-mb")
        self.held = 0
        self._lock = threading.Lock()

    def reserve(self, n: int) -> bool:
        """Take ``n`` bytes for one upload (before it is read); False when they do not fit beside the
        uploads already held. Give them back with :meth:`release`."""
        with self._lock:
            if self.held + n > self.budget:
                return False
            self.held += n
            return True

    def release(self, n: int) -> None:
        with self._lock:
            self.held = max(0, self.held - n)

    def busy_message(self) -> str:
        return (f"the server is busy ({self.held / (1 << 20):.1f} MB of uploads waiting; the limit is "
                f"{self.budget / (1 << 20):.0f} MB, handvis serve --max-queue-mb); try again in a moment")
