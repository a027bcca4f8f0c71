"""One CAN bus shared by processes, on loopback TCP: a hub speaking socketcand's raw mode.

python-can's `virtual` bus lives in one process. To put the master in one process and the
mock devices in another (a master killed with kill -9 while the drives go on), both sides
open python-can's own `socketcand` interface (`[can] interface = "socketcand"`, `options =
{host = "127.0.0.1", port = PORT}`) against this hub, which does what a socketcand daemon
in front of a SocketCAN bus does for its clients: every frame one client sends (`< send ID
DLC B0 B1 ... >`) reaches every other client (`< frame ID SECS.USECS HEX >`), stamped with
the hub's clock. No SocketCAN, no multicast: the hub listens on a loopback address only.

Handshake (socketcand's): `< hi >` on connect; `< open CHANNEL >` → `< ok >`; `< rawmode >`
→ `< ok >`. python-can's client reads each `< ok >` with one recv(), so frames for a client
are held for `settle` s after its rawmode reply and then sent, never glued to the reply.
Sends never block: each client has its own output buffer, written as its socket accepts,
so a slow reader delays only itself (and is dropped past `max_backlog` bytes).

Run it as its own process, as a socketcand daemon is:
`python -m testbed.mocksim.can_hub [--port N]` prints the port it listens on.
"""

from __future__ import annotations

import argparse
import ipaddress
import re
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

_SEND = re.compile(r"<\s*send\s+([0-9A-Fa-f]+)\s+([0-9A-Fa-f]+)((?:\s+[0-9A-Fa-f]{1,2})*)\s*>")


@dataclass
class _Client:
    sock: socket.socket
    buf: str = ""
    state: str = "hello"  # hello -> open -> raw
    ready_at: float = float("inf")
    out: bytearray = field(default_factory=bytearray)


class SocketcandHub:
    """The hub; `port` is where it listens (0 at construction picks a free one)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, channel: str = "vcan0", settle: float = 0.02,
                 clock=time.time, max_backlog: int = 8 << 20):
        if not ipaddress.ip_address(host).is_loopback:
            raise ValueError(f"can hub: {host} is not a loopback address (the hub serves this machine only)")
        self.channel, self.settle, self.clock, self.max_backlog = channel, settle, clock, max_backlog
        self._listen = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listen.bind((host, port))
        self._listen.listen(8)
        self._listen.setblocking(False)
        self.host, self.port = host, self._listen.getsockname()[1]
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listen, selectors.EVENT_READ)
        self._clients: dict[socket.socket, _Client] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="can-hub", daemon=True)
        self.frames = 0

    def __enter__(self) -> SocketcandHub:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> SocketcandHub:
        self._thread.start()
        return self

    def options(self) -> dict[str, str | int | bool]:
        """The `[can] options` of a client of this hub."""
        return {"host": self.host, "port": self.port, "tcp_tune": True}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for c in list(self._clients.values()):
            c.sock.close()
        self._listen.close()
        self._sel.close()

    # -- the loop ------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            for key, events in self._sel.select(timeout=0.005):
                if key.fileobj is self._listen:
                    self._accept()
                    continue
                c = self._clients.get(key.fileobj)  # type: ignore[arg-type]
                if c is not None and events & selectors.EVENT_READ:
                    self._read(c)
                if c is not None and events & selectors.EVENT_WRITE and c.sock in self._clients:
                    self._flush(c)
            now = time.monotonic()
            for c in list(self._clients.values()):
                if c.out and now >= c.ready_at:
                    self._flush(c)

    def _accept(self) -> None:
        try:
            sock, _ = self._listen.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c = _Client(sock, ready_at=0.0)
        self._clients[sock] = c
        self._sel.register(sock, selectors.EVENT_READ)
        self._queue(c, b"< hi >")

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop(c)
            return
        c.buf += data.decode("ascii", "replace")
        while (end := c.buf.find(">")) >= 0:
            start = c.buf.find("<")
            msg, c.buf = c.buf[start:end + 1] if 0 <= start < end else "", c.buf[end + 1:]
            self._command(c, msg)

    def _command(self, c: _Client, msg: str) -> None:
        if c.state == "hello" and msg.split()[1:2] == ["open"]:
            c.state = "open"
            self._queue(c, b"< ok >")
        elif c.state == "open" and msg.replace(" ", "") == "<rawmode>":
            self._queue(c, b"< ok >")
            self._flush(c)
            c.state, c.ready_at = "raw", time.monotonic() + self.settle
        elif c.state == "raw" and (m := _SEND.fullmatch(msg)):
            can_id = m.group(1).upper()
            data = bytes(int(b, 16) for b in m.group(3).split())[: int(m.group(2), 16)]
            self._forward(c, can_id, data)

    def _forward(self, src: _Client, can_id: str, data: bytes) -> None:
        t = self.clock()
        out = f"< frame {can_id} {int(t)}.{int((t % 1) * 1e6):06d} {data.hex().upper()} >".encode()
        self.frames += 1
        for c in list(self._clients.values()):
            if c is not src and c.state == "raw":
                self._queue(c, out)

    def _queue(self, c: _Client, data: bytes) -> None:
        c.out += data
        if len(c.out) > self.max_backlog:
            self._drop(c)  # it does not read: one slow client must not hold up the bus
        elif time.monotonic() >= c.ready_at:
            self._flush(c)

    def _flush(self, c: _Client) -> None:
        try:
            n = c.sock.send(c.out)
        except BlockingIOError:
            n = 0
        except OSError:
            self._drop(c)
            return
        del c.out[:n]
        if c.sock in self._clients:
            self._sel.modify(c.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if c.out else 0))

    def _drop(self, c: _Client) -> None:
        if self._clients.pop(c.sock, None) is not None:
            self._sel.unregister(c.sock)
            c.sock.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="A loopback CAN hub speaking socketcand's raw mode.")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--channel", default="vcan0")
    a = ap.parse_args(argv)
    hub = SocketcandHub(a.host, a.port, a.channel).start()
    print(hub.port, flush=True)
    try:
        hub._thread.join()
    except KeyboardInterrupt:
        pass
    finally:
        hub.close()


if __name__ == "__main__":
    main()
