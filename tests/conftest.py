"""Shared fixtures: a loopback Zenoh hub and real service processes."""

from __future__ import annotations

import os
import threading
import time
from collections import defaultdict

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from common import keys  # noqa: E402
from common.zenoh_session import LocalNetwork, ZenohSettings, free_port, open_session  # noqa: E402
from keyservo.rig.pipeline import Pipeline  # noqa: E402


class Tap:
    """Collects every sample on the given streams: stream → list of (receive_ns, payload)."""

    def __init__(self, session, rig: str, streams) -> None:
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        self._subs = [session.declare_subscriber(keys.key(rig, s), self._cb(s)) for s in streams]

    def _cb(self, stream):
        def on(sample):
            with self.lock:
                self.samples[stream].append((time.time_ns(), sample.payload.to_bytes()))
        return on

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
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.count(stream) >= n:
                return True
            time.sleep(0.05)
        return False


@pytest.fixture
def rig_net(tmp_path):
    """(session, pipeline, network): a hub session on a free loopback port, and a launcher."""
    network = LocalNetwork(hub_port=free_port())
    with open_session(ZenohSettings(listen=(network.hub(),))) as session, \
            Pipeline(network, log_dir=tmp_path) as pipe:
        yield session, pipe, network
