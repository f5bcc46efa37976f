"""The fault-injecting proxy itself (sim_fallback/network/fault_proxy.py), in front of a real HTTP server on 127.0.0.1."""

from __future__ import annotations

import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from sim_fallback.network.fault_proxy import FaultProxy, FaultRates


class _Counting(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive, as uvicorn and httpx speak it
    served: list[str] = []

    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        body = self.rfile.read(int(self.headers["Content-Length"]))
        self.served.append(body.decode())
        answer = b'{"ok": true, "padding": "' + b"x" * 4000 + b'"}'
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(answer)))
        self.end_headers()
        self.wfile.write(answer)

    def log_message(self, *args) -> None:
        pass


@pytest.fixture
def upstream():
    _Counting.served = []
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Counting)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def post(proxy: FaultProxy, body: str) -> httpx.Response:
    with httpx.Client(base_url=proxy.url, timeout=5) as client:
        return client.post("/x", content=body)


def test_a_clean_proxy_passes_requests_and_answers_through(upstream):
    with FaultProxy(upstream.server_address[1]) as proxy:
        assert post(proxy, "one").json()["ok"] is True
        with httpx.Client(base_url=proxy.url, timeout=5) as client:  # several requests on one kept-alive connection
            assert [client.post("/x", content=str(i)).status_code for i in range(3)] == [200] * 3
    assert _Counting.served == ["one", "0", "1", "2"]
    assert proxy.counts.responses == 4 and proxy.counts.connections == 2


def test_a_dropped_answer_was_carried_out_by_the_server(upstream):
    with FaultProxy(upstream.server_address[1], FaultRates(drop_response=1.0)) as proxy:
        with pytest.raises(httpx.RemoteProtocolError):
            post(proxy, "lease me")
    assert _Counting.served == ["lease me"], "the request reached the server: only its answer was lost"
    assert proxy.counts.dropped_responses == 1


def test_a_cut_answer_arrives_in_part_and_the_client_sees_a_broken_response(upstream):
    with FaultProxy(upstream.server_address[1], FaultRates(cut_response=1.0)) as proxy:
        with pytest.raises((httpx.RemoteProtocolError, httpx.ReadError)):
            post(proxy, "result")
    assert _Counting.served == ["result"] and proxy.counts.cut_responses == 1


def test_a_reset_connection_never_reaches_the_server(upstream):
    with FaultProxy(upstream.server_address[1], FaultRates(reset=1.0)) as proxy:
        with pytest.raises((httpx.ReadError, httpx.RemoteProtocolError, httpx.ConnectError)):
            post(proxy, "heartbeat")
    assert _Counting.served == [] and proxy.counts.resets == 1


def test_a_delayed_answer_arrives_whole_and_late(upstream):
    with FaultProxy(upstream.server_address[1], FaultRates(delay=1.0, delay_seconds=(0.3, 0.3))) as proxy:
        started = time.monotonic()
        assert post(proxy, "slow").json()["ok"] is True
        assert time.monotonic() - started >= 0.3
    assert proxy.counts.delayed_responses == 1


def test_a_server_that_is_down_looks_like_a_reset_connection():
    from evohil.demo import free_port

    with FaultProxy(free_port()) as proxy:  # nothing listens there
        with pytest.raises((httpx.ReadError, httpx.RemoteProtocolError, httpx.ConnectError)):
            post(proxy, "anyone?")
    assert proxy.counts.upstream_refused == 1


@pytest.mark.parametrize("rates", [{"drop_response": 1.5}, {"reset": -0.1}, {"drop_response": 0.6, "cut_response": 0.6}])
def test_rates_that_are_not_probabilities_are_refused(rates):
    with pytest.raises(ValueError):
        FaultRates(**rates)
