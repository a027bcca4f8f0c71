"""Which HTTP requests come from the dashboard's own page.

A browser lets any web page the operator has open send a "simple" cross-site POST
(text/plain, a form) to 127.0.0.1 without asking the server first, and a DNS-rebinding
page can even make such requests same-origin under its own host name. So the command
endpoints (`/api/cmd/*`, `/api/login`, `/api/logout`) take a request only when all of
these hold, checked in this order, each refusal a one-line reason:

- `host`: the Host header names this server as it is bound (a rebinding page's Host is
  its own domain name); every request, the page and the telemetry too, is checked;
- `origin`: the Origin header (or, when the browser sends none, the Referer) is the
  page's own origin, http://<that Host>;
- `content_type`: the body is `application/json`, which a cross-site page can only send
  after a CORS preflight that this server never grants;
- `csrf`: the header X-Testbed-CSRF carries a token this server issued with the page
  (an HMAC of a per-page nonce under a key made at start, so no page list is kept and a
  restarted server's old pages must reload).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import secrets
import socket
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from urllib.parse import urlsplit

from testbed.telemetry.listen_guard import is_loopback

CSRF_HEADER = "X-Testbed-CSRF"
WILDCARDS = ("", "0.0.0.0", "::")


@dataclass(frozen=True)
class Refusal:
    """Why a request is refused: `kind` (host, origin, content_type, csrf, preflight) and one line."""

    kind: str
    reason: str


class CsrfTokens:
    """Per-page tokens: `issue()` for each page served, `valid(token)` for each command."""

    def __init__(self, key: bytes | None = None):
        self._key = key or secrets.token_bytes(32)

    def _mac(self, nonce: str) -> str:
        return hmac.new(self._key, nonce.encode(), hashlib.sha256).hexdigest()[:32]

    def issue(self) -> str:
        nonce = secrets.token_urlsafe(12)
        return f"{nonce}.{self._mac(nonce)}"

    def valid(self, token: str | None) -> bool:
        if not token or token.count(".") != 1:
            return False
        nonce, mac = token.split(".")
        return hmac.compare_digest(mac, self._mac(nonce))


def split_host(value: str, default_port: int = 80) -> tuple[str, int] | None:
    """("host", port) of a Host header or a URL's netloc ("[::1]:8080" -> ("::1", 8080),
    "example.org" -> ("example.org", 80)); None if malformed."""
    v = value.strip().lower()
    if not v or any(c in v for c in "/@\\ \t"):
        return None
    if v.startswith("["):
        end = v.find("]")
        if end < 0:
            return None
        host, rest = v[1:end], v[end + 1:]
    elif v.count(":") > 1:
        return None  # an IPv6 literal must be in brackets
    else:
        host, colon, port = v.partition(":")
        rest = colon + port
    if not host:
        return None
    if not rest:
        return host, default_port
    if rest.startswith(":") and rest[1:].isdigit():
        return host, int(rest[1:])
    return None


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


class SameOrigin:
    """The checks of the module docstring for a server bound to `host`:`port`."""

    def __init__(self, host: str, port: int, tokens: CsrfTokens | None = None,
                 local_names: Iterable[str] | None = None):
        self.host, self.port = host.strip("[]").lower(), port
        self.tokens = tokens or CsrfTokens()
        names = {self.host}
        if is_loopback(self.host) or self.host in WILDCARDS:
            names.add("localhost")
        if not is_loopback(self.host):  # reached by the computer's own names on the network
            names.update(n.lower() for n in (local_names if local_names is not None
                                             else (socket.gethostname(), socket.getfqdn())) if n)
        self.names = frozenset(names)

    def host_ok(self, host_header: str | None) -> Refusal | None:
        """A Host header naming this server: its bound address, "localhost" on loopback, and,
        bound to the wildcard, any IP literal (an address typed in; rebinding needs a name)."""
        hp = split_host(host_header or "")
        if hp is not None:
            name, port = hp
            if port == self.port and (name in self.names or (self.host in WILDCARDS and _is_ip(name))):
                return None
        return Refusal("host", f"Host {host_header!r} is not this dashboard's address "
                               f"({self.host}:{self.port}): refused (a DNS-rebinding page?)")

    def command_ok(self, headers: Mapping[str, str]) -> Refusal | None:
        """None if a POST to a command endpoint comes from this dashboard's page."""
        host = headers.get("Host")
        refused = self.host_ok(host)
        if refused is not None:
            return refused
        own = f"http://{(host or '').strip().lower()}"
        origin = headers.get("Origin")
        if origin is not None:
            if not _same(origin, own):
                return Refusal("origin", f"Origin {origin!r} is not this dashboard's page ({own}): "
                                         "cross-site requests are refused")
        else:
            referer = headers.get("Referer")
            if referer is None:
                return Refusal("origin", "no Origin or Referer header: only the dashboard's own page "
                                         "may send commands")
            if not _same(referer, own):
                return Refusal("origin", f"Referer {referer!r} is not this dashboard's page ({own}): "
                                         "cross-site requests are refused")
        ctype = (headers.get("Content-Type") or "").split(";", 1)[0].strip().lower()
        if ctype != "application/json":
            return Refusal("content_type", f"Content-Type {ctype or 'none'!r} refused: commands are "
                                           "application/json from the dashboard's page")
        token = headers.get(CSRF_HEADER)
        if not token:
            return Refusal("csrf", f"no {CSRF_HEADER} token: reload the dashboard's page")
        if not self.tokens.valid(token):
            return Refusal("csrf", f"{CSRF_HEADER} token is not one this dashboard issued "
                                   "(restarted since?): reload the page")
        return None


def _same(url: str, own: str) -> bool:
    """Whether `url` (an Origin or a Referer) is on the origin `own` (http://host:port)."""
    try:
        u, o = urlsplit(url.strip()), urlsplit(own)
    except ValueError:
        return False
    if u.scheme.lower() != "http" or not u.netloc:
        return False
    mine = split_host(u.netloc)
    return mine is not None and mine == split_host(o.netloc)


__all__ = ["CSRF_HEADER", "CsrfTokens", "Refusal", "SameOrigin", "split_host"]
