"""A served hub (issue 14): ``modhub serve`` and the HTTP client for it.

``modhub serve`` is an ASGI app over :class:`modhub.Hub`: the JSON API under ``/api/v1`` and
server-rendered web pages at ``/``. The HTTP client lets every hub command work against a server
exactly as against a local home.

Layer: above :mod:`modhub.hub` (the server serves a Hub; the client is a store a Hub runs on),
below :mod:`modhub.cli`. The wire format (``wire``) is shared by both ends.
"""

API_PREFIX = "/api/v1"

__all__ = ["API_PREFIX"]
