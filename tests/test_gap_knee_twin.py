"""Knee deformability in the gap diagnosis: per-frame settled knee, its twin, the coupled SO."""

from __future__ import annotations

import numpy as np
import pytest

from readysim_mj.errors import ModelError
from readysim_mj.gap import diagnose, get_effect, make_twin, parse_effect_spec
from readysim_mj.gap.deform import can_settle, settle_frames
from readysim_mj.gap.pipeline import (
    _secondary_fn,
    _secondary_slope,
    knee_table,
    make_inputs,
    run_pipeline,
)
from readysim_mj.gap.twins import score_twin, synthetic_trial


@pytest.fixture(scope="module")
def pkg():
    from readysim_mj.mjcf.default_model import load_default

    return load_default()


@pytest.fixture(scope="module")
def small(pkg):
    t, q, loads, _, _ = synthetic_trial(pkg, frames_per_cycle=8)
    inp = make_inputs(pkg, t, None, loads)
    return inp, q, run_pipeline(inp, q_known=q)


def test_prescribed_knee_slope_is_the_spline_derivative(small):
    inp, q, base = small
    cmap = inp.cmap
    ki = cmap.index("knee_flex_r")
    fill = _secondary_fn(knee_table(inp), cmap)
    flex = np.array([0.2, 0.7, 1.1])
    h = 1e-5
    qa, qb = np.tile(cmap.defaults, (3, 1)), np.tile(cmap.defaults, (3, 1))
    fill(qa, flex + h)
    fill(qb, flex - h)
    fd = (qa - qb) / (2 * h)
    fd[:, ki] = 0.0
    slope = _secondary_slope(knee_table(inp), cmap, flex)
    assert np.allclose(slope, fd, atol=1e-6)
    assert np.abs(slope[:, cmap.index("pf_flex_r")]).max() > 0.1  # the patella follows flexion


def test_quadriceps_extend_the_knee_through_the_prescribed_patella(small):
    """The vasti insert on the patella: only the coupled moment arm makes them knee extensors,
    so a stance frame that needs knee extension recruits them."""
    inp, _, base = small
    names = inp.hill.names
    vasti = [names.index(n) for n in names if n.startswith(("vasmed", "vaslat", "vasint"))]
    assert base.activation[:, vasti].max() > 0.02


def test_settle_frames_offsets_and_share(small):
    inp, q, base = small
    cmap = inp.cmap
    fill = _secondary_fn(base.table, cmap)
    qp = base.q.copy()
    fill(qp, qp[:, cmap.index("knee_flex_r")])
    ks = settle_frames(inp, qp, base.muscle_force, step=3)
    n = q.shape[0]
    assert ks.offsets.shape == qp.shape and np.all(np.isfinite(ks.offsets))
    prim = [i for i, c in enumerate(cmap.coordinates) if c not in ks.secondary]
    assert not np.any(ks.offsets[:, prim])
    assert list(ks.frames) == sorted({*range(0, n, 3), n - 1})
    assert ks.contact_model == "mujoco"  # built-in model: primitive contact geoms, no meshes
    assert np.abs(ks.offsets[:, cmap.index("knee_rot_r")]).max() > np.deg2rad(1.0)
    assert settle_frames(inp, qp, base.muscle_force, step=3) is ks  # cached
    with pytest.raises(ModelError):
        settle_frames(inp, qp, base.muscle_force[:, :3])
    # share scales the settled offset linearly on the truth side (poses known)
    applied = get_effect("knee_deformability").apply(inp, np.array([0.5]))
    assert applied.extra["knee_deformable_share"] == 0.5 and not inp.extra
    half = run_pipeline(applied.replace(extra={**applied.extra, "knee_settle_step": 3}), q_known=q)
    full = run_pipeline(inp.replace(extra={"knee_deformable_share": 1.0, "knee_settle_step": 3}),
                        q_known=q)
    sec = [cmap.index(s) for s in ks.secondary]
    assert np.allclose(half.q[:, sec] - qp[:, sec], 0.5 * (full.q[:, sec] - qp[:, sec]), atol=1e-9)
    assert np.allclose(full.q[:, sec] - qp[:, sec], ks.offsets[:, sec], atol=1e-9)
    assert full.knee_settle is not None and half.knee_settle.frames.size == ks.frames.size
    assert can_settle(inp)


def test_knee_twin_records_how_its_truth_was_made(pkg, tmp_path):
    from readysim_mj.gap import load_twin, save_twin

    twin = make_twin(pkg, parse_effect_spec(["knee_deformability=0.4"]), seed=1, frames_per_cycle=4)
    ks = twin.meta["knee_settle"]
    back = load_twin(save_twin(twin, tmp_path / "twin", specs=["knee_deformability=0.4"]))
    # the truth's knee balances the elastic foundation, the baseline MuJoCo's soft contact
    assert back.meta["knee_settle"]["contact_model"] == "ef"
    assert ks["contact_model"] == "ef" and ks["frames_settled"] == 8
    assert "elastic foundation" in twin.meta["contact_truth"]["law"]
    assert "contact_law" not in twin.inputs.extra
    assert "spline" in ks["baseline"] and "solve_secondary" in ks["solver"]
    assert np.allclose(twin.truth["knee_deformability"], [0.4])
    # the baseline inputs the diagnosis gets carry no deformable knee: the truth does not leak
    assert "knee_deformable_share" not in twin.inputs.extra
    assert not make_twin(pkg, {}, seed=1, frames_per_cycle=6).meta


def test_diagnosis_ranks_knee_deformability_first(pkg):
    # the model's own contact in the truth: the effect alone, on a short twin
    twin = make_twin(pkg, parse_effect_spec(["knee_deformability=0.5"]), seed=11,
                     frames_per_cycle=16, truth_contact="model")
    assert "contact_truth" not in twin.meta
    diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test,
                    ["knee_deformability", "soft_tissue_artefact", "cop_offset"])
    assert diag.ranking[0].effects == ("knee_deformability",)
    assert diag.selected is not None and diag.selected.effects[0] == "knee_deformability"
    row = score_twin(twin, diag)
    assert row["top1"] and row["localized"]
    assert row["shrink"] > 0.6
    assert row["param_rel_err"] < 0.25


def test_cartilage_twin_truth_is_the_elastic_foundation(pkg, tmp_path):
    from readysim_mj.gap import load_twin, save_twin

    twin = make_twin(pkg, parse_effect_spec(["cartilage_stiffness=-0.6"]), seed=2, frames_per_cycle=4)
    ct = twin.meta["contact_truth"]
    assert "elastic foundation" in ct["law"] and ct["ef_modulus_scale"] == pytest.approx(0.4)
    assert "MuJoCo" in ct["baseline"]
    # the diagnosis's baseline balances MuJoCo's contact and carries no scaled layer
    assert "contact_law" not in twin.inputs.extra
    assert "ef_modulus_scale" not in twin.inputs.meta["contact"]
    back = load_twin(save_twin(twin, tmp_path / "twin", specs=["cartilage_stiffness=-0.6"]))
    assert back.meta["contact_truth"]["ef_modulus_scale"] == pytest.approx(0.4)
    with pytest.raises(ModelError, match="truth_contact"):
        make_twin(pkg, {}, frames_per_cycle=4, truth_contact="mujoco-ish")
    # effects that are not contact keep MuJoCo's contact in the truth
    assert "contact_truth" not in make_twin(pkg, parse_effect_spec(["cop_offset=0.01"]), seed=2,
                                            frames_per_cycle=4).meta


@pytest.mark.slow
def test_cartilage_twin_against_the_knee_candidates(pkg):
    twin = make_twin(pkg, parse_effect_spec(["cartilage_stiffness=-0.6"]), seed=17)
    diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test,
                    ["knee_deformability", "ligament_stiffness", "cartilage_stiffness",
                     "soft_tissue_artefact", "marker_misplacement"])
    row = score_twin(twin, diag)
    # the elastic-foundation truth is not the baseline's soft contact: part of the gap is the
    # law's shape (F ~ d^2 vs F ~ d), which no candidate removes (shrink 0.39 measured)
    assert row["top1"] and row["localized"] and row["shrink"] > 0.25
    assert row["param_rel_err"] < 0.35


@pytest.mark.slow
def test_knee_twin_against_the_knee_candidates(pkg):
    # elastic-foundation truth: the shipped suite's length (a 20-frame cycle gave shrink 0.56)
    twin = make_twin(pkg, parse_effect_spec(["knee_deformability=0.5"]), seed=11)
    diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test,
                    ["knee_deformability", "ligament_stiffness", "cartilage_stiffness",
                     "soft_tissue_artefact", "marker_misplacement"])
    assert diag.ranking[0].effects == ("knee_deformability",)
    row = score_twin(twin, diag)
    assert row["top1"] and row["shrink"] > 0.6 and row["param_rel_err"] < 0.25


@pytest.mark.slow
def test_knee_twin_with_every_candidate(pkg):
    twin = make_twin(pkg, parse_effect_spec(["knee_deformability=0.3"]), seed=5)
    diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test)
    row = score_twin(twin, diag)
    assert row["top1"] and row["localized"] and row["shrink"] > 0.6


def test_shipped_twin_suite_withholds_every_effect_family():
    from readysim_mj.checks.gap_checks import TWIN_SUITE
    from readysim_mj.gap.effects import EFFECTS, families

    withheld = [parse_effect_spec(list(specs)) for _, specs in TWIN_SUITE]
    fams = {EFFECTS[e].family for w in withheld for e in w}
    assert fams == set(families())
    assert sum(1 for w in withheld if not w) >= 1 and sum(1 for w in withheld if len(w) >= 2) >= 2
    assert len(TWIN_SUITE) >= 10
