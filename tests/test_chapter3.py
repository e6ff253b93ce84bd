"""The chapter 3 experiment (readysim_mj.muscles.chapter3) and its check."""

from __future__ import annotations

import json
import warnings

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import FormatError, MissingFileError, ModelError
from readysim_mj.mjcf.package import ModelPackage
from readysim_mj.muscles.chapter3 import (
    Chapter3Result,
    chapter3_experiment,
    chapter3_metrics,
    chapter3_table,
    cli_chapter3,
    dissertation_values,
    muscle_label,
    write_chapter3_report,
)

K_AP = 40000.0  # N/m: anterior-posterior stiffness of the toy knee


def _leg_package() -> ModelPackage:
    """A planar seated leg (Y up, X anterior): hip hinge, knee hinge (flexion about -z) and a
    secondary anterior-posterior slide ``knee_tx_r`` (spring K_AP) in the tibia; an extensor
    (vaslat_r) wrapping in front of the knee, a flexor (semimem_r) from the pelvis wrapping
    behind it, a gastrocnemius (gasmed_r); Hill parameters put each fibre near optimal length
    at 60 deg."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0.0, 0.0, 0.0]
    w = spec.worldbody
    w.add_site(name="o_sm", pos=[-0.06, 0.02, 0.0])
    fem = w.add_body(name="femur_r")
    fem.add_joint(name="hip_flex_r", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], range=[-1.0, 2.5])
    g = fem.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, -0.35, 0], size=[0.02, 0, 0], mass=8)
    g.contype = g.conaffinity = 0
    fem.add_site(name="o_vl", pos=[0.04, -0.15, 0.0])
    fem.add_site(name="o_gm", pos=[-0.02, -0.36, 0.0])
    fem.add_site(name="front", pos=[0.06, -0.4, 0.0])
    fem.add_site(name="back", pos=[-0.06, -0.4, 0.0])
    cyl = fem.add_geom(name="condyles", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.025, 0.04, 0],
                       pos=[0, -0.4, 0])
    cyl.contype = cyl.conaffinity = 0
    tib = fem.add_body(name="tibia_r", pos=[0, -0.4, 0])
    tib.add_joint(name="knee_flex_r", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, -1], range=[-0.2, 2.6])
    j = tib.add_joint(name="knee_tx_r", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], range=[-0.05, 0.05])
    j.stiffness = [K_AP, 0.0, 0.0]
    g = tib.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, -0.02, 0, 0, -0.38, 0], size=[0.02, 0, 0], mass=3)
    g.contype = g.conaffinity = 0
    tib.add_site(name="i_vl", pos=[0.035, -0.07, 0.0])
    tib.add_site(name="i_sm", pos=[-0.03, -0.06, 0.0])
    tib.add_site(name="i_gm", pos=[-0.04, -0.36, 0.0])
    for name, o, side, i in (("vaslat_r", "o_vl", "front", "i_vl"), ("semimem_r", "o_sm", "back", "i_sm"),
                             ("gasmed_r", "o_gm", None, "i_gm")):
        t = spec.add_tendon(name=name)
        t.wrap_site(o)
        if side:
            t.wrap_geom("condyles", side)
        t.wrap_site(i)
    model = spec.compile()
    coords = [
        {"name": "hip_flex_r", "motion_type": "rotational", "range": [-1.0, 2.5], "default": 0.0, "role": "primary"},
        {"name": "knee_flex_r", "motion_type": "rotational", "range": [-0.2, 2.6], "default": 0.0, "role": "primary"},
        {"name": "knee_tx_r", "motion_type": "translational", "range": [-0.05, 0.05], "default": 0.0,
         "role": "secondary"},
    ]
    joints = [{"joint": c["name"], "coordinate": c["name"], "function": None} for c in coords]
    meta = {"name": "toy_leg", "coordinates": coords, "joints": joints, "muscles": []}
    pkg = ModelPackage(path=None, model=model, spec=spec, meta=meta)
    from readysim_mj.muscles.moment_arms import tendon_lengths

    names = ("vaslat_r", "semimem_r", "gasmed_r")
    L60 = tendon_lengths(pkg, {"hip_flex_r": np.radians(60), "knee_flex_r": np.radians(60)}, names)[0]
    lopt = 0.15
    for n, L, f0 in zip(names, L60, (3000.0, 1500.0, 800.0), strict=True):
        meta["muscles"].append({"name": n, "tendon": n, "actuator": n, "max_isometric_force": f0,
                                "optimal_fiber_length": lopt, "tendon_slack_length": float(L - lopt),
                                "pennation_angle_at_optimal": 0.0, "max_contraction_velocity": 10.0, "curves": {}})
    return pkg


@pytest.fixture(scope="module")
def leg() -> ModelPackage:
    return _leg_package()


@pytest.fixture(scope="module")
def result(leg) -> Chapter3Result:
    return chapter3_experiment(leg, (15.0, 60.0, 100.0), levels=2)


def test_experiment_shapes_and_physics(result):
    r = result
    assert r.muscle_names == ("vaslat_r", "semimem_r")
    assert r.groups == ("extensor", "flexor")
    for y in (r.ext_deformable, r.ext_prescribed, r.flex_deformable, r.flex_prescribed):
        assert y.shape == (3,) and np.all(y > 0)
    assert np.isfinite(r.ma_passive).all() and np.isfinite(r.ma_active).all()
    # signs: the extensor's moment arm is negative (extends), the flexor's positive
    assert np.all(r.ma_passive[:, 0] < 0) and np.all(r.ma_passive[:, 1] > 0)
    # the hamstring pulls the tibia back under maximal flexion: posterior AP translation
    assert np.all(r.tibia_ap_flex_mm < -0.1)
    # the passive state has no AP translation by construction; RMS change is that of active - passive
    j = 1
    np.testing.assert_allclose(r.ma_rms_change_mm[j],
                               np.sqrt(np.mean((r.ma_active[:, j] - r.ma_passive[:, j]) ** 2)) * 1000)
    assert r.ma_rms_change_mm[j] > 0.01
    assert r.ma_valid.all()  # every toy state converged: the filtered RMS is the plain one
    np.testing.assert_allclose(r.ma_rms_change_all_mm, r.ma_rms_change_mm)


def test_effective_moment_arm_equals_loaded_path_excursion(result):
    # reciprocity: for conservative forces, -d tau/dF (force perturbation, pose held) equals the
    # tendon excursion along the quasi-static path at fixed loads (the dynamometer's moment arm);
    # two independent computations. Passive: path from a 5 deg spline, so a looser match.
    np.testing.assert_allclose(result.ma_active, result.path_ma_active, atol=1e-3)
    np.testing.assert_allclose(result.ma_passive, result.path_ma_passive, atol=2e-3)
    # and deformation matters: the hamstring's active moment arm differs from its passive one
    assert np.max(np.abs(result.ma_active[:, 1] - result.ma_passive[:, 1])) > 0.005


def test_deformable_equals_prescribed_on_a_stiff_knee(leg):
    # with the AP spring 1000x stiffer, the deformable knee is the prescribed one: torques agree
    import copy

    stiff = copy.deepcopy(leg.model)
    stiff.jnt_stiffness[mujoco.mj_name2id(stiff, mujoco.mjtObj.mjOBJ_JOINT, "knee_tx_r")] = K_AP * 1000
    pkg = ModelPackage(path=None, model=stiff, spec=leg.spec, meta=leg.meta)
    r = chapter3_experiment(pkg, (30.0, 80.0), moment_arms=False)
    np.testing.assert_allclose(r.flex_deformable, r.flex_prescribed, rtol=0.01)
    np.testing.assert_allclose(r.ext_deformable, r.ext_prescribed, rtol=0.01)
    assert np.all(np.abs(r.tibia_ap_flex_mm) < 0.05)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = chapter3_metrics(r)  # no moment arms: NaN, no numpy warnings
    assert np.isnan(m["ham_ma_rms_change_mm"]) and abs(m["flex_torque_increase_pct"]) < 1.0


def test_metrics_and_report(result, tmp_path):
    m = chapter3_metrics(result)
    for k in ("quad_ma_rms_change_mm", "ham_ma_rms_change_mm", "flex_torque_increase_pct",
              "ext_torque_change_pct", "tibia_ap_peak_mm", "tibia_ap_peak_deg", "ext_torque_change_60deg_pct"):
        assert k in m and np.isfinite(m[k]), k
    assert m["tibia_ap_peak_mm"] == pytest.approx(float(np.min(result.tibia_ap_flex_mm)))
    assert m["tibia_ap_peak_deg"] in (15.0, 60.0, 100.0)
    top = float(np.max(result.flex_deformable))
    assert m["flex_torque_increase_pct"] == pytest.approx(100 * (top / np.max(result.flex_prescribed) - 1))
    paths = write_chapter3_report(result, tmp_path / "rep")
    text = paths["markdown"].read_text()
    assert "| ham_ma_rms_change_mm |" in text and "Table 3.2" in text
    data = json.loads(paths["json"].read_text())
    assert data["metrics"]["ham_ma_rms_change_mm"] == pytest.approx(m["ham_ma_rms_change_mm"])
    rows = np.loadtxt(paths["csv"], delimiter=",", skiprows=1)
    assert rows.shape[0] == 3
    np.testing.assert_allclose(rows[:, 3], result.flex_deformable, rtol=1e-5)
    assert paths["figure"].stat().st_size > 1000


def test_unconverged_states_are_no_result(result):
    """A deformable state that did not converge (its torque and AP translation garbage) is
    left out of the peaks, the changes and the AP peak."""
    import dataclasses

    conv = {k: np.asarray(v, bool).copy() for k, v in result.converged.items()}
    conv["flexion_deformable"][:] = True
    conv["flexion_deformable"][1] = False
    flex = np.asarray(result.flex_deformable, float).copy()
    flex[1] = 1e4
    ap = np.asarray(result.tibia_ap_flex_mm, float).copy()
    ap[1] = -500.0
    bad = dataclasses.replace(result, converged=conv, flex_deformable=flex, tibia_ap_flex_mm=ap)
    m = chapter3_metrics(bad)
    keep = [0, 2]
    assert m["flex_peak_deformable_nm"] == pytest.approx(float(np.max(flex[keep])))
    assert m["tibia_ap_peak_mm"] == pytest.approx(float(np.min(ap[keep])))
    assert m["converged_flexion_deformable"] == 2


def test_dissertation_values_cite_the_text():
    ref = dissertation_values()
    assert ref["ham_ma_rms_change_mm"]["value"] == pytest.approx(9.8)
    assert ref["quad_ma_rms_change_mm"]["value"] == pytest.approx(2.91)
    assert (ref["flex_torque_increase_pct"]["S1"], ref["flex_torque_increase_pct"]["S2"]) == (14.6, 17.9)
    assert ref["tibia_ap_peak_mm"]["S1"] == pytest.approx(-16.6)
    assert ref["ma_rms_change_mm_SM"]["S2"] == pytest.approx(10.43)
    assert "Chapter 3" in ref["ham_ma_rms_change_mm"]["where"]
    table = chapter3_table({"ham_ma_rms_change_mm": 7.25})
    assert "| ham_ma_rms_change_mm | 7.2 | 9.8 |" in table


def test_labels_and_bad_input(leg):
    assert [muscle_label(n) for n in ("recfem_r", "vasmed_r", "bflh_r", "bfsh_r", "semiten_r", "soleus_r")] == \
        ["RF", "VM", "BFL", "BFS", "ST", "soleus_r"]
    with pytest.raises(ModelError):
        chapter3_experiment(leg, [30.0])
    from readysim_mj.cli import build_parser

    p = build_parser()
    with pytest.raises(FormatError):
        cli_chapter3(p.parse_args(["muscles", "chapter3", "nowhere", "--angles", "10,x"]))
    with pytest.raises(MissingFileError):
        cli_chapter3(p.parse_args(["muscles", "chapter3", "nowhere", "--quick"]))


def test_check_is_registered():
    from readysim_mj.checks.registry import available_checks

    assert "chapter3" in available_checks("validate")


@pytest.mark.slow
def test_lenhart_chapter3_quick(shared_data):
    from readysim_mj.checks.chapter3_checks import lenhart_package

    pkg = lenhart_package(shared_data)
    r = chapter3_experiment(pkg, (15.0, 60.0, 90.0), levels=2)
    m = chapter3_metrics(r)
    assert m["ham_ma_rms_change_mm"] > m["quad_ma_rms_change_mm"]
    assert m["tibia_ap_peak_mm"] < 0


def test_multifibre_vasti_split(leg):
    from readysim_mj.muscles.dynamometer import muscle_groups
    from readysim_mj.muscles.moment_arms import tendon_lengths
    from readysim_mj.muscles.multifibre import FibreUnit, split_muscles, table31_units

    units = table31_units("vaslat")
    assert [u.suffix for u in units] == ["i", "s"]
    # Table 3.1: VLi 1551.4 N, VLs 1294.5 N; l_opt 129.4 / 99.4 mm
    assert units[0].force_fraction == pytest.approx(1551.4 / (1551.4 + 1294.5))
    assert units[0].lopt_ratio / units[1].lopt_ratio == pytest.approx(129.4 / 99.4)
    assert len(table31_units("vasmed")) == 3
    split = split_muscles(leg, {"vaslat_r": units})
    names = [m["name"] for m in split.meta["muscles"]]
    assert names == ["vaslat_i_r", "vaslat_s_r", "semimem_r", "gasmed_r"]
    assert [m["name"] for m in leg.meta["muscles"]][0] == "vaslat_r"  # original untouched
    by = {m["name"]: m for m in split.meta["muscles"]}
    parent = leg.meta["muscles"][0]
    assert sum(by[n]["max_isometric_force"] for n in ("vaslat_i_r", "vaslat_s_r")) == pytest.approx(
        parent["max_isometric_force"])
    for n in ("vaslat_i_r", "vaslat_s_r"):  # optimal musculotendon length kept
        assert by[n]["optimal_fiber_length"] + by[n]["tendon_slack_length"] == pytest.approx(
            parent["optimal_fiber_length"] + parent["tendon_slack_length"])
    pose = {"hip_flex_r": 1.0, "knee_flex_r": 0.7}
    L = tendon_lengths(split, pose, ["vaslat_i_r", "vaslat_s_r"])[0]
    np.testing.assert_allclose(L, tendon_lengths(leg, pose, ["vaslat_r"])[0, 0], atol=1e-12)  # same path
    assert muscle_groups(split) == {"vaslat_i_r": "extensor", "vaslat_s_r": "extensor", "semimem_r": "flexor",
                                    "gasmed_r": "gastrocnemius"}
    with pytest.raises(ModelError):
        split_muscles(leg, {"vaslat_r": (FibreUnit("a", 0.5, 1.0), FibreUnit("b", 0.6, 1.0))})
    with pytest.raises(ModelError):
        split_muscles(leg, {"nope_r": units})
