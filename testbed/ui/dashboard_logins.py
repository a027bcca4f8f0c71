"""The dashboard's logins under the lab config: one zenoh session per logged-in browser,
opened with that user's credentials, so the node's ACL decides what each may command; the
role the page shows (operator: controls; viewer: none) is read from the same ACL file, for
display only (testbed.ui.acl_roles)."""

from __future__ import annotations

import secrets
import threading
from dataclasses import dataclass

import zenoh

from testbed.config import ZenohConfig
from testbed.telemetry.session import open_session
from testbed.ui.acl_roles import command_role

MAX_LOGINS = 16
NO_LOGIN = {"lab": False, "user": None, "role": "operator", "can_command": True}  # not a lab config


@dataclass
class Login:
    user: str
    role: str
    session: zenoh.Session


class Logins:
    """Logged-in browsers by token; past MAX_LOGINS the oldest is logged out."""

    def __init__(self, zc: ZenohConfig, robot: str, acl_text: str):
        self._zc, self.robot, self._acl_text = zc, robot, acl_text
        self._lock = threading.Lock()
        self._logins: dict[str, Login] = {}

    def open(self, user: str, password: str) -> str:
        """A zenoh session with these credentials; its token. PermissionError says why it
        failed (no node, or the credentials were refused)."""
        zc = self._zc.model_copy(update={"user": user, "password": password})
        try:
            s = open_session(zc, log=lambda line: None)
        except (zenoh.ZError, ValueError):
            raise PermissionError(f"cannot connect to {', '.join(zc.connect)} as {user!r}: no node "
                                  "listening there, or the user/password was refused") from None
        token = secrets.token_urlsafe(18)
        with self._lock:
            while len(self._logins) >= MAX_LOGINS:
                old = self._logins.pop(next(iter(self._logins)))
                old.session.close()
            self._logins[token] = Login(user, command_role(self._acl_text, user, self.robot), s)
        return token

    def get(self, token: str | None) -> Login | None:
        return self._logins.get(token or "")

    def session_doc(self, token: str | None) -> dict:
        """What /api/session tells a browser of its login (lab config)."""
        lg = self.get(token)
        return {"lab": True, "user": lg.user if lg else None, "role": lg.role if lg else None,
                "can_command": bool(lg and lg.role == "operator")}

    def logout(self, token: str | None) -> None:
        with self._lock:
            lg = self._logins.pop(token or "", None)
        if lg is not None:
            lg.session.close()

    def close(self) -> None:
        """Log everyone out (the dashboard stops)."""
        with self._lock:
            logins, self._logins = list(self._logins.values()), {}
        for lg in logins:
            lg.session.close()
