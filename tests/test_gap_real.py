"""Real withheld-effect cases of the gap diagnosis: table-level case (c) on synthetic trials,
and the shared-data cases (a), (b) (slow)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from readysim_mj.errors import DataMissingError
from readysim_mj.gap.real import case_etibia, run_case


@dataclass(frozen=True)
class _FakeTrial:
    name: str
    pct: np.ndarray
    predicted: dict
    measured: dict
    grf: np.ndarray
    grf_vertical: np.ndarray
    converged_fraction: float = 1.0


def _fake_etibia(scale: float, seed: int = 0):
    rng = np.random.default_rng(seed)

    def etibia_trials(data_dir, trials=("og3", "og4", "og5", "og6"), mode="rigid"):
        out = []
        for k, n in enumerate(trials):
            s = np.linspace(0, 1, 101)
            amp = 1.0 + 0.05 * k
            meas = amp * (1500 * np.sin(np.pi * np.clip(s / 0.6, 0, 1)) ** 2 + 300)
            grf = amp * 700 * np.sin(np.pi * np.clip(s / 0.6, 0, 1))
            pred = meas / (1.0 + scale)
            noise = rng.normal(size=(3, 101)) * 30.0
            out.append(_FakeTrial(n, s * 100, {"total": pred, "medial": 0.6 * pred, "lateral": 0.4 * pred},
                                  {"total": meas + noise[0], "medial": 0.6 * meas + noise[1],
                                   "lateral": 0.4 * meas + noise[2]},
                                  np.column_stack([grf * 0, grf, grf * 0]), grf))
        return out

    return etibia_trials


def test_etibia_case_finds_a_force_scale_on_synthetic_trials():
    case = case_etibia("unused", etibia_trials=_fake_etibia(0.4))
    assert case.counts["frames_train"] == 202 and case.counts["frames_test"] == 202
    summary, diag = run_case(case)
    assert summary["ranking"][0]["effects"] == "muscle_force_scale"
    scale = diag.ranking[0].params[0]
    assert scale == pytest.approx(0.4, abs=0.05)
    assert summary["best_heldout_shrink"] > 0.8
    assert summary["top_places"] and summary["top_places"][0]["channel"].startswith("contact:")


def test_etibia_case_without_the_so_module_says_what_is_missing(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "readysim_mj.so.etibia", None)
    with pytest.raises(DataMissingError):
        case_etibia("unused")


@pytest.mark.slow
def test_fluoroscopy_case_on_dm(shared_data):
    from readysim_mj.checks.gap_checks import _real_package
    from readysim_mj.checks.registry import CheckContext
    from readysim_mj.gap.real import FLUORO_MODES, case_fluoro

    pkg = _real_package(CheckContext(shared_data), "dm_package", "DM", "/tmp/readysim_ik_fluoro")
    case = case_fluoro(pkg, shared_data, ("og3", "og5"), ("og3",), modes=FLUORO_MODES[:1])
    summary, _ = run_case(case)
    assert summary["frames_train"] == 101 and summary["frames_test"] == 101
    names = [r["effects"] for r in summary["ranking"]]
    assert set(names) == {"knee_spline_walker1988", "frame_registration", "soft_tissue_artefact"}
    assert summary["best_heldout_shrink"] > 0.3
