"""keyservo.rig.router: a real router process routes between two client sessions; bad flags get one line."""

from __future__ import annotations

import subprocess
import sys
import threading

from common.zenoh_session import ZenohSettings, free_port, loopback, open_session
from keyservo.rig.pipeline import child_env


def test_two_clients_talk_through_the_router_process() -> None:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "keyservo.cli", "router", "--listen", loopback(port)],
                            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "listening on" in proc.stdout.readline()
        client = ZenohSettings(mode="client", connect=(loopback(port),))
        got = threading.Event()
        with open_session(client) as a, open_session(client) as b:
            b.declare_subscriber("keyservo/test/ping", lambda s: got.set())
            pub = a.declare_publisher("keyservo/test/ping")
            for _ in range(50):            # until the subscription has reached the router
                pub.put(b"x")
                if got.wait(0.1):
                    break
        assert got.is_set(), "nothing went through the router"
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert proc.returncode == 0


def _router(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "keyservo.cli", "router", *args], env=child_env(),
                          capture_output=True, text=True, timeout=60)


def test_a_router_refuses_another_mode_and_a_missing_config_in_one_line() -> None:
    for args, says in ((["--mode", "peer"], "router mode"), (["--zenoh-config", "/nonexistent.json5"], "no such file"),
                       (["--listen", "7447"], "tcp/127.0.0.1:7447")):
        out = _router(*args)
        assert out.returncode == 2, out
        lines = out.stderr.strip().splitlines()
        assert says in lines[-1] and "Traceback" not in out.stderr, out.stderr
