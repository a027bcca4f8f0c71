"""A TCP front for a WebSocket server that cannot check the Origin of its clients itself.

Browsers let any web page open a WebSocket to 127.0.0.1 (WebSockets are not bound by the
same-origin policy): only the server can tell a page it trusts from another, by the
Origin header of the opening handshake. foxglove-sdk's server has no such check, so the
bridge puts this gate on the public address: it reads each client's HTTP upgrade request,
answers 403 with a one-line reason when its Origin is not allowed, and otherwise relays
the connection byte for byte (handshake included) to the server behind it, which listens
on a random loopback address (127.a.b.c: a page scanning 127.0.0.1 does not find it; a
process on this computer can, as it can read the zenoh telemetry).

A client without an Origin header is not a browser page (the Foxglove desktop app's
native socket, scripts) and is let through; "null" (a sandboxed frame or a file:// page)
is refused unless allowed by name.
"""

from __future__ import annotations

import secrets
import socket
import socketserver
import threading
from collections.abc import Callable, Iterable

HANDSHAKE_TIMEOUT_S = 5.0  # a client that sends no complete request head by then is dropped
MAX_HEAD = 16 * 1024  # bytes of request head read before the check
CHUNK = 64 * 1024


def hidden_loopback() -> str:
    """A random address in 127.0.0.0/8 (Linux routes all of it to the loopback interface)."""
    a, b, c = secrets.token_bytes(3)
    return f"127.{a}.{b}.{min(max(c, 1), 254)}"


def request_headers(head: bytes) -> dict[str, str]:
    """The header fields of an HTTP request head (names lower-case; the first of repeats)."""
    out: dict[str, str] = {}
    for line in head.decode("latin-1").split("\r\n")[1:]:
        name, sep, value = line.partition(":")
        if sep and name.strip():
            out.setdefault(name.strip().lower(), value.strip())
    return out


class OriginGate:
    """Listen on host:port; relay to `upstream` the clients whose Origin is allowed.

    `allowed`: the origins a browser page may connect from ("https://app.foxglove.dev");
    `on_refused(reason)` is called (from a connection's thread) for every client refused.
    OSError from the bind (a taken port) reaches the caller. `close()` ends every relay.
    """

    def __init__(self, host: str, port: int, upstream: tuple[str, int], allowed: Iterable[str],
                 on_refused: Callable[[str], None] | None = None):
        self.upstream = upstream
        self.allowed = frozenset(o.rstrip("/").lower() for o in allowed)
        self.on_refused = on_refused
        self.refused = 0
        self.last_refused = ""
        self._lock = threading.Lock()
        self._open: set[socket.socket] = set()
        gate = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self) -> None:
                gate._serve(self.request)

        class Server(socketserver.ThreadingTCPServer):
            daemon_threads = True
            allow_reuse_address = True
            address_family = socket.AF_INET6 if ":" in host else socket.AF_INET

        self._server = Server((host.strip("[]"), port), Handler)
        self.port: int = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="origin-gate", daemon=True)
        self._thread.start()

    def refusal(self, headers: dict[str, str]) -> str | None:
        """Why a client with these handshake headers is refused, or None."""
        origin = headers.get("origin")
        if origin is None or origin.rstrip("/").lower() in self.allowed:
            return None
        allowed = ", ".join(sorted(self.allowed)) or "none"
        return (f"Origin {origin!r} is not allowed (allowed: {allowed}; no Origin: non-browser "
                f"clients); add --allow-origin {origin} to trust it")

    def _serve(self, client: socket.socket) -> None:
        client.settimeout(HANDSHAKE_TIMEOUT_S)
        head = b""
        try:
            while b"\r\n\r\n" not in head:
                chunk = client.recv(4096)
                if not chunk or len(head) + len(chunk) > MAX_HEAD:
                    return
                head += chunk
        except OSError:
            return
        why = self.refusal(request_headers(head.split(b"\r\n\r\n", 1)[0]))
        if why is not None:
            self._refuse(client, why)
            return
        try:
            up = socket.create_connection(self.upstream, timeout=HANDSHAKE_TIMEOUT_S)
        except OSError:
            return  # the server behind is stopping
        with self._lock:
            self._open.update((client, up))
        try:
            client.settimeout(None)
            up.settimeout(None)
            up.sendall(head)
            back = threading.Thread(target=self._pipe, args=(up, client), name="origin-gate-relay", daemon=True)
            back.start()
            self._pipe(client, up)
            back.join()
        except OSError:
            pass
        finally:
            with self._lock:
                self._open.difference_update((client, up))
            up.close()

    def _refuse(self, client: socket.socket, why: str) -> None:
        with self._lock:
            self.refused += 1
            self.last_refused = why
        if self.on_refused is not None:  # counted before the client hears of it
            self.on_refused(why)
        body = (why + "\n").encode()
        try:
            client.sendall(b"HTTP/1.1 403 Forbidden\r\nContent-Type: text/plain; charset=utf-8\r\n"
                           + f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode() + body)
        except OSError:
            pass

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        """Copy src to dst until either ends; then end both (a WebSocket has no half-close)."""
        try:
            while chunk := src.recv(CHUNK):
                dst.sendall(chunk)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self) -> None:
        """Stop accepting and end every relay; idempotent."""
        self._server.shutdown()
        self._server.server_close()
        with self._lock:
            socks = list(self._open)
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self._thread.join(timeout=5)


__all__ = ["OriginGate", "hidden_loopback", "request_headers"]
