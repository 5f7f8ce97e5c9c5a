"""The console's web server: the page, a Server-Sent-Events stream of snapshots, and three commands.

Python's own `http.server` (a `ThreadingHTTPServer`, one thread per request) and
Server-Sent Events: the page needs one stream from the server and sends a command now
and then, which plain ``fetch`` POSTs do; SSE is a line protocol over an ordinary HTTP
response, so neither a WebSocket implementation nor a dependency is needed, and the
browser's EventSource reconnects by itself.

Every request but the page's static code must carry the console's token (``?token=`` in the URL it prints, or the
``X-Console-Token`` header the page sends): another local user, or a web page open in
the same browser that makes requests to localhost, does not know it. Routes:

=========================  ==================================================================
GET  /                     the page (console.html)
GET  /static/<file>        its script and style
GET  /api/snapshot         one snapshot (JSON): live state, or the replay document
GET  /api/events           live: a snapshot every `SNAPSHOT_PERIOD_S` as SSE ``data:`` lines
POST /api/target           live: ``{"x": .., "y": .., "sigma": ..}`` -> the operator's X_h
POST /api/stop             live: the operator's safe stop
=========================  ==================================================================
"""

from __future__ import annotations

import hmac
import json
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from usv_swarm.console.live import ConsoleRefused, LiveRun

STATIC = Path(__file__).resolve().parent / "static"
_STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8"}
#: Snapshots a second on the event stream: a smooth map, and well below what a browser draws.
SNAPSHOT_PERIOD_S = 0.1
#: The largest command body accepted [bytes]: a command is three numbers.
_MAX_BODY = 4096


class ConsoleServer(ThreadingHTTPServer):
    """Serves one source of snapshots, a `LiveRun` or a replay document, to anyone with `token`."""

    daemon_threads = True

    def __init__(self, address: tuple[str, int], token: str, *, live: LiveRun | None = None,
                 replay: dict | None = None):
        if (live is None) == (replay is None):
            raise TypeError("a console serves either a live run or a replay")
        self.token = token
        self.live = live
        self.replay_doc = replay
        self.stopping = threading.Event()
        super().__init__(address, _Handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{port}/?token={self.token}"

    def snapshot(self) -> dict:
        return self.live.snapshot() if self.live is not None else self.replay_doc

    def shutdown(self):
        self.stopping.set()  # ends the event streams, which would otherwise hold their threads
        super().shutdown()


class _Handler(BaseHTTPRequestHandler):
    server: ConsoleServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # noqa: A002 (BaseHTTPRequestHandler's name)
        """Quiet: a request per command and a stream per page would drown the console's own lines."""

    def _authorised(self, query: dict) -> bool:
        given = self.headers.get("X-Console-Token") or (query.get("token") or [""])[0]
        if hmac.compare_digest(given.encode(), self.server.token.encode()):
            return True
        self._send(HTTPStatus.FORBIDDEN, {"error": "missing or wrong token: open the URL the console printed"})
        return False

    def do_GET(self):
        url = urlsplit(self.path)
        if url.path == "/favicon.ico":  # browsers ask for it unasked, without the token
            self.send_response(HTTPStatus.NO_CONTENT)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        if url.path.startswith("/static/") and "/" not in url.path[len("/static/"):]:
            self._file(STATIC / url.path[len("/static/"):])  # the page's code, no data: no token needed
            return
        if not self._authorised(parse_qs(url.query)):
            return
        if url.path == "/":
            self._file(STATIC / "console.html")
        elif url.path == "/api/snapshot":
            self._send(HTTPStatus.OK, self.server.snapshot())
        elif url.path == "/api/events" and self.server.live is not None:
            self._stream()
        else:
            self._send(HTTPStatus.NOT_FOUND, {"error": f"no {url.path}"})

    def do_POST(self):
        url = urlsplit(self.path)
        if not self._authorised(parse_qs(url.query)):
            return
        live = self.server.live
        if live is None or url.path not in ("/api/target", "/api/stop"):
            self._send(HTTPStatus.NOT_FOUND, {"error": f"no {url.path} here" + (" (a replay)" if live is None else "")})
            return
        try:
            length = int(self.headers.get("Content-Length", "0"))
            if not 0 <= length <= _MAX_BODY:
                raise ValueError(f"a body of {length} bytes")
            body = json.loads(self.rfile.read(length) or b"{}")
            if url.path == "/api/stop":
                reply = live.safe_stop()
            else:
                reply = live.steer(float(body["x"]), float(body["y"]), float(body["sigma"]))
        except (ValueError, KeyError, TypeError) as exc:
            self._send(HTTPStatus.BAD_REQUEST, {"accepted": False, "reason": f"bad command: {exc}"})
            return
        except ConsoleRefused as exc:
            self._send(HTTPStatus.CONFLICT, {"accepted": False, "reason": str(exc)})
            return
        self._send(HTTPStatus.OK, reply)

    def _stream(self):
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.close_connection = True
        try:
            while not self.server.stopping.is_set():
                self.wfile.write(b"data: " + json.dumps(self.server.snapshot()).encode() + b"\n\n")
                self.wfile.flush()
                self.server.stopping.wait(SNAPSHOT_PERIOD_S)
        except (BrokenPipeError, ConnectionResetError):
            return  # the page was closed or reloaded

    def _file(self, path: Path):
        kind = _STATIC_TYPES.get(path.suffix)
        if kind is None or not path.is_file():
            self._send(HTTPStatus.NOT_FOUND, {"error": f"no {path.name}"})
            return
        self._send(HTTPStatus.OK, path.read_bytes(), kind)

    def _send(self, status: HTTPStatus, body, kind: str = "application/json"):
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(data)
