"""Reproduction registry, `compare dissertation`, `validate reference`, `compare abaqus`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from readysim_mj.checks.reference_checks import validate_reference
from readysim_mj.checks.registry import CheckContext
from readysim_mj.errors import FormatError, MissingFileError
from readysim_mj.reference import get
from readysim_mj.reference.abaqus_export import compare_abaqus, compare_series
from readysim_mj.reference.compare import compare_dissertation
from readysim_mj.reference.experiments import difference, reproduce


def _run(tmp_path, rms=5.0, n=101):
    run = tmp_path / "run"
    (run / "trials" / "T").mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({"trials": [
        {"trial": "T", "frames": n, "ik_rms_mm": rms, "peak_contact_BW": 3.0}]}))
    (run / "state.json").write_text(json.dumps({"stages": {
        "ik/T": {"done": True, "s": 10.1}, "so/T": {"done": True, "s": 1.01},
        "knee/T": {"done": True, "s": 0.5}}}))
    t = np.linspace(0.0, 1.0, n)
    y = 2.0 * np.exp(-((t - 0.25) / 0.08) ** 2) + 3.0 * np.exp(-((t - 0.75) / 0.08) ** 2)
    rows = ["time,knee_contact_magnitude_BW"] + [f"{a},{b}" for a, b in zip(t, y, strict=True)]
    (run / "trials" / "T" / "knee_loads.csv").write_text("\n".join(rows) + "\n")
    return run, t, y


def test_table3_1_reproduced_from_default_model():
    rs = reproduce()
    got = {r.record_id: r for r in rs.reproduced}
    r = got["ch3.table3_1.S1.rectus_femoris.F0"]
    assert r.ours == pytest.approx(1265.8) and r.difference == pytest.approx(0.0, abs=1e-6)
    assert got["ch3.table3_1.S1.rectus_femoris.Lopt"].ours == pytest.approx(75.9)
    assert got["ch3.table3_1.S1.rectus_femoris.pennation"].ours == pytest.approx(12.0)
    assert "ch3.table3_1.S2.rectus_femoris.Lts" not in got  # S2's own slack length
    assert len(rs.reproduced) >= 25
    assert len(rs.reproduced) + len(rs.missing) == 457
    assert all(m.reason for m in rs.missing)
    assert rs.speedups == {}


def test_difference_scalar_and_range():
    assert difference(10.0, 12.5) == pytest.approx(2.5)
    assert difference((3.5, 11.0), 5.0) == 0.0
    assert difference((3.5, 11.0), 16.0) == pytest.approx(5.0)
    assert difference((3.5, 11.0), 1.5) == pytest.approx(-2.0)


def test_run_folder_experiments_and_speedups(tmp_path):
    run, _, _ = _run(tmp_path, rms=5.0)
    rs = reproduce(run_dir=run)
    got = {r.record_id: r for r in rs.reproduced}
    # ch4: 60 h / 13 time points vs our 0.01 s per SO frame
    assert rs.speedups["speedup_vs_abaqus_so"] == pytest.approx(60 * 3600 / 13 / 0.01)
    assert rs.speedups["speedup_vs_abaqus_ik"] == pytest.approx(40 * 3600 / 36 / 0.1)
    assert got["ch6.finding.ik_rmse_success"].holds is True
    assert got["ch6.finding.gait_tf_two_peaks"].holds is True
    assert got["ch4.S1.gait.tf_contact.peak"].ours == pytest.approx(300.0)
    assert got["ch4.runtime.total"].ours == pytest.approx(13 * 0.01 / 3600)
    rs_bad = reproduce(run_dir=_run(tmp_path / "b", rms=20.0)[0])
    assert {r.record_id: r for r in rs_bad.reproduced}["ch6.finding.ik_rmse_success"].holds is False


def test_run_folder_tf_peak_prefers_the_joint_reaction(tmp_path):
    """A run with the rigid SO's TF joint reaction: the TF records and the two-peak shape read
    it (peak_tf_BW, tf_reaction_total_BW), not the IK pose's pair contact."""
    run, t, y = _run(tmp_path)
    summ = json.loads((run / "summary.json").read_text())
    summ["trials"][0]["peak_tf_BW"] = 2.5
    (run / "summary.json").write_text(json.dumps(summ))
    one = np.exp(-((t - 0.5) / 0.1) ** 2)  # a single peak: the two-peak finding must fail
    rows = ["time,knee_contact_magnitude_BW,tf_reaction_total_BW"] + [
        f"{a},{b},{c}" for a, b, c in zip(t, y, 2.5 * one, strict=True)]
    (run / "trials" / "T" / "knee_loads.csv").write_text("\n".join(rows) + "\n")
    got = {r.record_id: r for r in reproduce(run_dir=run).reproduced}
    assert got["ch4.S1.gait.tf_contact.peak"].ours == pytest.approx(250.0)
    assert got["ch6.finding.gait_tf_two_peaks"].holds is False


def test_compare_dissertation_writes_outputs(tmp_path):
    run, _, _ = _run(tmp_path)
    s = compare_dissertation(tmp_path / "out", run_dir=run)
    out = tmp_path / "out"
    for f in ("comparison.md", "comparison.csv", "comparison.json"):
        assert (out / f).is_file()
    assert s["reproduced"] + s["parameters_held"] == len(s["rows"]) and s["findings_checked"] == 2
    assert sum(1 for r in s["rows"] if not r["echo"]) == s["reproduced"]
    assert "speedup_vs_abaqus_so" in json.loads((out / "comparison.json").read_text())
    assert s["figures"] and all((out / p).is_file() for p in s["figures"])
    lines = (out / "comparison.csv").read_text().splitlines()
    assert len(lines) == len(s["rows"]) + 1
    assert "ch3.table3_1.S1.rectus_femoris.F0" in (out / "comparison.md").read_text()


def test_validate_reference(tmp_path):
    run, _, _ = _run(tmp_path)
    r = validate_reference(CheckContext(None, options={"run": str(run), "results": str(tmp_path)}))
    assert r.metrics["records"] >= 60
    # a run folder alone gives run times, marker RMSE and gait contact: not enough
    assert 5 <= r.metrics["reproduced"] < 25 and r.metrics["parameters_held"] > 80
    assert r.metrics["findings_checked"] == 2 and r.metrics["findings_hold"] == 2
    assert r.metrics["findings_not_holding"] == []
    assert not r.passed


def test_missing_run_folder(tmp_path):
    with pytest.raises(MissingFileError):
        reproduce(run_dir=tmp_path)
    (tmp_path / "summary.json").write_text("{")
    (tmp_path / "state.json").write_text("{}")
    with pytest.raises(FormatError):
        reproduce(run_dir=tmp_path)


def _export(tmp_path, t, y, shift=0.0, gain=1.0):
    f = tmp_path / "export.csv"
    ta = t[::2] + shift
    ya = gain * np.interp(t[::2], t, y) / 0.5  # export in "half-BW" units: scale 0.5 maps back
    f.write_text("Time,CF\n" + "\n".join(f"{a},{b}" for a, b in zip(ta, ya, strict=True)) + "\n")
    return f


def _map(tmp_path, align="time"):
    m = tmp_path / "map.toml"
    m.write_text(f'align = "{align}"\n[time]\ncolumn = "Time"\n[channels.tf]\nabaqus = "CF"\n'
                 'ours = "knee_loads:knee_contact_magnitude_BW"\nscale = 0.5\nunit = "BW"\n')
    return m


def test_compare_abaqus_identical_and_shifted(tmp_path):
    run, t, y = _run(tmp_path)
    res = compare_abaqus(_export(tmp_path, t, y), run, _map(tmp_path), out_dir=tmp_path / "o")
    assert res[0].rmse == pytest.approx(0.0, abs=1e-9)
    assert res[0].peak_error == pytest.approx(0.0, abs=1e-9)
    assert (tmp_path / "o" / "abaqus_tf.png").is_file()
    assert "tf,BW" in (tmp_path / "o" / "abaqus_compare.csv").read_text()
    # export from a cycle starting 0.1 s later, 10 % stronger: cycle alignment removes the shift
    f = _export(tmp_path, t, y, shift=10.0, gain=1.1)
    with pytest.raises(FormatError, match="overlap"):
        compare_abaqus(f, run, _map(tmp_path))
    r = compare_abaqus(f, run, _map(tmp_path, "cycle"))[0]
    # export samples every 0.02 s: its peak is 1.1 x the sampled max; ours peaks at 3.0 BW
    assert r.peak_abaqus == pytest.approx(1.1 * y[::2].max(), rel=1e-6)
    assert r.peak_error == pytest.approx(3.0 - 1.1 * y[::2].max(), rel=1e-6)
    assert r.peak_time_error == pytest.approx(0.0, abs=1.0)
    assert r.rmse > 0.01


def test_compare_series_timing_error():
    t = np.linspace(0, 1, 201)
    r = compare_series("x", "N", t, np.exp(-((t - 0.4) / 0.05) ** 2), t,
                       np.exp(-((t - 0.5) / 0.05) ** 2))
    assert r.peak_time_error == pytest.approx(0.1, abs=0.006)


def test_bad_map(tmp_path):
    run, t, y = _run(tmp_path)
    m = tmp_path / "bad.toml"
    m.write_text('[channels.tf]\nabaqus = "CF"\nours = "nowhere:col"\n')
    with pytest.raises(FormatError, match="source"):
        compare_abaqus(_export(tmp_path, t, y), run, m)
    m.write_text("align = 3 [")
    with pytest.raises(FormatError):
        compare_abaqus(_export(tmp_path, t, y), run, m)


def test_records_have_ids_we_use():
    for rid in ("ch4.runtime.total", "ch6.runtime.ik", "ch6.finding.ik_rmse_success"):
        assert get(rid).id == rid


def _results(tmp_path, fluoro=None, ch3=None):
    res = tmp_path / "results"
    res.mkdir()
    dofs = ("FE", "VV", "IE", "AP", "SI", "ML")
    if fluoro is not None:
        metrics = {f"mean_{mode}_{d}_nrmse{'_centred' if d in ('AP', 'SI', 'ML') else ''}":
                   fluoro[mode][i] for mode in fluoro for i, d in enumerate(dofs)}
        metrics["wall_s"] = 12.0
        (res / "fluoro.json").write_text(json.dumps({"name": "ik-fluoro", "kind": "validate",
                                                     "metrics": metrics}))
    if ch3 is not None:
        conv = {"angles": 9, "converged_extension_deformable": 9, "converged_flexion_deformable": 9}
        (res / "ch3.json").write_text(json.dumps({"name": "chapter3", "kind": "validate",
                                                  "metrics": {**conv, **ch3}}))
    (res / "bench_so.json").write_text(json.dumps({"name": "so", "kind": "bench",
                                                   "metrics": {"deformable_median_ms": 40.0,
                                                               "rigid_median_ms": 2.0}}))
    (res / "notes.json").write_text(json.dumps({"something": "else"}))  # not a check doc: skipped
    return res


def test_results_folder_chapter5_cells_and_findings(tmp_path):
    #            FE    VV   IE   AP   SI   ML
    fluoro = {"free": (0.3, 1.5, 0.6, 2.0, 4.0, 1.2),
              "rotH": (0.3, 1.8, 0.9, 0.8, 0.7, 1.1),
              "splH": (0.4, 1.2, 0.7, 0.6, 0.5, 1.1)}
    rs = reproduce(results_dir=_results(tmp_path, fluoro=fluoro))
    got = {r.record_id: r for r in rs.reproduced}
    assert got["ch5.table5_1.6DOF.VV.GAIT"].ours == pytest.approx(1.5)
    assert got["ch5.table5_1.6DOF.VV.GAIT"].difference == pytest.approx(1.5 - 1.45)
    assert got["ch5.table5_3.1DOFSP.AP.GAIT"].ours == pytest.approx(0.6)
    assert "ch5.table5_1.6DOF.VV.EXT" not in got  # we have no knee-extension activity
    assert got["ch5.finding.splines_beat_6dof_ap_si"].holds is True
    assert got["ch5.finding.fe_accurate"].holds is True
    assert got["ch5.finding.vv_markers_poor"].holds is True
    assert got["ch5.finding.6dof_best_ie"].holds is True
    assert got["ch5.finding.splines_limited_subject_specific"].holds is True
    # the echoes of Table 3.1 are not counted as computed reproductions
    assert len(rs.computed) == 9 + 5 + 5
    assert all(not r.echo for r in rs.computed)
    # bench so's deformable time per frame gives the SO speedup
    assert rs.speedups["speedup_vs_abaqus_so"] == pytest.approx(60 * 3600 / 13 / 0.040)


def test_results_folder_findings_can_fail(tmp_path):
    fluoro = {"free": (0.9, 0.5, 0.95, 0.5, 0.4, 0.3),  # FE poor, VV good, splines lose, IE worst
              "rotH": (0.3, 0.8, 0.9, 0.8, 0.7, 1.1),
              "splH": (0.4, 1.2, 0.7, 0.6, 0.5, 1.1)}
    ch3 = {"quad_ma_rms_change_mm": 5.0, "ham_ma_rms_change_mm": 3.0,
           "flex_torque_increase_pct": -2.0, "ext_torque_change_pct": 0.5,
           "tibia_ap_peak_mm": -4.0, "tibia_ap_max_mm": 1.0}
    rs = reproduce(results_dir=_results(tmp_path, fluoro=fluoro, ch3=ch3))
    got = {r.record_id: r for r in rs.reproduced}
    for rid in ("ch5.finding.splines_beat_6dof_ap_si", "ch5.finding.fe_accurate",
                "ch5.finding.vv_markers_poor", "ch5.finding.6dof_best_ie",
                "ch3.finding.hamstring_moment_arms_change_more",
                "ch3.finding.deformable_raises_flexion_torque",
                "ch3.finding.posterior_tibial_translation_flexion"):
        assert got[rid].holds is False, rid
    assert got["ch3.finding.extension_torque_similar"].holds is True
    assert got["ch3.tibial_ap.S1.flexion.peak"].ours == pytest.approx(-4.0)
    assert got["ch3.deformable.S2.flexion.max_torque_change"].difference == pytest.approx(-2.0 - 17.9)


def test_results_folder_errors(tmp_path):
    with pytest.raises(MissingFileError):
        reproduce(results_dir=tmp_path / "nope")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.json").write_text("{not json")
    with pytest.raises(FormatError, match="x.json"):
        reproduce(results_dir=bad)


def test_validate_reference_counts_computed_only(tmp_path):
    fluoro = {m: (0.3, 1.5, 0.6, 2.0, 4.0, 1.2) for m in ("free", "rotH", "splH")}
    res = _results(tmp_path, fluoro=fluoro)
    r = validate_reference(CheckContext(data_dir=None, options={"results": str(res),
                                                                "run": str(_run(tmp_path)[0])}))
    assert r.metrics["reproduced"] >= 19
    assert r.metrics["parameters_held"] > 80
    assert r.metrics["speedup_vs_abaqus_so"] == pytest.approx(60 * 3600 / 13 / 0.040)


def test_gait_loads_only_from_a_converged_run(tmp_path):
    res = tmp_path / "r"
    res.mkdir()
    doc = {"name": "so-healthy", "kind": "validate",
           "metrics": {"converged_fraction": 0.5, "tf_peak_bw_ss": 3.1, "pcl_peak_n": 150.0,
                       "tf_medial_share_cto_pct": 55.0, "tf_medial_share_chs_pct": 85.0,
                       "tf_peak1_bw": 3.0, "tf_dip_bw": 2.8, "tf_peak2_bw": 3.2, "tf_two_peaks": False,
                       "plantarflexors_at_cto_n": 200.0, "total_wall_s": 120.0}}
    (res / "a.json").write_text(json.dumps(doc))
    got = {r.record_id for r in reproduce(results_dir=res).computed}
    assert not any(g.startswith(("ch4.", "ch6.")) for g in got)
    doc["metrics"]["converged_fraction"] = 1.0
    (res / "a.json").write_text(json.dumps(doc))
    got = {r.record_id: r for r in reproduce(results_dir=res).computed}
    assert got["ch4.S1.gait.tf_contact.peak"].ours == pytest.approx(310.0)
    assert got["ch4.S1.gait.tf_contact.peak"].difference == pytest.approx(310.0 - 402.0)
    assert got["ch6.subject2.gait.pcl.peak_force"].ours == pytest.approx(150.0)
    assert "ch4.S1.gait.acl.peak_force" not in got  # no number, no record
    assert got["ch4.S2.gait.plantarflexors.force_cto"].difference == pytest.approx(200.0 - 90.0)
    split = got["ch4.S1.gait.tf_contact.medial_lateral_chs"]
    assert split.ours == pytest.approx((85.0, 15.0)) and split.difference == pytest.approx(6.0)
    assert got["ch4.finding.gait_ml_shift_medial"].holds is True
    two = got["ch6.finding.gait_tf_two_peaks"]  # a dip of 2.8 against peaks 3.0 / 3.2: not two peaks
    assert two.holds is False and two.ours == pytest.approx((300.0, 280.0, 320.0))
    assert two.wall_s == pytest.approx(120.0)
    doc["metrics"].update(resumed=True, tf_medial_share_chs_pct=45.0)  # shifts lateral; wall not measured
    (res / "a.json").write_text(json.dumps(doc))
    got = {r.record_id: r for r in reproduce(results_dir=res).computed}
    assert got["ch4.finding.gait_ml_shift_medial"].holds is False
    assert np.isnan(got["ch6.finding.gait_tf_two_peaks"].wall_s)


def test_strength_records_from_the_default_model_run(tmp_path):
    res = tmp_path / "r"
    res.mkdir()
    for model, peak in (("default", 180.0), ("lenhart2015", 999.0)):
        (res / f"s_{model}.json").write_text(json.dumps({"name": "strength", "kind": "validate", "metrics": {
            "model": model, "ext_peak_nm_after": peak, "ext_peak_angle_after_deg": 30.0,
            "flex_peak_angle_after_deg": 45.0, "ext_rms_nm": 20.0, "flex_rms_nm": 10.0}}))
    got = {r.record_id: r for r in reproduce(results_dir=res).computed}
    assert got["ch3.model.S1.extension.peak_torque"].ours == pytest.approx(180.0)  # not lenhart's
    assert got["ch3.model.S1.extension.peak_torque"].difference == pytest.approx(180.0 - 156.4)
    assert got["ch3.model.S1.flexion.rms_vs_mean"].ours == pytest.approx(10.0)


def test_gait_curves_figure_from_the_so_healthy_table(tmp_path):
    """compare dissertation draws our gait curves (converged frames of so-healthy's table) with
    the dissertation's gait records; no table, no such figure."""
    res = tmp_path / "r"
    res.mkdir()
    pct = np.linspace(0.0, 100.0, 11)
    frames = [{"time": float(p), "pct_stance": float(p), "converged": i != 3, "tf_bw": 2.0 + np.sin(p / 20),
               "pf_bw": 0.5, "quadriceps_n": 500.0, "hamstrings_n": 100.0} for i, p in enumerate(pct)]
    doc = {"name": "so-healthy", "kind": "validate", "tables": {"frames": frames},
           "metrics": {"converged_fraction": 1.0, "cto_pct_stance": 20.0, "chs_pct_stance": 80.0}}
    (res / "so.json").write_text(json.dumps(doc))
    s = compare_dissertation(tmp_path / "out", results_dir=res)
    assert "compare_gait_curves.png" in s["figures"]
    assert (tmp_path / "out" / "compare_gait_curves.png").stat().st_size > 1000
    doc["tables"] = {}
    (res / "so.json").write_text(json.dumps(doc))
    s = compare_dissertation(tmp_path / "out2", results_dir=res)
    assert "compare_gait_curves.png" not in s["figures"]


def test_moment_arm_change_pct_runtime_records_and_reasons(tmp_path):
    """The chapter 3 group change as % of the mean passive peak, so-healthy's time per iteration
    and iterations per 13 time points, and the reasons of records no data here can reach."""
    res = tmp_path / "r"
    res.mkdir()
    ch3 = {"quad_ma_rms_change_mm": 4.0, "ham_ma_rms_change_mm": 10.0, "angles": 9,
           "converged_extension_deformable": 8, "converged_flexion_deformable": 7,
           **{f"ma_passive_peak_mm_{m}": 40.0 for m in ("RF", "VM", "VL", "VI")},
           **{f"ma_passive_peak_mm_{m}": 50.0 for m in ("SM", "ST", "BFL", "BFS")}}
    (res / "ch3.json").write_text(json.dumps({"name": "chapter3", "kind": "validate", "metrics": ch3}))
    so = {"converged_fraction": 1.0, "cpu_s_per_iteration_median": 0.6, "iterations_mean": 20.0,
          "total_wall_s": 100.0}
    (res / "so.json").write_text(json.dumps({"name": "so-healthy", "kind": "validate", "metrics": so}))
    rs = reproduce(results_dir=res)
    got = {r.record_id: r for r in rs.computed}
    assert got["ch3.isometric.quadriceps.mean_rms_moment_arm_change_pct"].ours == pytest.approx(10.0)
    assert got["ch3.isometric.hamstrings.mean_rms_moment_arm_change_pct"].ours == pytest.approx(20.0)
    assert got["ch4.runtime.per_iteration"].ours == pytest.approx(0.01)  # min
    assert got["ch4.runtime.max_iterations"].ours == pytest.approx(260.0)
    why = {m.record_id: m.reason for m in rs.missing}
    assert "chair-rise" in why["ch6.finding.quadriceps_peak_deep_flexion"]
    assert "gait only" in why["ch5.table5_1.6DOF.FE.PIV"]
    assert "four activities" in why["ch5.table5_1.6DOF.FE.MEAN"]
    assert "not in the shared data" in why["ch6.table6_1.subject1.femur.SI"]
    ch3["converged_extension_deformable"] = 6  # under 75 % of the angles: no chapter 3 result
    (res / "ch3.json").write_text(json.dumps({"name": "chapter3", "kind": "validate", "metrics": ch3}))
    rs = reproduce(results_dir=res)
    assert not any(r.record_id.startswith("ch3.isometric") for r in rs.computed)
    why = {m.record_id: m.reason for m in rs.missing}
    assert "did not converge" in why["ch3.isometric.quadriceps.mean_rms_moment_arm_change_pct"]


def test_chapter4_records_prefer_the_chapter4_protocol_run(tmp_path):
    """A so-healthy run with the chapter 4 protocol (metric variant 'ch4') is kept beside the
    stance run, not over it: chapter 4's records take its numbers, chapter 6's the stance run's;
    an unconverged chapter 4 run falls back to the stance run."""
    res = tmp_path / "r"
    res.mkdir()
    stance = {"converged_fraction": 1.0, "tf_peak_bw_ss": 3.0, "pf_peak_bw": 0.5, "total_wall_s": 10.0}
    (res / "a.json").write_text(json.dumps({"name": "so-healthy", "kind": "validate", "metrics": stance}))
    ch4 = {"variant": "ch4", "converged_fraction": 1.0, "tf_peak_bw_ss": 4.0, "pf_peak_bw": 0.9,
           "total_wall_s": 5.0}
    (res / "b.json").write_text(json.dumps({"name": "so-healthy", "kind": "validate", "metrics": ch4}))
    got = {r.record_id: r for r in reproduce(results_dir=res).computed}
    assert got["ch4.S1.gait.tf_contact.peak"].ours == pytest.approx(400.0)
    assert "chapter 4 protocol" in got["ch4.S1.gait.tf_contact.peak"].note
    assert got["ch6.subject1.gait.pf_contact.peak"].ours == pytest.approx(50.0)  # the stance run's
    ch4["converged_fraction"] = 0.5
    (res / "b.json").write_text(json.dumps({"name": "so-healthy", "kind": "validate", "metrics": ch4}))
    got = {r.record_id: r for r in reproduce(results_dir=res).computed}
    assert got["ch4.S1.gait.tf_contact.peak"].ours == pytest.approx(300.0)


def test_so_speedup_from_the_chapter4_protocol_run(tmp_path):
    """speedup_vs_abaqus_so takes the chapter 4 protocol's own deformable run (wall per time
    point) over bench so; a resumed run (its wall is a reload) does not count."""
    res = _results(tmp_path)
    m = {"variant": "ch4", "converged_fraction": 1.0, "so_wall_s": 70.0, "frames": 7, "resumed": False}
    (res / "ch4.json").write_text(json.dumps({"name": "so-healthy", "kind": "validate", "metrics": m}))
    rs = reproduce(results_dir=res)
    assert rs.speedups["speedup_vs_abaqus_so"] == pytest.approx(60 * 3600 / 13 / 10.0)
    got = {r.record_id: r for r in rs.computed}
    assert got["ch4.runtime.total"].ours == pytest.approx(10.0 * 13 / 3600)
    m["resumed"] = True
    (res / "ch4.json").write_text(json.dumps({"name": "so-healthy", "kind": "validate", "metrics": m}))
    rs = reproduce(results_dir=res)
    assert rs.speedups["speedup_vs_abaqus_so"] == pytest.approx(60 * 3600 / 13 / 0.040)  # bench so


def test_ik_speedup_from_the_run_folder_before_bench_ik(tmp_path):
    """speedup_vs_abaqus_ik takes the pipeline's IK stage (a whole trial, the knee's secondary
    motion from its equilibrium) over bench ik's rigid-knee frames; bench ik without a run."""
    res = _results(tmp_path)
    (res / "bench_ik.json").write_text(json.dumps({"name": "ik", "kind": "bench",
                                                   "metrics": {"ours_fps": 400.0}}))
    run, _, _ = _run(tmp_path)  # IK stage 10.1 s for 101 frames
    rs = reproduce(run_dir=run, results_dir=res)
    assert rs.speedups["speedup_vs_abaqus_ik"] == pytest.approx(40 * 3600 / 36 / 0.1)
    assert rs.sources["speed:speedup_vs_abaqus_ik"] == "run folder ik s/frame"
    rs = reproduce(results_dir=res)
    assert rs.speedups["speedup_vs_abaqus_ik"] == pytest.approx(40 * 3600 / 36 * 400.0)
