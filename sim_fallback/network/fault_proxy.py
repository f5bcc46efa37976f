"""A TCP proxy that breaks connections the way a lab's network and a dying server do (issue 29).

It sits between the robot daemons and the server, on 127.0.0.1, and for each
response decides, from a seeded random stream, whether to:

* **drop** it: the request reached the server and was carried out, and the
  answer never arrives (the connection closes as the response starts): the
  fault that stranded leases;
* **cut** it part-way: the status line and some of the body arrive, then the
  connection closes;
* **delay** it by some latency;
* or pass it.

A new connection may also be **reset** before anything is forwarded (the
request never reaches the server).  While the server is down the proxy
accepts and resets, as a refused connection looks to a client behind a
load balancer.  HTTP/1.1 without pipelining has one response in flight per
connection, so the first bytes from the server after the client last sent
something begin a response: the proxy needs no HTTP parser.
"""

from __future__ import annotations

import asyncio
import random
import socket
import struct
import threading
from dataclasses import dataclass, field


@dataclass(frozen=True)
class FaultRates:
    drop_response: float = 0.0  # per response
    cut_response: float = 0.0  # per response
    reset: float = 0.0  # per connection, before the request is forwarded
    delay: float = 0.0  # per response
    delay_seconds: tuple[float, float] = (0.0, 0.2)  # the latency a delayed response gets, uniform

    def __post_init__(self) -> None:
        for name in ("drop_response", "cut_response", "reset", "delay"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a probability, between 0 and 1")
        if self.drop_response + self.cut_response > 1.0:
            raise ValueError("drop_response + cut_response cannot exceed 1")


@dataclass
class FaultCounts:
    connections: int = 0
    responses: int = 0
    dropped_responses: int = 0
    cut_responses: int = 0
    resets: int = 0
    delayed_responses: int = 0
    upstream_refused: int = 0  # connections reset because the server was not listening

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class FaultProxy:
    """``FaultProxy(upstream_port).start()``; point clients at ``url``; ``stop()`` when done.  ``rates`` may be changed while it runs."""

    upstream_port: int
    rates: FaultRates = field(default_factory=FaultRates)
    seed: int = 0
    upstream_host: str = "127.0.0.1"
    counts: FaultCounts = field(default_factory=FaultCounts)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.AbstractServer | None = None
        self.port: int | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> FaultProxy:
        ready = threading.Event()

        def serve() -> None:
            self._loop = asyncio.new_event_loop()
            self._server = self._loop.run_until_complete(asyncio.start_server(self._connection, "127.0.0.1", 0))
            self.port = self._server.sockets[0].getsockname()[1]
            ready.set()
            self._loop.run_forever()
            self._loop.close()

        self._thread = threading.Thread(target=serve, name="fault-proxy", daemon=True)
        self._thread.start()
        if not ready.wait(10):
            raise RuntimeError("the fault proxy did not start listening")
        return self

    def stop(self) -> None:
        if self._loop is None:
            return

        async def shut() -> None:
            self._server.close()
            for task in asyncio.all_tasks():
                if task is not asyncio.current_task():
                    task.cancel()
            self._loop.stop()

        asyncio.run_coroutine_threadsafe(shut(), self._loop)
        self._thread.join(timeout=10)
        self._loop = None

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- one connection --------------------------------------------------------------

    async def _connection(self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        self.counts.connections += 1
        if self._rng.random() < self.rates.reset:
            self.counts.resets += 1
            _reset(client_writer)
            return
        try:
            upstream_reader, upstream_writer = await asyncio.open_connection(self.upstream_host, self.upstream_port)
        except OSError:
            self.counts.upstream_refused += 1
            _reset(client_writer)
            return
        request_sent = asyncio.Event()  # set when the client has sent bytes the server has not answered yet
        to_server = asyncio.ensure_future(self._requests(client_reader, upstream_writer, request_sent))
        to_client = asyncio.ensure_future(self._responses(upstream_reader, client_writer, request_sent))
        try:
            await asyncio.wait({to_server, to_client}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (to_server, to_client):
                task.cancel()
            for writer in (upstream_writer, client_writer):
                writer.transport.abort()

    async def _requests(self, client_reader: asyncio.StreamReader, upstream_writer: asyncio.StreamWriter, request_sent: asyncio.Event) -> None:
        while data := await client_reader.read(65536):
            request_sent.set()
            upstream_writer.write(data)
            await upstream_writer.drain()

    async def _responses(self, upstream_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter, request_sent: asyncio.Event) -> None:
        while data := await upstream_reader.read(65536):
            if request_sent.is_set():  # the first bytes of an answer: decide its fate once
                request_sent.clear()
                self.counts.responses += 1
                fate = self._rng.random()
                if fate < self.rates.drop_response:
                    self.counts.dropped_responses += 1
                    return  # both sides are closed: the request was carried out, its answer is lost
                if fate < self.rates.drop_response + self.rates.cut_response:
                    self.counts.cut_responses += 1
                    client_writer.write(data[: max(1, len(data) // 2)])
                    await client_writer.drain()
                    return
                if self._rng.random() < self.rates.delay:
                    self.counts.delayed_responses += 1
                    await asyncio.sleep(self._rng.uniform(*self.rates.delay_seconds))
            client_writer.write(data)
            await client_writer.drain()


def _reset(writer: asyncio.StreamWriter) -> None:
    """Close with a TCP reset (RST), not a polite FIN: what a crashed peer's kernel sends."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()
