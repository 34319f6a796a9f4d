"""modhub: modular diffusion policies for offline RL.

Guidance modules (critics) and diffusion policies are trained as separate, versioned
artifacts, stored in a hub, and composed after an alignment check. The Python API is
:class:`modhub.Hub`; the CLI (``modhub ...``) only calls it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from modhub.hub import Hub

__all__ = ["Hub", "__version__"]


def __getattr__(name: str) -> Any:
    # Lazy: importing modhub must not import torch, SQLAlchemy or the CLI.
    if name == "Hub":
        from modhub.hub import Hub

        return Hub
    raise AttributeError(f"module 'modhub' has no attribute {name!r}")
