"""The reading side every test tap shares: stream → list of (receive_ns, payload), under one lock."""

from __future__ import annotations

import threading
import time
from collections import defaultdict


class Samples:
    """Samples by stream, filled by a subclass (``add``); read with ``count``, ``get`` and ``wait_for``."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[int, bytes]]] = defaultdict(list)

    def add(self, stream: str, t_ns: int, payload: bytes) -> None:
        with self.lock:
            self.samples[stream].append((t_ns, payload))

    def count(self, stream: str) -> int:
        with self.lock:
            return len(self.samples[stream])

    def get(self, stream: str) -> list[tuple[int, bytes]]:
        with self.lock:
            return list(self.samples[stream])

    def clear(self) -> None:
        with self.lock:
            self.samples.clear()

    def wait_for(self, stream: str, n: int = 1, timeout_s: float = 20.0) -> bool:
        """True once ``stream`` holds ``n`` samples, False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.count(stream) >= n:
                return True
            time.sleep(0.05)
        return False
