"""A user-space TCP proxy that delays a link: ``--listen HOST:PORT`` forwarded to ``--to HOST:PORT``.

For kernels without ``tc netem``: put it between a service and the router to give that link a one-way
delay; stop it (SIGINT/SIGTERM: every connection is reset) to cut the link.

Delay model, applied to each direction of each connection on its own: a chunk of bytes read at time
``a`` is written out at ``r = max(r_prev, a + d + j)``, where ``d`` is ``--delay-ms``, ``j`` is drawn
uniformly from ``[-J, +J]`` (``J`` = ``--jitter-ms``; ``a + d + j`` is never before ``a``) and ``r_prev`` is
the release time of the chunk before it. So the jitter never reorders a connection's bytes (a chunk
that drew a short delay waits for the one before it), as on a real TCP link. The bytes waiting in one
direction are bounded (``--buffer-kb``): past that the proxy stops reading, and the sender feels TCP
backpressure as it would from a slow link, instead of a queue growing without end.
"""

from __future__ import annotations

import asyncio
import collections
import math
import random
import signal
import socket
import sys

from common.settings import ArgumentParser

CHUNK = 65536
READY = "delay proxy listening on"


def host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{text!r} must look like 127.0.0.1:7447")
    return host, int(port)


class DelayLine:
    """One direction of one connection: read, hold each chunk until its release time, write."""

    def __init__(self, delay_s: float, jitter_s: float, rng: random.Random, buffer_bytes: int) -> None:
        self.delay_s, self.jitter_s, self.rng, self.limit = delay_s, jitter_s, rng, buffer_bytes
        self.chunks: collections.deque[tuple[float, bytes]] = collections.deque()
        self.held = 0
        self.last_release = 0.0
        self.changed = asyncio.Event()

    def release_time(self, arrival: float) -> float:
        j = self.rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s > 0 else 0.0
        self.last_release = max(self.last_release, arrival + max(0.0, self.delay_s + j))
        return self.last_release

    async def pump_in(self, reader: asyncio.StreamReader) -> None:
        loop = asyncio.get_running_loop()
        while True:
            while self.held > self.limit:          # backpressure: the writer is behind
                self.changed.clear()
                await self.changed.wait()
            data = await reader.read(CHUNK)
            self.chunks.append((self.release_time(loop.time()), data))  # b"": the end of the stream
            self.held += len(data)
            self.changed.set()
            if not data:
                return

    async def pump_out(self, writer: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        while True:
            while not self.chunks:
                self.changed.clear()
                await self.changed.wait()
            release, data = self.chunks.popleft()
            if (wait := release - loop.time()) > 0:
                await asyncio.sleep(wait)
            if not data:
                if writer.can_write_eof():
                    writer.write_eof()
                return
            writer.write(data)
            self.held -= len(data)
            self.changed.set()
            await writer.drain()


class DelayProxy:
    def __init__(self, listen: tuple[str, int], to: tuple[str, int], delay_ms: float, jitter_ms: float,
                 seed: int | None = None, buffer_kb: int = 2048) -> None:
        self.listen, self.to = listen, to
        self.delay_s, self.jitter_s = delay_ms / 1e3, jitter_ms / 1e3
        self.rng = random.Random(seed)
        self.buffer_bytes = buffer_kb * 1024
        self.writers: set[asyncio.StreamWriter] = set()
        self.handlers: set[asyncio.Task] = set()

    def _line(self) -> DelayLine:
        return DelayLine(self.delay_s, self.jitter_s, self.rng, self.buffer_bytes)

    async def _handle(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        self.handlers.add(asyncio.current_task())
        try:
            await self._forward(c_reader, c_writer)
        except asyncio.CancelledError:  # the proxy stops: the connection is cut below
            pass
        finally:
            self.handlers.discard(asyncio.current_task())

    async def _forward(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        try:
            u_reader, u_writer = await asyncio.open_connection(*self.to)
        except OSError:
            c_writer.transport.abort()
            return
        pair = (c_writer, u_writer)
        for w in pair:
            w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.writers.add(w)
        up, down = self._line(), self._line()
        tasks = [asyncio.create_task(t) for t in (up.pump_in(c_reader), up.pump_out(u_writer),
                                                   down.pump_in(u_reader), down.pump_out(c_writer))]
        try:
            # both directions finished (each side closed its end), or one failed: then drop the connection
            await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
        finally:
            for t in tasks:
                t.cancel()
            for w in pair:
                w.transport.abort()
                self.writers.discard(w)

    async def serve(self, stop: asyncio.Event) -> None:
        server = await asyncio.start_server(self._handle, *self.listen, reuse_address=True)
        print(f"{READY} {self.listen[0]}:{self.listen[1]} -> {self.to[0]}:{self.to[1]} "
              f"(delay {self.delay_s * 1e3:g} ms, jitter {self.jitter_s * 1e3:g} ms)", flush=True)
        async with server:
            await stop.wait()
            server.close()
            for w in list(self.writers):           # a cut link: every connection reset at once
                w.transport.abort()
            for t in list(self.handlers):
                t.cancel()
            await asyncio.gather(*self.handlers, return_exceptions=True)


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="python -m keyservo.rig.delay_proxy", description=__doc__.splitlines()[0])
    parser.add_argument("--listen", required=True, metavar="HOST:PORT", help="where clients connect")
    parser.add_argument("--to", required=True, metavar="HOST:PORT", help="where their bytes go (the router)")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="fixed one-way delay, each direction")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="± uniform jitter on the delay")
    parser.add_argument("--seed", type=int, default=None, help="seed of the jitter draws")
    parser.add_argument("--buffer-kb", type=int, default=2048, help="bytes held per direction before backpressure")
    args = parser.parse_args(argv)
    try:
        listen, to = host_port(args.listen), host_port(args.to)
        if not all(math.isfinite(v) and v >= 0 for v in (args.delay_ms, args.jitter_ms)):
            raise ValueError("--delay-ms and --jitter-ms must be finite numbers >= 0")
        if args.buffer_kb <= 0:
            raise ValueError("--buffer-kb must be positive")
    except ValueError as exc:
        parser.error(str(exc))
    proxy = DelayProxy(listen, to, args.delay_ms, args.jitter_ms, args.seed, args.buffer_kb)

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await proxy.serve(stop)

    try:
        asyncio.run(run())
    except OSError as exc:
        print(f"{parser.prog}: error: cannot listen on {args.listen}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
