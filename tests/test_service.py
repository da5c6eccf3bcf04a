"""The service runner: latest-only inboxes, counters, bad-message handling, rate-limited warnings."""

import logging
import threading
import time
from types import SimpleNamespace

import numpy as np

import common.service
from common import keys
from common.messages import JointCommand
from common.service import RateLimitedLog, Service, ServiceOptions
from common.zenoh_session import ZenohSettings, free_port, loopback, open_session
from keyservo.rig.pipeline import query_stats


def test_rate_limited_log_suppresses_and_counts(caplog, monkeypatch):
    now = [100.0]
    monkeypatch.setattr(common.service, "time", SimpleNamespace(monotonic=lambda: now[0]))
    log = RateLimitedLog(logging.getLogger("t"), period_s=60)
    with caplog.at_level(logging.WARNING):
        for _ in range(5):                     # one shown, four suppressed
            log.warn("k", "boom")
            now[0] += 1.0
        log.warn("other", "bang")              # another key has its own period
        now[0] = 164.0                         # the period has passed since the first "boom"
        log.warn("k", "boom again")            # shown with the count of what was suppressed
        log.warn("k", "boom")                  # inside the new period: suppressed
        now[0] = 230.0
        log.warn("k", "boom late")             # one more suppressed since the last shown
        log.warn("other", "bang")              # nothing suppressed for this key: no suffix
        now[0] = 300.0
        log.warn("k", "quiet")                 # the count was reset when shown
    assert [r.getMessage() for r in caplog.records] == [
        "boom", "bang", "boom again (+4 similar)", "boom late (+1 similar)", "bang", "quiet"]


def _wait(cond, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_service_counts_bad_and_keeps_newest_only():
    """A consumer that is still busy when new messages arrive drops the older ones instead of queueing
    them: the handler blocks on its first message until all 20 are in, so at most 2 are ever handled."""
    port = free_port()
    options = ServiceOptions(zenoh=ZenohSettings(listen=(loopback(port),)))
    got: list[JointCommand] = []
    release = threading.Event()
    svc = Service("probe", options)
    with svc:
        def blocked_handler(cmd):
            got.append(cmd)
            release.wait(30)  # busy until every message has arrived: the inbox keeps only the newest

        svc.subscribe(keys.SERVO_COMMAND, JointCommand, blocked_handler)
        runner = threading.Thread(target=svc.run, daemon=True)
        runner.start()
        try:
            with open_session(ZenohSettings(connect=(loopback(port),))) as client:
                pub = client.declare_publisher(keys.key(keys.DEFAULT_RIG, keys.SERVO_COMMAND))
                assert _wait(lambda: pub.matching_status.matching), "the service's subscriber never matched"

                def stats():
                    return query_stats(client, keys.DEFAULT_RIG, "probe") or {}

                pub.put(b"not msgpack at all")
                assert _wait(lambda: stats().get("bad") == 1), stats()
                for i in range(20):
                    pub.put(JointCommand(seq=i, names=["a"], qdot=np.zeros(1)).encode())
                assert _wait(lambda: stats().get("received") == 21), stats()
                release.set()
                assert _wait(lambda: bool(got) and got[-1].seq == 19), [c.seq for c in got]
                final = stats()
        finally:
            release.set()
            svc.stop()
            runner.join(5)
    assert final["bad"] == 1
    assert final["received"] == 21
    assert len(got) <= 2, [c.seq for c in got]          # the one in the handler, then the newest
    assert final["dropped"] == 20 - len(got) >= 18
    assert got[-1].seq == 19  # the newest message is never the one lost
