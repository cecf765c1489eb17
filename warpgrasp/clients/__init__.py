"""The Python SDK: ``Client`` and ``AsyncClient`` for a warpgrasp server."""

from .sdk import AsyncClient, Client, WarpgraspError

__all__ = ["AsyncClient", "Client", "WarpgraspError"]
