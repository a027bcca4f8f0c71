"""The dashboard's HTTP side: the page's files, the SSE stream, the JSON API and the
same-origin gate in front of every request (testbed.ui.same_origin); testbed.ui.dashboard holds
what it serves.

Each request runs in its own thread (ThreadingHTTPServer); an SSE stream holds its thread
for as long as the page stays, writing the batches its Client queue collects.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from http import HTTPStatus
from http.cookies import SimpleCookie
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING

from testbed.json_payload import encode
from testbed.telemetry.commands import MAX_PAYLOAD
from testbed.ui.same_origin import Refusal

if TYPE_CHECKING:
    from testbed.ui.dashboard import Dashboard

STATIC = {"/": ("index.html", "text/html; charset=utf-8"),
          "/index.html": ("index.html", "text/html; charset=utf-8"),
          "/app.js": ("app.js", "text/javascript; charset=utf-8"),
          "/style.css": ("style.css", "text/css; charset=utf-8"),
          # index.html links the SVG; /favicon.ico is what a browser asks for without (or before) it
          "/favicon.svg": ("favicon.svg", "image/svg+xml"),
          "/favicon.ico": ("favicon.svg", "image/svg+xml")}
COOKIE = "testbed_dashboard"
CSRF_META = b'<meta name="testbed-csrf" content="">'  # index.html's placeholder, filled per page
# on every response: no other site may frame the page (a click on Start through an invisible frame)
SECURITY_HEADERS = {"X-Frame-Options": "DENY", "Content-Security-Policy": "frame-ancestors 'none'",
                    "X-Content-Type-Options": "nosniff", "Referrer-Policy": "same-origin"}
COMMAND_PATHS = ("/api/cmd/", "/api/login", "/api/logout")
KEEPALIVE_S = 10.0


class BadRequest(ValueError):
    """A request the server refuses with 400; the message is the reason."""


def parse_body(body: bytes) -> dict:
    """A command's JSON object body (empty = {}), or BadRequest saying what is wrong."""
    if len(body) > MAX_PAYLOAD:
        raise BadRequest(f"body of {len(body)} bytes is larger than {MAX_PAYLOAD}")
    if not body.strip():
        return {}
    try:
        value = json.loads(body.decode("utf-8"), parse_constant=_no_constant)
    except UnicodeDecodeError as e:
        raise BadRequest(f"body is not UTF-8 text (byte {e.start})") from None
    except ValueError as e:
        raise BadRequest(f"body is not JSON: {e}") from None
    if not isinstance(value, dict):
        raise BadRequest(f"body must be a JSON object, got {type(value).__name__}")
    return value


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number")


class DashboardServer(ThreadingHTTPServer):
    daemon_threads = True
    dashboard: Dashboard


class DashboardHandler(BaseHTTPRequestHandler):
    server: DashboardServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the stdlib's name
        pass  # quiet: a page polls; errors reach the page as JSON

    @property
    def dash(self) -> Dashboard:
        return self.server.dashboard

    def _token(self) -> str | None:
        c = SimpleCookie(self.headers.get("Cookie", ""))
        return c[COOKIE].value if COOKIE in c else None

    def _send(self, status: int, body: bytes, ctype: str, headers: Mapping[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (SECURITY_HEADERS | dict(headers or {})).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, status: int, doc: Mapping, headers: Mapping[str, str] | None = None) -> None:
        self._send(status, encode(doc), "application/json", headers)

    def _refuse(self, r: Refusal) -> None:
        """403 with the reason; the connection closes (an unread body is never parsed)."""
        self.dash.refused(r)
        self.close_connection = True
        self._json(HTTPStatus.FORBIDDEN, {"error": r.reason}, {"Connection": "close"})

    def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
        path = self.path.split("?", 1)[0]
        refused = self.dash.guard.host_ok(self.headers.get("Host"))
        if refused is not None:  # a rebinding page must not read the page's token or the telemetry
            return self._refuse(refused)
        if path in STATIC:
            name, ctype = STATIC[path]
            try:
                body = (self.dash.data_dir / name).read_bytes()
            except OSError:
                return self._json(HTTPStatus.NOT_FOUND, {"error": f"{name} is not installed"})
            if name == "index.html":
                token = self.dash.guard.tokens.issue()
                body = body.replace(CSRF_META, f'<meta name="testbed-csrf" content="{token}">'.encode())
            return self._send(HTTPStatus.OK, body, ctype)
        if path == "/events":
            return self._events()
        if path == "/api/config":
            return self._json(HTTPStatus.OK, self.dash.config_doc())
        if path == "/api/stats":
            return self._json(HTTPStatus.OK, self.dash.stats_doc())
        if path == "/api/session":
            return self._json(HTTPStatus.OK, self.dash.session_doc(self._token()))
        self._json(HTTPStatus.NOT_FOUND, {"error": f"no such page: {path}"})

    def do_OPTIONS(self) -> None:  # noqa: N802
        """A CORS preflight: never granted, so no other site's page sends a JSON command."""
        self._refuse(Refusal("preflight", f"cross-origin request to {self.path.split('?', 1)[0]} refused: "
                                          "this dashboard grants no CORS preflight"))

    def do_POST(self) -> None:  # noqa: N802
        path = self.path.split("?", 1)[0]
        guard = self.dash.guard
        refused = guard.command_ok(self.headers) if path.startswith(COMMAND_PATHS) \
            else guard.host_ok(self.headers.get("Host"))
        if refused is not None:
            return self._refuse(refused)
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            n = -1
        if not 0 <= n <= MAX_PAYLOAD:
            self.close_connection = True
            return self._json(HTTPStatus.BAD_REQUEST, {"error": f"body must be 0..{MAX_PAYLOAD} bytes "
                                                                "with a Content-Length"})
        body = self.rfile.read(n)
        try:
            if path.startswith("/api/cmd/"):
                status, reply = self.dash.command(path.removeprefix("/api/cmd/"), body, self._token())
                return self._json(status, {"command": reply.command, "accepted": reply.accepted,
                                           "reason": reply.reason})
            if path == "/api/login":
                doc = parse_body(body)
                user, password = doc.get("user"), doc.get("password")
                if not isinstance(user, str) or not user or not isinstance(password, str):
                    raise BadRequest("login expects {\"user\": text, \"password\": text}")
                try:
                    token, sess = self.dash.login(user, password)
                except PermissionError as e:
                    return self._json(HTTPStatus.UNAUTHORIZED, {"error": str(e)})
                return self._json(HTTPStatus.OK, sess, {
                    "Set-Cookie": f"{COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict"})
            if path == "/api/logout":
                self.dash.logout(self._token())
                return self._json(HTTPStatus.OK, self.dash.session_doc(None),
                                  {"Set-Cookie": f"{COOKIE}=; Path=/; Max-Age=0"})
        except BadRequest as e:
            return self._json(HTTPStatus.BAD_REQUEST, {"error": str(e)})
        self._json(HTTPStatus.NOT_FOUND, {"error": f"no such endpoint: POST {path}"})

    def _events(self) -> None:
        dash = self.dash
        client = dash.add_client()
        self.close_connection = True
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            self._sse(dash.snapshot())
            while not client.closed:
                if not client.ready.wait(KEEPALIVE_S):
                    self.wfile.write(b": keep-alive\n\n")
                    self.wfile.flush()
                    continue
                chunks, resync = client.take()
                if resync:
                    chunks = [dash.snapshot()]  # what was dropped is in the snapshot
                for c in chunks:
                    self._sse(c, flush=False)
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass  # the page went away
        finally:
            dash.remove_client(client)

    def _sse(self, chunk: bytes, flush: bool = True) -> None:
        self.wfile.write(b"data: " + chunk + b"\n\n")
        if flush:
            self.wfile.flush()


__all__ = ["BadRequest", "COOKIE", "DashboardHandler", "DashboardServer", "STATIC", "parse_body"]
