"""The service runner: latest-only inboxes, counters, bad-message handling, rate-limited warnings."""

import logging
import threading
import time

import numpy as np

from common import keys
from common.messages import JointCommand
from common.service import RateLimitedLog, Service, ServiceOptions
from common.zenoh_session import ZenohSettings, free_port, loopback, open_session
from keyservo.rig.pipeline import query_stats


def test_rate_limited_log_suppresses_and_counts(caplog):
    log = RateLimitedLog(logging.getLogger("t"), period_s=60)
    with caplog.at_level(logging.WARNING):
        for _ in range(5):
            log.warn("k", "boom")
        log.warn("other", "bang")
    assert [r.getMessage() for r in caplog.records] == ["boom", "bang"]


def test_service_counts_bad_and_keeps_newest_only():
    port = free_port()
    options = ServiceOptions(zenoh=ZenohSettings(listen=(loopback(port),)))
    got: list[JointCommand] = []
    svc = Service("probe", options)
    with svc:
        def slow_handler(cmd):
            got.append(cmd)
            time.sleep(0.2)  # slower than the publisher: older messages are replaced

        svc.subscribe(keys.SERVO_COMMAND, JointCommand, slow_handler)
        runner = threading.Thread(target=svc.run, daemon=True)
        runner.start()
        with open_session(ZenohSettings(connect=(loopback(port),))) as client:
            pub = client.declare_publisher(keys.key(keys.DEFAULT_RIG, keys.SERVO_COMMAND))
            time.sleep(0.5)
            pub.put(b"not msgpack at all")
            time.sleep(0.1)
            for i in range(20):
                pub.put(JointCommand(seq=i, names=["a"], qdot=np.zeros(1)).encode())
                time.sleep(0.02)
            time.sleep(0.6)
            stats = query_stats(client, keys.DEFAULT_RIG, "probe")
        svc.stop()
        runner.join(5)
    assert stats["bad"] == 1
    assert stats["received"] == 21
    assert stats["dropped"] > 0 and len(got) + stats["dropped"] == 20
    assert got[-1].seq == 19  # the newest message is never the one lost
