"""What a guidance artifact declares about its critic, without torch: capabilities and Q statistics.

The capability strings are the one declaration both sides use: strategies list the ones they need
(``strategy.requires``, :mod:`modhub.guidance.inference`), :class:`modhub.guidance.critic.Critic`
reports the ones it offers, and the composer (:mod:`modhub.compose.checks`) compares a stored
guidance's manifest with them. They live here, apart from :mod:`modhub.guidance.critic`, because
the composer's checks and the registry commands that show stored reports must not import torch:

- ``"q"``: ``q(s, a)`` returns the ensemble's values, ``(n_heads, *batch)``.
- ``"q_grad"``: those values are differentiable in the action (true for any network critic;
  false for, e.g., a tabular or tree critic wrapped in the protocol).
- ``"v"``: ``v(s)`` returns a state value, ``(*batch,)`` (IQL critics have one).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import Field

from modhub.config import FrozenConfig

Q: str = "q"
Q_GRAD: str = "q_grad"
V: str = "v"
#: Every capability a critic can offer.
CAPABILITIES: frozenset[str] = frozenset({Q, Q_GRAD, V})

#: Quantile levels of a critic's Q summary (the composer compares scales with the 1% and 99% ones).
Q_LEVELS: tuple[float, ...] = (0.01, 0.05, 0.5, 0.95, 0.99)


def q_statistics(q: npt.ArrayLike) -> dict[str, Any]:
    """Mean, std and quantiles of Q values: what a guidance artifact records as ``details.q_stats``.

    ``q`` is anything NumPy reads as an array (a NumPy array, a CPU tensor without grad); training
    and the composer both pass :func:`modhub.guidance.critic.q_on_sketch`'s NumPy output.
    """
    arr = np.asarray(q, dtype=np.float64).reshape(-1)
    return {"mean": float(arr.mean()), "std": float(arr.std()),
            "quantiles": {f"{lv:g}": float(v) for lv, v in zip(Q_LEVELS, np.quantile(arr, Q_LEVELS), strict=True)}}


class QStats(FrozenConfig):
    """Summary of a critic's Q-values (min over the twin heads) on a set of (s, a) pairs.

    The typed form of :func:`q_statistics`: a guidance artifact's ``details.q_stats`` and the
    composer's Q-scale check (:mod:`modhub.compose.checks`) read the same model.
    """

    mean: float
    std: float
    quantiles: dict[str, float] = Field(default_factory=dict)

    @classmethod
    def of(cls, q: npt.ArrayLike) -> QStats:
        return cls.model_validate(q_statistics(q))
