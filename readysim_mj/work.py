"""A deterministic work clock: the number of model evaluations this process has made.

One evaluation is one generalized-force evaluation of the knee model (the knee solver's
residual, the deformable SO's static forces with their muscle-length Jacobian) or one set of
muscle matrices of the SO (moment arms and Hill tensions at a pose). A budget counted in these
units stops a solve at the same iterate whatever else the machine runs, so a run's results do
not depend on the executor, the number of workers or the load (a CPU-time budget does: where
a limit in seconds falls decides which iterate a cut stage hands on). The counter is per
process and only grows; a solve reads it at its start and compares the difference with its
budget.
"""

from __future__ import annotations

__all__ = ["tick", "now"]

_count = 0


def tick(n: int = 1) -> None:
    """Count ``n`` model evaluations."""
    global _count
    _count += n


def now() -> int:
    """The evaluations counted in this process so far."""
    return _count
