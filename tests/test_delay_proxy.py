"""keyservo.rig.delay_proxy on loopback: a real TCP echo through it shows the one-way delay and its jitter
bound, bytes never reorder under jitter, a stop cuts every connection, and a bad argument gets one line."""

from __future__ import annotations

import random
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from common.zenoh_session import free_port
from keyservo.rig.delay_proxy import READY, DelayLine
from keyservo.rig.pipeline import child_env

LOAD_SLACK_S = 0.040   # a loaded 2-core machine delays processes; it never makes the delay line early


@contextmanager
def echo_server() -> Iterator[int]:
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    stop = threading.Event()

    def serve_one(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    def accept() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            threading.Thread(target=serve_one, args=(conn,), daemon=True).start()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield port
    finally:
        stop.set()
        thread.join()
        srv.close()


@contextmanager
def proxy(to_port: int, *args: str) -> Iterator[tuple[int, subprocess.Popen]]:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "keyservo.rig.delay_proxy", "--listen", f"127.0.0.1:{port}",
                             "--to", f"127.0.0.1:{to_port}", *args], stdout=subprocess.PIPE, text=True,
                            env=child_env())
    try:
        assert READY in proc.stdout.readline()
        yield port, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        data = sock.recv(n - len(out))
        assert data, "the proxy closed the connection"
        out += data
    return bytes(out)


def test_round_trips_take_twice_the_delay_within_the_jitter_bound() -> None:
    delay, jitter = 0.030, 0.005
    with echo_server() as echo, proxy(echo, "--delay-ms", "30", "--jitter-ms", "5", "--seed", "1") as (port, _):
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            rtts = []
            for i in range(25):
                msg = f"ping {i:04d}".encode()
                t0 = time.perf_counter()
                sock.sendall(msg)
                assert _recv_exactly(sock, len(msg)) == msg
                rtts.append(time.perf_counter() - t0)
    lo, hi = 2 * (delay - jitter), 2 * (delay + jitter)
    within = sum(r <= hi + LOAD_SLACK_S for r in rtts) / len(rtts)
    print(f"round trips through 30 ± 5 ms each way: min {min(rtts) * 1e3:.1f} median "
          f"{statistics.median(rtts) * 1e3:.1f} max {max(rtts) * 1e3:.1f} ms (bound {lo * 1e3:.0f}-{hi * 1e3:.0f}; "
          f"{100 * within:.0f} % within {(hi + LOAD_SLACK_S) * 1e3:.0f} ms)")
    assert min(rtts) >= lo - 0.001, f"a round trip of {min(rtts) * 1e3:.1f} ms beat the delay line"
    assert lo <= statistics.median(rtts) <= hi + LOAD_SLACK_S / 2
    assert within >= 0.8, "round trips out of the jitter bound (beyond what a loaded machine adds)"
    assert max(rtts) - min(rtts) >= 0.002, "no jitter at all"


def test_the_delay_model_keeps_each_chunk_within_the_jitter_bound_and_in_order() -> None:
    """The release rule itself: r = max(r_prev, a + d + j), j uniform in [-J, J], never before its arrival."""
    line = DelayLine(0.020, 0.005, random.Random(3), 1 << 20)
    arrivals = [i * 0.0005 for i in range(4000)]          # chunks 0.5 ms apart: closer than the jitter
    releases = [line.release_time(a) for a in arrivals]
    delays = [r - a for a, r in zip(arrivals, releases)]
    assert all(b >= a for a, b in zip(releases, releases[1:])), "a chunk released before the one ahead of it"
    assert min(delays) >= 0.015 - 1e-9 and max(delays) <= 0.025 + 1e-9, (min(delays), max(delays))
    spaced = DelayLine(0.020, 0.005, random.Random(4), 1 << 20)
    free = [spaced.release_time(i * 0.1) - i * 0.1 for i in range(2000)]   # 100 ms apart: never held back
    assert abs(statistics.mean(free) - 0.020) < 0.0005 and max(free) - min(free) > 0.009
    assert [round(d, 9) for d in (DelayLine(0.0, 0.0, random.Random(), 1).release_time(a) - a
                                  for a in (1.0, 2.0))] == [0.0, 0.0]


def test_jitter_never_reorders_the_bytes_of_a_connection() -> None:
    rng = random.Random(7)
    blob = bytes(rng.getrandbits(8) for _ in range(600_000))
    with echo_server() as echo, proxy(echo, "--delay-ms", "5", "--jitter-ms", "5") as (port, _):
        with socket.create_connection(("127.0.0.1", port)) as sock:
            def send() -> None:
                i = 0
                while i < len(blob):   # many small writes, so many chunks draw their own jitter
                    n = rng.randint(1, 3000)
                    sock.sendall(blob[i:i + n])
                    i += n
                    if rng.random() < 0.1:
                        time.sleep(0.001)
            sender = threading.Thread(target=send)
            sender.start()
            got = _recv_exactly(sock, len(blob))
            sender.join()
    assert got == blob, "bytes came back reordered or changed"


def test_a_stopped_proxy_cuts_its_connections_and_refuses_new_ones() -> None:
    with echo_server() as echo, proxy(echo, "--delay-ms", "1") as (port, proc):
        sock = socket.create_connection(("127.0.0.1", port))
        sock.sendall(b"x")
        assert _recv_exactly(sock, 1) == b"x"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        sock.settimeout(5)
        try:
            cut = sock.recv(10) == b""
        except ConnectionResetError:
            cut = True
        sock.close()
        assert cut and time.monotonic() - t0 < 2.0, "the connection outlived the proxy"
        assert proc.wait(timeout=5) == 0
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            refused = False
        except OSError:
            refused = True
        assert refused, "the stopped proxy still accepts connections"


def test_a_bad_argument_gets_one_line() -> None:
    for args, says in ((["--listen", "nowhere", "--to", "127.0.0.1:7447"], "must look like"),
                       (["--listen", "127.0.0.1:7448", "--to", "127.0.0.1:7447", "--delay-ms", "-3"], ">= 0"),
                       (["--listen", "127.0.0.1:7448"], "--to")):
        out = subprocess.run([sys.executable, "-m", "keyservo.rig.delay_proxy", *args], capture_output=True,
                             text=True, timeout=30, env=child_env())
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2 and len(lines) == 1 and says in lines[0], out.stderr
