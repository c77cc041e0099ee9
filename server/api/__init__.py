"""REST + WebSocket API of the RADS console (FastAPI): :func:`create_app`."""

from __future__ import annotations

from server.api.app import create_app

__all__ = ["create_app"]
