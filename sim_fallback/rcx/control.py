"""The RCX emulator's control socket (``evohil sim rcx --control PATH``): the operator's hands on the emulated robot.

A real operator picks the robot up and puts it on a pose card's mark; an
emulated robot is put there through this socket, so that the operator policy
and a pose card can be exercised through the emulator as on hardware.  One
JSON line in, one JSON line back, on a Unix socket:

* ``{"place": {"x_cm": X, "y_cm": Y, "heading_deg": H}}`` puts the robot there;
  the answer is ``{"pose": [x_cm, y_cm, heading_rad]}``, or ``{"error": why}``
  (the body would be in a wall or a can, a malformed request) and the robot stays;
* ``{"pose": null}`` answers where it stands now.
"""

from __future__ import annotations

import json
import math
import os
import socket
import socketserver
import stat
import threading
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .server import RcxEmulator

REQUEST_MAX_BYTES = 4096


def answer(emulator: "RcxEmulator", line: bytes) -> dict[str, Any]:
    """The reply to one request line; nothing moves on an error."""
    try:
        request = json.loads(line)
        if not isinstance(request, dict) or len(request) != 1 or next(iter(request)) not in ("place", "pose"):
            raise ValueError('a request is {"place": {"x_cm", "y_cm", "heading_deg"}} or {"pose": null}')
        if "place" in request:
            where = request["place"]
            if not isinstance(where, dict) or set(where) != {"x_cm", "y_cm", "heading_deg"}:
                raise ValueError("place takes exactly x_cm, y_cm and heading_deg")
            numbers = [where[k] for k in ("x_cm", "y_cm", "heading_deg")]
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in numbers):
                raise ValueError("x_cm, y_cm and heading_deg must be finite numbers")
            emulator.place((numbers[0], numbers[1], math.radians(numbers[2])))
        return {"pose": list(emulator.robot.pose)}
    except (ValueError, OverflowError) as exc:  # json.JSONDecodeError is a ValueError; an integer too large for a float overflows
        return {"error": str(exc)}


def serve_control(emulator: "RcxEmulator", path: str) -> socketserver.UnixStreamServer:
    """Listen on a Unix socket at ``path`` in a thread of its own; ``shutdown()`` and ``server_close()`` it when done."""
    if os.path.exists(path):
        if not stat.S_ISSOCK(os.stat(path).st_mode):
            raise ValueError(f"{path} exists and is not a socket: not replacing it")
        os.unlink(path)  # a killed emulator's socket file stays behind

    class Handler(socketserver.StreamRequestHandler):
        timeout = 5.0  # a client that connects and says nothing does not hold the socket

        def handle(self) -> None:
            line = self.rfile.readline(REQUEST_MAX_BYTES)
            self.wfile.write((json.dumps(answer(emulator, line)) + "\n").encode())

    server = socketserver.UnixStreamServer(path, Handler)
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, name="rcx-control", daemon=True).start()
    return server


def request(path: str, body: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
    """Send one request to an emulator's control socket; its answer."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
        conn.settimeout(timeout)
        conn.connect(path)
        conn.sendall((json.dumps(body) + "\n").encode())
        data = b""
        while not data.endswith(b"\n"):
            chunk = conn.recv(REQUEST_MAX_BYTES)
            if not chunk:
                break
            data += chunk
    return json.loads(data)


def place(path: str, x_cm: float, y_cm: float, heading_deg: float) -> tuple[float, float, float]:
    """Put the emulated robot at a pose (a pose card's mark); ValueError with the emulator's reason if it refuses."""
    reply = request(path, {"place": {"x_cm": x_cm, "y_cm": y_cm, "heading_deg": heading_deg}})
    if "error" in reply:
        raise ValueError(reply["error"])
    return tuple(reply["pose"])  # type: ignore[return-value]
