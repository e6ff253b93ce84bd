"""TF contact force as the knee's joint reaction, and the eTibia comparison's parts."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import DataMissingError, FormatError, ModelError, ReadySimError
from readysim_mj.mjcf.package import ModelPackage
from readysim_mj.so import ExternalLoadSet, Kinematics, id_model
from readysim_mj.so.etibia import (
    EtibiaTrial,
    choose_lateral_slack,
    force_metrics,
    grf_line_baseline,
    lateral_bundles,
    peak_values,
    read_etibia,
    right_foot_cycle,
    with_lateral_slack,
)
from readysim_mj.so.reaction import (
    compartment_split,
    condyle_points,
    knee_reaction,
    knee_reaction_model,
    spatial_load_from_generalized,
)

KNEE = ("knee_tx_r", "knee_ty_r", "knee_tz_r", "knee_flex_r", "knee_add_r", "knee_rot_r")
ZC = 0.025  # condyle half-spacing (m)
MASS = 3.0
G = 9.81


# ------------------------------------------------------------------------------ pure math


def test_compartment_split_lever_rule() -> None:
    y = np.array([0.0, 1.0, 0.0])
    cm, cl = np.array([0.0, 0.0, -ZC]), np.array([0.0, 0.0, ZC])
    # a pure compression through the medial point loads only the medial side
    tot, med, lat = compartment_split(-500 * y, np.zeros(3), cm, y, cm, cl)
    assert tot == pytest.approx(500) and med == pytest.approx(500) and lat == pytest.approx(0, abs=1e-9)
    # through the midpoint: half each; a quarter of the way to lateral: 25 / 75 %
    tot, med, lat = compartment_split(-400 * y, np.zeros(3), np.zeros(3), y, cm, cl)
    assert med == pytest.approx(200) and lat == pytest.approx(200)
    p = np.array([0.0, 0.0, ZC / 2])
    tot, med, lat = compartment_split(-400 * y, np.zeros(3), p, y, cm, cl)
    assert med == pytest.approx(100) and lat == pytest.approx(300)
    # the same load given at the midpoint with its couple gives the same split
    m = np.cross(p, -400 * y)
    assert compartment_split(-400 * y, m, np.zeros(3), y, cm, cl) == pytest.approx((400, 100, 300))
    # a shear force at the contact height changes nothing
    assert compartment_split(-400 * y + [30, 0, 50], m, np.zeros(3), y, cm, cl) == pytest.approx((400, 100, 300))


def test_compartment_split_lifts_off_a_condyle_in_tension() -> None:
    y = np.array([0.0, 1.0, 0.0])
    cm, cl = np.array([0.0, 0.0, -ZC]), np.array([0.0, 0.0, ZC])
    # a compression lateral of the lateral point: the lever rule puts the medial side in tension
    p = np.array([0.0, 0.0, 2 * ZC])
    assert compartment_split(-400 * y, np.zeros(3), p, y, cm, cl, lift_off=False) == \
        pytest.approx((400, -200, 600))
    # contact pushes only: the medial condyle lifts off and the lateral one takes it all
    assert compartment_split(-400 * y, np.zeros(3), p, y, cm, cl) == pytest.approx((400, 0, 400))
    assert compartment_split(-400 * y, np.zeros(3), -p, y, cm, cl) == pytest.approx((400, 400, 0))
    # no compression at all: nothing to lift off, the signed values stay
    assert compartment_split(400 * y, np.zeros(3), p, y, cm, cl) == pytest.approx((-400, 200, -600))


def test_compartment_split_rejects_coincident_points() -> None:
    y = np.array([0.0, 1.0, 0.0])
    with pytest.raises(ReadySimError, match="condyles"):
        compartment_split(-y, np.zeros(3), np.zeros(3), y, np.zeros(3), np.array([0.0, 0.01, 0.0]))


def test_spatial_load_from_generalized_inverts_jacobian_transpose() -> None:
    rng = np.random.default_rng(3)
    jp, jr = rng.normal(size=(3, 6)), rng.normal(size=(3, 6))
    f, m = rng.normal(size=3), rng.normal(size=3)
    q = jp.T @ f + jr.T @ m
    f2, m2 = spatial_load_from_generalized(jp, jr, q)
    np.testing.assert_allclose(f2, f, atol=1e-10)
    np.testing.assert_allclose(m2, m, atol=1e-10)
    with pytest.raises(ReadySimError, match="singular"):
        spatial_load_from_generalized(np.zeros((3, 6)), np.zeros((3, 6)), q)


def test_condyle_points_take_the_lowest_vertices_per_side() -> None:
    v = np.array([[0, -0.02, -0.02], [0, 0.01, -0.03], [0, -0.02, 0.03], [0, 0.02, 0.01]], float)
    med, lat = condyle_points(v, 1.0, n_lowest=1)
    np.testing.assert_allclose(med, [0, -0.02, -0.02])
    np.testing.assert_allclose(lat, [0, -0.02, 0.03])


# ------------------------------------------------------------------------------ a small knee


def _octahedron(spec: mujoco.MjSpec, name: str, a: float) -> None:
    v = [[a, 0, 0], [-a, 0, 0], [0, a, 0], [0, -a, 0], [0, 0, a], [0, 0, -a]]
    spec.add_mesh(name=name, uservert=np.array(v, float).ravel().tolist())


def _knee(muscle_z: float | None = None) -> ModelPackage:
    """A fixed femur and a tibia on six knee joints (OpenSim-JAM order), two condyle meshes on
    the femur centred at z = -/+ ZC, two plateau meshes on the tibia; with ``muscle_z`` one
    vertical tendon femur -> tibia at that z."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0, -G, 0]
    _octahedron(spec, "condyle", 0.005)
    _octahedron(spec, "plateau", 0.01)
    femur = spec.worldbody.add_body(name="femur_r")
    femur.add_geom(name="fem_m", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="condyle", pos=[0, -0.02, -ZC])
    femur.add_geom(name="fem_l", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="condyle", pos=[0, -0.02, ZC])
    tibia = femur.add_body(name="tibia_r")
    for name, kind, axis in zip(KNEE, ["slide"] * 3 + ["hinge"] * 3,
                                ([1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0]),
                                strict=True):
        jt = mujoco.mjtJoint.mjJNT_SLIDE if kind == "slide" else mujoco.mjtJoint.mjJNT_HINGE
        tibia.add_joint(name=name, type=jt, axis=axis)
    tibia.add_geom(name="tib_m", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="plateau", pos=[0, -0.03, -ZC])
    tibia.add_geom(name="tib_l", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="plateau", pos=[0, -0.03, ZC])
    tibia.ipos = [0, -0.2, 0]
    tibia.mass = MASS
    tibia.inertia = [0.05, 0.01, 0.05]
    tibia.explicitinertial = True
    muscles = []
    if muscle_z is not None:
        femur.add_site(name="m_o", pos=[0, 0.1, muscle_z])
        tibia.add_site(name="m_i", pos=[0, -0.1, muscle_z])
        t = spec.add_tendon(name="m1")
        t.wrap_site("m_o")
        t.wrap_site("m_i")
        muscles = [{"name": "m1", "tendon": "m1"}]
    model = spec.compile()
    meta = {
        "coordinates": [{"name": n, "motion_type": "translational" if "_t" in n else "rotational",
                         "default": 0.0, "range": [-1, 1], "locked": False} for n in KNEE],
        "joints": [{"joint": n, "coordinate": n, "function": None} for n in KNEE],
        "muscles": muscles,
        "contact": {"meshes": [{"name": "femur_implant", "body": "femur_r", "geoms": ["fem_m", "fem_l"]},
                               {"name": "tibia_implant", "body": "tibia_r", "geoms": ["tib_m", "tib_l"]}]},
    }
    return ModelPackage(path=None, model=model, spec=spec, meta=meta)


def _static(n: int = 2) -> Kinematics:
    z = np.zeros((n, 6))
    return Kinematics(time=np.arange(n) * 0.01, coordinates=KNEE, q=z, qdot=z.copy(), qddot=z.copy())


def _push(n: int, force: float, z: float) -> ExternalLoadSet:
    F = np.zeros((n, 1, 3))
    F[:, 0, 1] = force
    P = np.zeros((n, 1, 3))
    P[:, 0] = [0.0, -0.4, z]
    return ExternalLoadSet(time=np.arange(n) * 0.01, names=("grf",), bodies=("tibia_r",),
                           force_frame=("ground",), point_frame=("ground",), force=F, point=P,
                           torque=np.zeros_like(F), has_point=(True,))


@pytest.mark.parametrize("muscle", [None, 100.0])
def test_knee_reaction_static_lever_rule(muscle: float | None) -> None:
    """Static tibia under gravity, an upward push at z = -1 cm (medial) and optionally a vertical
    muscle of 100 N at z = +2 cm: contact total and split from the lever rule."""
    pkg = _knee(None if muscle is None else 0.02)
    names = [] if muscle is None else ["m1"]
    krm = knee_reaction_model(pkg, names, KNEE)
    assert krm.condyle_vertices is not None and len(krm.direct) == len(names)
    n = 2
    F = np.full((n, len(names)), muscle or 0.0)
    rx = knee_reaction(krm, id_model(pkg), _static(n), _push(n, 500.0, -0.01), F, 700.0)
    T = muscle or 0.0
    total = 500.0 - MASS * G + T
    # moments about the x axis (tau_x = -z F_y) of push, muscle and contact (-F at z = -/+ ZC)
    diff = (500.0 * 0.01 - T * 0.02) / ZC  # F_m - F_l
    np.testing.assert_allclose(rx.total, total, rtol=1e-9)
    np.testing.assert_allclose(rx.medial, 0.5 * (total + diff), rtol=1e-9)
    np.testing.assert_allclose(rx.lateral, 0.5 * (total - diff), rtol=1e-9)
    np.testing.assert_allclose(rx.spacing, 2 * ZC, rtol=1e-12)
    np.testing.assert_allclose(rx.total_bw, total / 700.0, rtol=1e-9)


def test_knee_reaction_inertia_adds_to_the_contact() -> None:
    """Tibia hanging with no external load, accelerated upwards at 2 m/s^2 (knee_ty): the joint
    must pull it up, N = -m (g + a) (tension: negative compression), shared equally."""
    pkg = _knee()
    krm = knee_reaction_model(pkg, [], KNEE)
    kin = _static(2)
    qdd = kin.qddot.copy()
    qdd[:, 1] = 2.0
    kin = Kinematics(time=kin.time, coordinates=KNEE, q=kin.q, qdot=kin.qdot, qddot=qdd)
    loads = _push(2, 0.0, 0.0)
    rx = knee_reaction(krm, id_model(pkg), kin, loads, np.zeros((2, 0)), 700.0)
    # the joint must hold the hanging tibia up and accelerate it: force on tibia +m (g + a) in y
    np.testing.assert_allclose(rx.total, -MASS * (G + 2.0), rtol=1e-9)
    np.testing.assert_allclose(rx.medial, rx.lateral, rtol=1e-9)


def test_knee_reaction_model_needs_the_contact_meshes() -> None:
    pkg = _knee()
    pkg.meta["contact"] = {"meshes": []}
    with pytest.raises(ReadySimError, match="contact mesh"):
        knee_reaction_model(pkg, [], KNEE)


# ------------------------------------------------------------------------------ eTibia parts


def _csv(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "etibia.csv"
    p.write_text(text)
    return p


def test_read_etibia_reads_trials(tmp_path: Path) -> None:
    rows = "\n".join(f"{i},{i},{2 * i},{3 * i}" for i in range(5))
    p = _csv(tmp_path, "pct,DM_ngait_og9_F_medial,DM_ngait_og9_F_lateral,DM_ngait_og9_F_total\n" + rows + "\n")
    out = read_etibia(p)
    assert list(out) == ["og9"]
    np.testing.assert_allclose(out["og9"].lateral, 2 * np.arange(5))
    np.testing.assert_allclose(out["og9"].total, 3 * np.arange(5))


@pytest.mark.parametrize("text, match", [
    ("time,DM_ngait_og9_F_medial\n0,1\n1,2\n", "expected 'pct'"),
    ("pct,DM_ngait_og9_F_medial,DM_ngait_og9_F_total\n0,1,2\n1,2,3\n", "lacks column"),
    ("pct,DM_ngait_og9_F_medial,DM_ngait_og9_F_lateral,DM_ngait_og9_F_total\n0,1,2,3\n1,x,2,3\n", "not a number"),
    ("pct,DM_ngait_og9_F_medial,DM_ngait_og9_F_lateral,DM_ngait_og9_F_total\n0,1,2,3\n1,2,3\n", "cells"),
    ("pct,DM_ngait_og9_F_medial,DM_ngait_og9_F_lateral,DM_ngait_og9_F_total\n1,1,2,3\n0,1,2,3\n", "increase"),
    ("pct,DM_ngait_og9_force,DM_ngait_og9_F_lateral\n0,1,2\n1,2,3\n", "_F_medial"),
])
def test_read_etibia_bad_files(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(FormatError, match=match):
        read_etibia(_csv(tmp_path, text))


def test_read_etibia_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DataMissingError):
        read_etibia(tmp_path / "nope.csv")


def test_metrics_and_baseline() -> None:
    m = np.array([1.0, 2.0, 3.0, 4.0])
    fm = force_metrics(m + 0.5, m)
    assert fm["rmse"] == pytest.approx(0.5) and fm["bias"] == pytest.approx(0.5)
    assert fm["r2"] == pytest.approx(1 - 4 * 0.25 / 5.0)
    g = np.array([0.0, 1.0, 2.0, 3.0])
    a, b, rmse = grf_line_baseline(g, 0.3 + 1.7 * g)
    assert (a, b) == pytest.approx((0.3, 1.7)) and rmse == pytest.approx(0.0, abs=1e-12)
    pct = np.linspace(0, 100, 101)
    x = np.exp(-((pct - 15) / 5) ** 2) + 2 * np.exp(-((pct - 50) / 5) ** 2)
    assert peak_values(x, pct) == pytest.approx((1.0, 2.0), abs=1e-3)
    with pytest.raises(ReadySimError):
        force_metrics(np.zeros(3), np.zeros(4))


def _trial(name: str, pred: float, med: float, meas: float = 1000.0) -> EtibiaTrial:
    """A made-up trial: constant predicted total / medial and measured force (N; BW 1000 N)."""
    pct = np.linspace(0.0, 100.0, 101)
    one = np.ones(101)
    return EtibiaTrial(name=name, mode="deformable", cycle=(0.0, 1.0), pct=pct, body_weight_n=1000.0,
                       predicted={"total": pred * one, "medial": med * one, "lateral": (pred - med) * one},
                       measured={"total": meas * one, "medial": 0.5 * meas * one, "lateral": 0.5 * meas * one},
                       muscle_names=(), muscle_force=np.zeros((101, 0)), grf=np.zeros((101, 3)),
                       grf_vertical=np.zeros(101), frames=6, converged_fraction=1.0, seconds=0.0)


def test_choose_lateral_slack_takes_the_least_total_plus_medial() -> None:
    runs = {1.0: [_trial("og3", 600.0, 590.0), _trial("og4", 700.0, 650.0)],   # too little, medial
            0.9: [_trial("og3", 950.0, 500.0), _trial("og4", 1050.0, 520.0)],  # near
            0.8: [_trial("og3", 1400.0, 600.0), _trial("og4", 1500.0, 650.0)]}  # too much
    best, rows = choose_lateral_slack(runs)
    assert best == 0.9
    assert [r["lateral_slack"] for r in rows] == [1.0, 0.9, 0.8]
    assert rows[1]["total_rmse_bw"] == pytest.approx(np.sqrt((0.05**2 + 0.05**2) / 2))
    assert rows[0]["medial_rmse_bw"] == pytest.approx(np.sqrt((0.09**2 + 0.15**2) / 2))
    with pytest.raises(ReadySimError):
        choose_lateral_slack({})


def test_lateral_bundles_are_the_collateral_complex() -> None:
    from types import SimpleNamespace

    ligs = [{"name": n} for n in ("LCL1", "LCL10", "PFL3", "lPFL1", "ITB_r", "MCLd1", "pCAP2")]
    assert lateral_bundles(SimpleNamespace(meta={"ligaments": ligs}, path="p")) == ("LCL1", "LCL10", "PFL3")
    with pytest.raises(ModelError, match="no ligament bundle"):
        lateral_bundles(SimpleNamespace(meta={"ligaments": ligs[3:]}, path="p"))
    su = object()
    assert with_lateral_slack(su, 1.0) is su  # the model's own: nothing built


@pytest.mark.parametrize("options, match", [
    ({"lateral_slack": "tight"}, "lateral_slack"),
    ({"lateral_slack": "-0.9"}, "positive"),
    ({"trial_workers": "two"}, "trial_workers"),
    ({"trial_workers": "0"}, "trial_workers"),
])
def test_so_etibia_options_are_checked_before_any_work(options: dict, match: str) -> None:
    from readysim_mj.checks.registry import CheckContext, run_check

    with pytest.raises(ReadySimError, match=match):
        run_check("validate", "so-etibia", CheckContext(None, {"model": "DM", **options}))


def test_so_etibia_calibration_needs_the_calibration_trials() -> None:
    from readysim_mj.checks.registry import CheckContext, run_check

    with pytest.raises(ReadySimError, match="calibration trials"):
        run_check("validate", "so-etibia", CheckContext(None, {"lateral_slack": "calibrate"}, quick=True))


def test_real_etibia_file_and_cycle(shared_data: Path) -> None:
    root = shared_data / "grand_challenge_DM"
    meas = read_etibia(root / "etibia" / "DM_ngait_etibia_contact_force_N.csv")
    assert set(meas) == {"og3", "og4", "og5", "og6"}
    for m in meas.values():
        assert m.pct.shape == (101,) and m.pct[-1] == 100.0
        np.testing.assert_allclose(m.medial + m.lateral, m.total, atol=0.05 * np.max(m.total))
    base = root / "motion_analysis" / "DM_ngait_og3"
    t0, t1 = right_foot_cycle(f"{base}_grf.sto", f"{base}_external_loads.xml")
    assert 0.8 < t1 - t0 < 1.6


@pytest.mark.slow
def test_quick_check_reports_every_metric(shared_data: Path) -> None:
    from readysim_mj.checks.registry import CheckContext, run_check

    doc = run_check("validate", "so-etibia", CheckContext(shared_data, {"model": "DM"}, quick=True))
    m = doc["metrics"]
    for k in ("total_rmse_bw", "medial_rmse_bw", "lateral_rmse_bw", "total_r2", "medial_r2",
              "lateral_r2", "first_peak_err_bw", "second_peak_err_bw", "total_rmse_bw_og56",
              "medial_rmse_bw_og56", "total_rmse_bw_rigid", "baseline_grf_fit_total_rmse_bw",
              "baseline_grf_fit_medial_rmse_bw"):
        assert isinstance(m[k], float) and np.isfinite(m[k]), k
    assert 0.1 < m["baseline_grf_fit_total_rmse_bw"] < 0.6
    assert 0.0 < m["total_rmse_bw"] < 1.5
    assert set(doc["thresholds"]) == {"total_rmse_bw_og56", "medial_rmse_bw_og56"}


@pytest.mark.slow
def test_bench_frames_take_the_settled_knee(shared_data: Path, tmp_path: Path) -> None:
    """bench so's DM frames come from so-etibia's settled-knee IK: a knee, not markers pulling
    the secondary coordinates apart (free, they put knee_add near -22 deg, knee_rot near 46 deg)."""
    from readysim_mj.checks.so_checks import DM_TRIAL, _rigid_dm_ms, _stance_inputs
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim
    from readysim_mj.so import etibia

    root = shared_data / "grand_challenge_DM"
    pkg = convert_osim(root / "DM.osim", tmp_path / "DM",
                       ConvertOptions(cache_dir=tmp_path / "cache", visual_meshes=False))
    su = etibia.setup(shared_data, cache_dir=tmp_path, package=pkg)
    inp = _stance_inputs(pkg, root / f"{DM_TRIAL}_new.trc", root / f"{DM_TRIAL}_external_loads.xml",
                         "calcn_r", 3, 1, settled=su.table)
    names = [c["name"] for c in pkg.meta["coordinates"]]
    q = inp["kin"].q
    assert inp["kin"].n == 3
    for c, lim in (("knee_add_r", 0.2), ("knee_rot_r", 0.3), ("knee_tx_r", 0.02), ("knee_ty_r", 0.02),
                   ("knee_tz_r", 0.02)):
        assert np.all(np.abs(q[:, names.index(c)]) < lim), (c, q[:, names.index(c)])
    # so-etibia's rigid SO on the same frames (the bench's rigid_dm_* times)
    ms = _rigid_dm_ms(su, inp["kin"], inp["loads"])
    assert ms.shape == (3,) and np.all(np.isfinite(ms) & (ms > 0))
    # the reserves so-etibia gives its SO: weak on what the muscles cross, free elsewhere
    res = {r.name: r for r in etibia.setup_reserves(su)}
    assert res["knee_flex_r_reserve"].optimal_force == 1.0
    assert res["pelvis_tx_residual"].optimal_force == etibia.FREE_RESERVE_NM
