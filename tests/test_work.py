"""The work clock the deformable SO's budgets count in."""

from __future__ import annotations

import threading

from readysim_mj import work


def test_the_work_clock_counts_per_thread() -> None:
    """Ticks in another thread (a Dask worker's other frame) do not move this thread's count,
    so a budget read from it depends on this solve's evaluations alone."""
    start = work.now()
    work.tick()
    work.tick(3)
    seen: list[int] = []

    def other() -> None:
        seen.append(work.now())
        work.tick(100)
        seen.append(work.now())

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert seen == [0, 100]
    assert work.now() - start == 4
