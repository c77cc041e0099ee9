"""Access rules of the API: bearer token for changes, open reads on loopback.

* Every state-changing request needs ``Authorization: Bearer <token>``. The comparison
  uses :func:`hmac.compare_digest` on bytes; the token is never logged or returned.
* Reads (``GET`` and the stream) are open to clients on the loopback interface and
  need the token from anywhere else. Browsers cannot set headers on a WebSocket, so
  the stream also accepts ``?token=...`` (uvicorn's access log is off in ``rads serve``).
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets

from fastapi import HTTPException, Request, WebSocket, status

__all__ = ["TokenAuth", "generate_token", "is_loopback"]


def generate_token() -> str:
    """A fresh random access token (URL-safe, 32 bytes of entropy)."""
    return secrets.token_urlsafe(32)


def is_loopback(host: str | None) -> bool:
    """Whether a peer address is on the loopback interface (127.0.0.0/8 or ::1)."""
    if not host:
        return False
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return host == "localhost"


class TokenAuth:
    """FastAPI dependencies enforcing the access rules.

    Parameters
    ----------
    token : str
        The shared secret (at least 8 characters).
    open_reads_on_loopback : bool
        Allow reads without the token from loopback peers.
    """

    def __init__(self, token: str, *, open_reads_on_loopback: bool = True) -> None:
        if not isinstance(token, str) or len(token) < 8:
            raise ValueError("token: expected a string of at least 8 characters")
        self._token = token.encode("utf-8")
        self._open_reads = bool(open_reads_on_loopback)

    def check(self, presented: str | None) -> bool:
        """Constant-time comparison of a presented token with the secret."""
        if presented is None:
            return False
        return hmac.compare_digest(presented.encode("utf-8"), self._token)

    @staticmethod
    def _bearer(header: str | None) -> str | None:
        if not header:
            return None
        scheme, _, value = header.partition(" ")
        if scheme.lower() != "bearer" or not value.strip():
            return None
        return value.strip()

    def _deny(self, detail: str) -> HTTPException:
        return HTTPException(
            status.HTTP_401_UNAUTHORIZED, detail=detail, headers={"WWW-Authenticate": "Bearer"}
        )

    def require_write(self, request: Request) -> None:
        """Dependency of every state-changing route: a valid bearer token or 401."""
        presented = self._bearer(request.headers.get("authorization"))
        if presented is None:
            raise self._deny("missing bearer token (Authorization: Bearer <token>)")
        if not self.check(presented):
            raise self._deny("invalid token")

    def require_read(self, request: Request) -> None:
        """Dependency of read routes: open on loopback, otherwise a valid token or 401."""
        host = request.client.host if request.client else None
        if self._open_reads and is_loopback(host):
            return
        presented = self._bearer(request.headers.get("authorization"))
        if presented is None or not self.check(presented):
            raise self._deny("reads from non-loopback clients need the bearer token")

    def websocket_allowed(self, ws: WebSocket) -> bool:
        """Whether a stream client may connect (loopback, header or ``?token=``)."""
        host = ws.client.host if ws.client else None
        if self._open_reads and is_loopback(host):
            return True
        presented = self._bearer(ws.headers.get("authorization")) or ws.query_params.get("token")
        return self.check(presented)
