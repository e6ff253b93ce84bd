"""Sim-to-real gap: gap map statistics, effect library, twins, attribution, report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from readysim_mj.errors import ModelError, ReadySimError
from readysim_mj.gap import (
    EFFECTS,
    ChannelSet,
    Measurement,
    diagnose,
    excess_by_channel,
    gap_map,
    get_effect,
    make_twin,
    overall_gap,
    pair,
    parse_effect_spec,
    rank_cells,
    write_report,
)
from readysim_mj.gap.channels import bin_windows, cycle_windows
from readysim_mj.gap.effects import params_from_spec
from readysim_mj.gap.pipeline import make_inputs


def _cs(group, cols, values, noise):
    return ChannelSet(group, tuple(cols), ("m",) * len(cols), np.asarray(values, float),
                      np.asarray(noise, float))


def test_gap_map_statistics_and_ranking():
    t = np.linspace(0, 1, 101)
    meas = np.column_stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)])
    pred = meas + np.array([0.3, 0.01])  # column a biased by 3 sigma, b within noise
    m = Measurement(t, {"kin": _cs("kin", "ab", meas, [0.1, 0.1])}, {})
    run = {"kin": _cs("kin", "ab", pred, [np.nan, np.nan])}
    paired = pair(m, run)
    cells = gap_map(t, paired, {"all": np.ones(101, bool), **cycle_windows(t * 100)})
    a = next(c for c in cells if c.channel == "kin:a" and c.window == "all")
    assert a.rmse == pytest.approx(0.3)
    assert a.bias == pytest.approx(0.3)
    assert a.nrmse_noise == pytest.approx(3.0)
    assert a.excess == pytest.approx(8.0)
    assert a.nrmse_excursion == pytest.approx(0.3 / 2.0, rel=1e-3)
    assert a.corr == pytest.approx(1.0)
    assert rank_cells(cells)[0].channel == "kin:a"
    ex = excess_by_channel(paired, np.ones(101, bool))
    assert ex["kin:b"] == 0.0
    assert overall_gap(ex) == pytest.approx(4.0)
    assert sum(bin_windows(t, [0, 0.5, 1.01], scale=100, unit="%").values()).sum() == 101


def test_effect_library_is_complete_and_bounded():
    families = {e.family for e in EFFECTS.values()}
    for need in ("soft_tissue_artefact", "marker_misplacement", "segment_mass_inertia", "cop_offset",
                 "muscle_strength", "coactivation_floor", "tendon_compliance", "multi_fibre_vasti",
                 "ligament_stiffness", "cartilage_stiffness", "knee_deformability"):
        assert need in families
    for e in EFFECTS.values():
        assert np.all(e.lo <= e.off) and np.all(e.off <= e.hi), e.name
        assert e.channels and e.description
        p = e.magnitude(0.01)
        assert p.shape == e.off.shape
    with pytest.raises(ModelError):
        get_effect("no_such_effect")
    with pytest.raises(ModelError):
        params_from_spec(get_effect("cop_offset"), 1.0)  # 1 m is outside the bounds
    with pytest.raises(ModelError):
        parse_effect_spec(["cop_offset=abc"])
    with pytest.raises(ModelError):
        parse_effect_spec(["cop_offset.nope=0.01"])
    spec = parse_effect_spec(["cop_offset=0.02", "muscle_strength.hip=-0.2"])
    assert np.allclose(spec["cop_offset"], [0.02, 0.01])
    assert np.allclose(spec["muscle_strength"], [0, 0, 0, 0, -0.2])


@pytest.fixture(scope="module")
def pkg():
    from readysim_mj.mjcf.default_model import load_default

    return load_default()


def test_effects_edit_copies_not_the_baseline(pkg):
    from readysim_mj.gap.twins import synthetic_trial

    t, q, loads, _, _ = synthetic_trial(pkg, frames_per_cycle=8)
    inp = make_inputs(pkg, t, None, loads)
    mass0 = pkg.model.body_mass.copy()
    out = get_effect("segment_mass_inertia").apply(inp, np.array([0.2, 0.0, 0.0]))
    assert np.array_equal(pkg.model.body_mass, mass0)
    assert out.model.body_mass.sum() > mass0.sum()
    s = get_effect("muscle_strength").apply(inp, np.array([0.5, 0, 0, 0, 0]))
    i = inp.hill.names.index("vasint_r")
    assert s.hill.max_isometric_force[i] == pytest.approx(1.5 * inp.hill.max_isometric_force[i])
    sta = get_effect("soft_tissue_artefact").apply(inp, np.array([0.01, 0, 0, 0]))
    k = inp.marker_names.index("RTHI")
    assert sta.marker_sta[k, 0] == pytest.approx(0.01)
    assert not np.any(sta.marker_sta[inp.marker_names.index("RASI")])
    with pytest.raises(ModelError):
        get_effect("cop_offset").apply(inp, np.array([0.01]))


def test_twin_noise_is_seeded(pkg):
    a = make_twin(pkg, {}, seed=4, frames_per_cycle=6)
    b = make_twin(pkg, {}, seed=4, frames_per_cycle=6)
    c = make_twin(pkg, {}, seed=5, frames_per_cycle=6)
    va, vb, vc = (x.measurement.channels["marker"].values for x in (a, b, c))
    assert np.array_equal(va, vb) and not np.array_equal(va, vc)
    assert not np.any(a.train & a.test) and a.train.any() and a.test.any()


@pytest.mark.slow
def test_diagnose_finds_withheld_cop_offset_and_writes_report(pkg, tmp_path):
    twin = make_twin(pkg, parse_effect_spec(["cop_offset=0.03"]), seed=2, frames_per_cycle=20)
    names = ["cop_offset", "muscle_strength", "coactivation_floor", "segment_mass_inertia"]
    diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test, names)
    assert diag.selected is not None and diag.selected.effects == ("cop_offset",)
    assert diag.selected.shrink > 0.6
    assert np.linalg.norm(diag.selected.params - twin.truth["cop_offset"]) < 0.25 * np.linalg.norm(
        twin.truth["cop_offset"])
    assert np.all(diag.selected.sd > 0)
    worst = max(diag.baseline_gap_all, key=diag.baseline_gap_all.get)
    assert get_effect("cop_offset").moves(worst)
    paths = write_report(diag, twin.measurement, tmp_path)
    doc = json.loads(paths["json"].read_text())
    assert doc["selected"]["effects"] == ["cop_offset"]
    assert "cop_offset" in doc["summary"][1]
    assert paths["gap_map"].stat().st_size > 0


@pytest.mark.slow
def test_diagnose_null_twin_claims_nothing(pkg):
    twin = make_twin(pkg, {}, seed=3, frames_per_cycle=20)
    diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test,
                    ["cop_offset", "coactivation_floor", "muscle_strength"])
    assert diag.selected is None
    assert all(not f.claimed for f in diag.fits)
    with pytest.raises(ReadySimError):
        diagnose(twin.inputs, twin.measurement, twin.train, twin.train)


def test_twin_written_to_disk_and_read_back(pkg, tmp_path):
    from readysim_mj.cli import build_parser
    from readysim_mj.errors import FormatError
    from readysim_mj.gap.cli import cli_gap_twin
    from readysim_mj.gap.store import load_measurement, load_twin

    a = build_parser().parse_args(["gap", "twin", "--effect", "cop_offset=0.03", "--effect", "coactivation_floor.floor=0.02",
                      "--seed", "11", "--frames-per-cycle", "8", "-o", str(tmp_path / "twin")])
    assert cli_gap_twin(a) == 0
    tw = load_twin(tmp_path / "twin", package=pkg)
    assert set(tw.truth) == {"cop_offset", "coactivation_floor"}
    assert np.allclose(tw.truth["cop_offset"], [0.03, 0.015])
    ref = make_twin(pkg, parse_effect_spec(["cop_offset=0.03", "coactivation_floor.floor=0.02"]), seed=11,
                    frames_per_cycle=8)
    for g, cs in ref.measurement.channels.items():
        assert np.allclose(tw.measurement.channels[g].values, cs.values), g
    assert np.array_equal(tw.train, ref.train)
    assert np.allclose(tw.inputs.loads.point, ref.inputs.loads.point)
    assert np.allclose(tw.inputs.markers, ref.inputs.markers)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "measurement.json").write_text("{not json")
    with pytest.raises(FormatError):
        load_measurement(bad)
    with pytest.raises(ReadySimError):
        load_twin(tmp_path / "nowhere")


@pytest.mark.slow
def test_cli_diagnose_runs_on_a_saved_twin(pkg, tmp_path):
    from readysim_mj.cli import build_parser
    from readysim_mj.gap.cli import cli_gap_diagnose, cli_gap_twin

    p = build_parser()
    assert cli_gap_twin(p.parse_args(["gap", "twin", "--effect", "cop_offset=0.03", "--seed", "11",
                                      "--frames-per-cycle", "12", "-o", str(tmp_path / "twin")])) == 0
    b = p.parse_args(["gap", "diagnose", str(tmp_path / "twin"), "--effects", "cop_offset,muscle_strength",
                      "--workers", "2", "-o", str(tmp_path / "rep")])
    assert cli_gap_diagnose(b) == 0
    score = json.loads((tmp_path / "rep" / "twin_score.json").read_text())
    assert score["withheld"] == "cop_offset" and score["top"] == "cop_offset"
    assert json.loads((tmp_path / "rep" / "diagnosis.json").read_text())["ranking"]


def test_table_effects_and_switches_in_diagnose():
    from readysim_mj.gap.tables import (
        TableInputs,
        covariate_effect,
        offset_effect,
        switch_effect,
        table_runner,
    )

    rng = np.random.default_rng(0)
    n = 120
    x = np.linspace(-1, 1, n)
    truth = np.column_stack([np.sin(3 * x), np.cos(2 * x)])
    meas = truth + np.array([0.5, 0.0]) + rng.normal(size=(n, 2)) * 0.05
    base_vals = truth + 0.4 * x[:, None] * np.array([0.0, 1.0])  # a shape error in column b
    base = {"k": _cs("k", "ab", base_vals, [np.nan, np.nan])}
    m = Measurement(np.arange(n, dtype=float), {"k": _cs("k", "ab", meas, [0.05, 0.05])}, {})
    inp = TableInputs(base, {"x": x})
    sw = switch_effect("fixed_shape", "knee_deformability", "the true shape", base, {"k": truth})
    off = offset_effect("offset", "marker_misplacement", "constant", base, "k", [2.0, 2.0])
    cov = covariate_effect("slope", "soft_tissue_artefact", "linear in x", base, "k", "x", [1.0, 1.0])
    out = table_runner(sw.apply(off.apply(inp, np.array([0.5, 0.0])), np.zeros(0)))
    assert np.allclose(out.channels["k"].values, truth + [0.5, 0.0])
    train = np.arange(n) % 2 == 0
    diag = diagnose(inp, m, train, ~train, effects=[sw, off, cov], runner=table_runner, max_fit=3)
    fits = {f.effects[0]: f for f in diag.fits}
    assert fits["offset"].params[0] == pytest.approx(0.5, abs=0.03)
    assert fits["fixed_shape"].params.size == 0 and fits["fixed_shape"].shrink > 0
    assert diag.selected is not None and set(diag.selected.effects) >= {"offset"}
    assert diag.selected.shrink > 0.9


def test_cartilage_effect_scales_both_contact_laws(pkg):
    from readysim_mj.gap.twins import synthetic_trial

    t, q, loads, _, _ = synthetic_trial(pkg, frames_per_cycle=6)
    inp = make_inputs(pkg, t, None, loads)
    ref0 = pkg.model.pair_solref.copy()
    out = get_effect("cartilage_stiffness").apply(inp, np.array([-0.6]))
    assert np.array_equal(pkg.model.pair_solref, ref0) and "ef_modulus_scale" not in pkg.meta["contact"]
    assert np.allclose(out.model.pair_solref[:, 0], ref0[:, 0] * np.sqrt(0.4))
    assert out.meta["contact"]["ef_modulus_scale"] == pytest.approx(0.4)
    assert get_effect("cartilage_stiffness").ef_truth and get_effect("ligament_stiffness").ef_truth
    assert not get_effect("cop_offset").ef_truth and not get_effect("muscle_strength").ef_truth


def test_default_knee_on_the_elastic_foundation_agrees_with_its_soft_contact(pkg):
    """The built-in model's primitive pairs on their elastic foundation settle where MuJoCo's
    soft contact does (the layers match it at 1 mm), and a softer layer moves the knee as the
    soft contact with the secant-stiffness change sqrt(1 + s) does, not as (1 + s)."""
    import copy

    import readysim_mj.mjcf.default_model as dm

    m, cmap = pkg.model, pkg.coordinate_map()
    contact = pkg.meta["contact"]
    load = dm.standard_load()
    sec = [cmap.index(s) for s in dm.SECONDARY]
    q = np.array(cmap.defaults)
    q[cmap.index("knee_flex_r")] = 0.8
    mj = dm.settle(m, cmap, q, load)
    ef = dm.settle(m, cmap, mj.q, load, contact="ef", contact_meta=contact)
    assert mj.converged and ef.converged
    trans = np.array([cmap.coordinates[i] in ("knee_tx_r", "knee_ty_r", "knee_tz_r", "pf_tx_r", "pf_ty_r",
                                              "pf_tz_r") for i in sec])
    diff = np.abs(ef.q[sec] - mj.q[sec])
    assert np.all(diff[trans] < 0.5e-3) and np.all(diff[~trans] < np.deg2rad(0.5)), diff
    soft = dm.settle(m, cmap, ef.q, load, contact="ef", contact_meta={**contact, "ef_modulus_scale": 0.4})
    ms, ml = copy.deepcopy(m), copy.deepcopy(m)
    ms.pair_solref[:, 0] *= np.sqrt(0.4)
    ml.pair_solref[:, 0] *= 0.4
    d_ef = soft.q[sec] - ef.q[sec]
    d_sqrt = dm.settle(ms, cmap, mj.q, load).q[sec] - mj.q[sec]
    d_lin = dm.settle(ml, cmap, mj.q, load).q[sec] - mj.q[sec]
    assert np.linalg.norm(d_ef - d_sqrt) < 0.5 * np.linalg.norm(d_ef - d_lin)
