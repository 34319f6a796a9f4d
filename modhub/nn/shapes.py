"""Input checks shared by every network: a wrong width fails with both numbers in the message.

Why not let ``nn.Linear`` fail: its message ("mat1 and mat2 shapes cannot be multiplied
(256x14 and 17x256)") names neither the input nor the network, and a concatenation of action,
time and state can even succeed with swapped widths that happen to add up. Each network checks
each of its inputs by name, before concatenating.
"""

from __future__ import annotations

from torch import Tensor

from modhub.errors import ShapeMismatch


def check_features(x: Tensor, expected: int, what: str, network: str) -> None:
    """Raise :class:`ShapeMismatch` unless ``x`` is ``(..., expected)`` with at least one batch dim."""
    if x.dim() < 2 or x.shape[-1] != expected:
        raise ShapeMismatch(
            f"{network}: {what} must have shape (batch..., {expected}); got {tuple(x.shape)}"
        )


def check_batch(a: Tensor, b: Tensor, what_a: str, what_b: str, network: str) -> None:
    """Raise :class:`ShapeMismatch` unless ``a`` and ``b`` share their leading (batch) dimensions."""
    if a.shape[:-1] != b.shape[:-1]:
        raise ShapeMismatch(
            f"{network}: {what_a} {tuple(a.shape)} and {what_b} {tuple(b.shape)} must share their batch "
            f"dimensions (all but the last); expand the states to the actions' batch first"
        )


def check_time(t: Tensor, batch_shape: tuple[int, ...], network: str) -> None:
    """The diffusion step must be one value per sample (``batch_shape``) or one scalar for all."""
    if t.dim() != 0 and tuple(t.shape) != batch_shape:
        raise ShapeMismatch(
            f"{network}: diffusion step t must have shape {batch_shape} (one per sample) or be a scalar; "
            f"got {tuple(t.shape)}"
        )
