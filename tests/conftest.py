"""Shared fixtures: a loopback Zenoh hub and real service processes."""

from __future__ import annotations

import os
import shutil
import time
import tomllib
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from common import keys  # noqa: E402
from common.profiles import builtin_dir  # noqa: E402
from common.rig_toml import dumps  # noqa: E402
from common.zenoh_session import LocalNetwork, ZenohSettings, free_port, open_session  # noqa: E402
from keyservo.rig.pipeline import Pipeline  # noqa: E402
from tests.samples import Samples  # noqa: E402


class Tap(Samples):
    """Collects every sample on the given streams: stream → list of (receive_ns, payload)."""

    def __init__(self, session, rig: str, streams) -> None:
        super().__init__()
        self._subs = [session.declare_subscriber(keys.key(rig, s), self._cb(s)) for s in streams]

    def _cb(self, stream):
        def on(sample):
            self.add(stream, time.time_ns(), sample.payload.to_bytes())
        return on


@pytest.fixture
def rig_net(tmp_path):
    """(session, pipeline, network): a hub session on a free loopback port, and a launcher."""
    network = LocalNetwork(hub_port=free_port())
    with open_session(ZenohSettings(listen=(network.hub(),))) as session, \
            Pipeline(network, log_dir=tmp_path) as pipe:
        yield session, pipe, network


@pytest.fixture
def tiny_rig(tmp_path) -> Path:
    """A rig file of its own in a temporary folder: planar3's arm copied to ``arm/capsules.xml`` (named by a
    relative path), called ``tiny``, driving joints 2 and 3 only."""
    (tmp_path / "arm").mkdir()
    shutil.copy(builtin_dir() / "planar3.xml", tmp_path / "arm" / "capsules.xml")
    doc = tomllib.loads((builtin_dir() / "planar3.toml").read_text())
    doc["name"] = "tiny"
    doc["arm"]["mjcf"] = "arm/capsules.xml"
    doc["joints"]["active"] = ["planar_joint2", "planar_joint3"]
    del doc["goal"]["planar_joint1"]
    rig = tmp_path / "tiny.toml"
    rig.write_text(dumps(doc, header="tiny: planar3's capsules, joints 2 and 3 driven (a test rig)"))
    return rig
