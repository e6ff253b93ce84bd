"""A deterministic work clock: the number of model evaluations this thread has made.

One evaluation is one generalized-force evaluation of the knee model (the knee solver's
residual, the deformable SO's static forces with their muscle-length Jacobian) or one set of
muscle matrices of the SO (moment arms and Hill tensions at a pose). A budget counted in these
units stops a solve at the same iterate whatever else the machine runs, so a run's results do
not depend on the executor, the number of workers or the load (a CPU-time budget does: where
a limit in seconds falls decides which iterate a cut stage hands on). The count is kept per
thread (a Dask worker may run several frames in threads of one process) and only grows; a
solve reads it at its start and compares the difference with its budget.
"""

from __future__ import annotations

import threading

__all__ = ["tick", "now"]

_local = threading.local()


def tick(n: int = 1) -> None:
    """Count ``n`` model evaluations in this thread."""
    _local.count = getattr(_local, "count", 0) + n


def now() -> int:
    """The evaluations counted in this thread so far."""
    return int(getattr(_local, "count", 0))
