"""Inverse dynamics and rigid static optimization: small models with known answers."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import FormatError, ModelError
from readysim_mj.mjcf.package import ModelPackage
from readysim_mj.so import (
    ExternalLoadSet,
    Kinematics,
    Reserve,
    SOSettings,
    differentiate,
    inverse_dynamics,
    lowpass,
    map_state,
    prepare_kinematics,
    read_loads,
    read_reserve_actuators,
    so_model,
    solve_frame,
    static_optimization,
    write_so_result,
)

MASS, LEN, ICOM = 2.0, 0.5, 0.01


def _muscle(name: str, f0: float = 1000.0) -> dict:
    return {"name": name, "tendon": name, "type": "Millard2012EquilibriumMuscle",
            "max_isometric_force": f0, "optimal_fiber_length": 0.1,
            "tendon_slack_length": 0.2, "pennation_angle_at_optimal": 0.0,
            "max_contraction_velocity": 10.0, "curves": {}}


def _pendulum(muscles: bool = False) -> ModelPackage:
    """Hinge about z at the origin, a link hanging along -y (COM at LEN), gravity -y; with
    ``muscles`` a flexor and an extensor on spatial tendons from the ground to the link."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0, -9.81, 0]
    w = spec.worldbody
    b = w.add_body(name="link")
    b.add_joint(name="theta", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    b.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02], pos=[0, -LEN, 0])
    b.ipos = [0, -LEN, 0]
    b.mass = MASS
    b.inertia = [ICOM, ICOM, ICOM]
    b.explicitinertial = True
    meta_m = []
    if muscles:
        # flexor: ground site at +x above, link site below the pivot; extensor on -x
        for name, sx, lx in (("flexor", 0.05, 0.03), ("extensor", -0.05, -0.03)):
            w.add_site(name=f"{name}_o", pos=[sx, 0.3, 0])
            b.add_site(name=f"{name}_i", pos=[lx, -0.05, 0])
            t = spec.add_tendon(name=name)
            t.wrap_site(f"{name}_o")
            t.wrap_site(f"{name}_i")
            meta_m.append(_muscle(name))
    model = spec.compile()
    meta = {"coordinates": [{"name": "theta", "motion_type": "rotational", "default": 0.0,
                             "range": [-3, 3], "locked": False}],
            "joints": [{"joint": "theta", "coordinate": "theta", "function": None}],
            "muscles": meta_m}
    return ModelPackage(path=None, model=model, spec=spec, meta=meta)


def _kin(t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> Kinematics:
    return Kinematics(time=t, coordinates=("theta",), q=q[:, None], qdot=qd[:, None],
                      qddot=qdd[:, None])


# ---------------------------------------------------------------------------------- ID


def test_pendulum_inverse_dynamics_matches_analytic_torque() -> None:
    pkg = _pendulum()
    t = np.linspace(0, 1, 21)
    w, amp = 3.0, 0.6
    q, qd, qdd = amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)
    res = inverse_dynamics(pkg, _kin(t, q, qd, qdd))
    expected = (ICOM + MASS * LEN**2) * qdd + MASS * 9.81 * LEN * np.sin(q)
    np.testing.assert_allclose(res.generalized_forces[:, 0], expected, atol=1e-9)
    assert res.residual_names == ("theta",)  # the only joint is the root
    assert res.units == ("N m",)


def test_external_force_at_point_reduces_required_torque() -> None:
    pkg = _pendulum()
    t = np.array([0.0, 0.1])
    q = np.array([0.3, 0.3])
    z = np.zeros(2)
    F = np.zeros((2, 1, 3))
    F[:, 0] = [5.0, 0.0, 0.0]  # +x push at the tip, world frame
    P = np.zeros((2, 1, 3))
    tip = np.array([2 * LEN * math.sin(0.3), -2 * LEN * math.cos(0.3), 0.0])
    P[:, 0] = tip
    loads = ExternalLoadSet(time=t, names=("push",), bodies=("link",), force_frame=("ground",),
                            point_frame=("ground",), force=F, point=P, torque=np.zeros_like(F),
                            has_point=(True,))
    with_load = inverse_dynamics(pkg, _kin(t, q, z, z), loads).generalized_forces[:, 0]
    without = inverse_dynamics(pkg, _kin(t, q, z, z)).generalized_forces[:, 0]
    moment = np.cross(tip, F[0, 0])[2]  # torque the push applies about the pivot
    np.testing.assert_allclose(without - with_load, moment, atol=1e-9)
    assert without[0] == pytest.approx(MASS * 9.81 * LEN * math.sin(0.3), abs=1e-9)


# ---------------------------------------------------------------------------------- filters


def test_lowpass_keeps_slow_removes_fast_without_lag() -> None:
    dt = 0.01
    t = np.arange(0, 4, dt)
    slow, fast = np.sin(2 * np.pi * 1.0 * t), 0.5 * np.sin(2 * np.pi * 30.0 * t)
    y = lowpass(slow + fast, dt, 6.0, order=4)
    core = slice(50, -50)
    assert np.max(np.abs(y[core] - slow[core])) < 0.02  # no lag, 1 Hz passes, 30 Hz gone
    with pytest.raises(Exception, match="cut-off"):
        lowpass(slow, dt, 80.0)


def test_differentiate_spline_and_central() -> None:
    t = np.linspace(0, 2, 201)
    x = np.sin(3 * t)
    for method, tol in (("spline", 1e-6), ("central", 2e-2)):
        xd, xdd = differentiate(t, x, method)
        assert np.max(np.abs(xd[5:-5] - 3 * np.cos(3 * t[5:-5]))) < tol
        assert np.max(np.abs(xdd[5:-5] + 9 * np.sin(3 * t[5:-5]))) < 50 * tol


def _write_mot(path: Path, cols: list[str], data: np.ndarray, degrees: bool = True) -> Path:
    lines = ["Coordinates", "version=1", f"nRows={data.shape[0]}", f"nColumns={len(cols)}",
             f"inDegrees={'yes' if degrees else 'no'}", "endheader", "\t".join(cols)]
    lines += ["\t".join(repr(float(v)) for v in row) for row in data]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_prepare_kinematics_degrees_crop_and_step(tmp_path: Path) -> None:
    pkg = _pendulum()
    t = np.arange(0, 1.0001, 0.01)
    deg = 20 * np.sin(2 * np.pi * t)
    mot = _write_mot(tmp_path / "ik.mot", ["time", "theta"], np.c_[t, deg])
    kin = prepare_kinematics(mot, pkg.meta, cutoff_hz=None, time_range=(0.2, 0.6), step=2)
    assert kin.time[0] == pytest.approx(0.2) and kin.time[-1] == pytest.approx(0.6)
    assert kin.n == 21
    np.testing.assert_allclose(kin.q[:, 0], np.deg2rad(20 * np.sin(2 * np.pi * kin.time)),
                               atol=1e-12)
    np.testing.assert_allclose(kin.qdot[:, 0],
                               np.deg2rad(40 * np.pi * np.cos(2 * np.pi * kin.time)), rtol=1e-4,
                               atol=1e-4)


def test_motion_missing_a_coordinate_is_a_clear_error(tmp_path: Path) -> None:
    pkg = _pendulum()
    mot = _write_mot(tmp_path / "bad.mot", ["time", "other"], np.c_[np.arange(5.0), np.zeros(5)])
    with pytest.raises(FormatError, match="theta") as e:
        prepare_kinematics(mot, pkg.meta)
    assert "bad.mot" in str(e.value)


def _loads_files(tmp_path: Path, body: str) -> Path:
    xml = tmp_path / "grf.xml"
    xml.write_text(f"""<?xml version="1.0"?>
<OpenSimDocument Version="30000"><ExternalLoads name="x"><objects>
<ExternalForce name="right"><applied_to_body>{body}</applied_to_body>
<force_expressed_in_body>ground</force_expressed_in_body>
<point_expressed_in_body>ground</point_expressed_in_body>
<force_identifier>f_v</force_identifier><point_identifier>f_p</point_identifier>
<torque_identifier>t_</torque_identifier></ExternalForce>
</objects><groups/><datafile>grf.mot</datafile></ExternalLoads></OpenSimDocument>""")
    t = np.arange(0, 1.0001, 0.1)
    fy = np.where(t < 0.5, 100.0, 10.0)
    cols = ["time", "f_vx", "f_vy", "f_vz", "f_px", "f_py", "f_pz", "t_x", "t_y", "t_z"]
    data = np.c_[t, np.ones_like(t), fy, 0 * t, 0.1 + 0 * t, 0 * t, 0 * t, 0 * t, 2 + 0 * t, 0 * t]
    _write_mot(tmp_path / "grf.mot", cols, data, degrees=False)
    return xml


def test_loads_threshold_and_interpolation(tmp_path: Path) -> None:
    xml = _loads_files(tmp_path, "link")
    times = np.array([0.0, 0.25, 0.8])
    loads = read_loads(xml, times, ["link"], threshold_n=20.0)
    np.testing.assert_allclose(loads.force[:, 0, 1], [100.0, 100.0, 0.0])  # 10 N < 20 N: off
    np.testing.assert_allclose(loads.torque[:, 0, 1], [2.0, 2.0, 0.0])
    assert loads.bodies == ("link",)
    raw = read_loads(xml, times, ["link"], threshold_n=None)
    assert raw.force[2, 0, 1] == pytest.approx(10.0)


def test_loads_naming_an_absent_body_is_a_clear_error(tmp_path: Path) -> None:
    xml = _loads_files(tmp_path, "calcn_r")
    with pytest.raises(ModelError, match="calcn_r") as e:
        read_loads(xml, np.array([0.0]), ["link"])
    assert "grf.xml" in str(e.value)


# ---------------------------------------------------------------------------------- SO


def _analytic_inputs(pkg: ModelPackage, q: float):
    """FD moment arms and rigid-tendon F1 at q, independent of the SO code's assembly."""
    from readysim_mj.muscles.hill import hill_force, params_from_osim

    m, d = pkg.model, mujoco.MjData(pkg.model)

    def lengths(x: float) -> np.ndarray:
        d.qpos[0] = x
        mujoco.mj_fwdPosition(m, d)
        return d.ten_length.copy()

    h = 1e-6
    r = -(lengths(q + h) - lengths(q - h)) / (2 * h)
    from types import SimpleNamespace

    objs = [SimpleNamespace(params={}, **mm) for mm in pkg.meta["muscles"]]
    st = hill_force(params_from_osim(objs), lengths(q), 0.0, 1.0, tendon="rigid")
    return r, st.active_force * np.cos(st.pennation)


@pytest.mark.parametrize("p", [2.0, 3.0])
def test_two_antagonists_known_optimum(p: float) -> None:
    pkg = _pendulum(muscles=True)
    q0, tau = 0.2, 10.0
    r, F1 = _analytic_inputs(pkg, q0)
    assert r[0] > 0 > r[1]  # flexor and extensor
    reserve = (Reserve("theta_reserve", "coordinate", 1.0, coordinate="theta"),)
    som = so_model(pkg, reserve, SOSettings(exponent=p))
    qpos, qvel, _, J = map_state(som.idm, np.array([q0]), np.zeros(1))
    sol = solve_frame(som, qpos, qvel, J, np.array([tau]))
    c = r[0] * F1[0]
    if p == 2:  # a1 = lambda c / 2, x = lambda / 2, c a1 + x = tau
        a1, x = tau * c / (c * c + 1), tau / (c * c + 1)
    else:  # 3 a^2 = lambda c, 3 x^2 = lambda
        x = tau / (c**1.5 + 1)
        a1 = math.sqrt(c) * x
    assert sol.converged
    assert sol.activation[0] == pytest.approx(a1, rel=1e-4)
    assert sol.activation[1] == pytest.approx(0.0, abs=1e-6)  # the antagonist stays off
    assert sol.reserve_force[0] == pytest.approx(x, rel=1e-3, abs=1e-5)
    assert abs(sol.torque_residual[0]) < 1e-6
    assert sol.muscle_force[0] == pytest.approx(a1 * F1[0], rel=1e-4)


def test_qp_and_slsqp_agree_and_trial_outputs(tmp_path: Path) -> None:
    pkg = _pendulum(muscles=True)
    t = np.linspace(0, 0.5, 6)
    q = 0.1 + 0.2 * t
    kin = _kin(t, q, np.full_like(t, 0.2), np.zeros_like(t))
    idr = inverse_dynamics(pkg, kin)
    reserve = (Reserve("theta_reserve", "coordinate", 1.0, coordinate="theta"),)
    a = static_optimization(pkg, kin, idr, reserve, SOSettings(solver="qp"))
    b = static_optimization(pkg, kin, idr, reserve, SOSettings(solver="slsqp"))
    np.testing.assert_allclose(a.activation, b.activation, atol=1e-5)
    assert a.converged.all() and np.max(np.abs(a.torque_residual)) < 1e-6
    paths = write_so_result(a, tmp_path)
    txt = paths["activation"].read_text()
    assert "flexor" in txt and "theta_reserve" in txt
    assert '"converged_frames": 6' in paths["summary"].read_text()


def test_reserve_file_and_bad_reserve(tmp_path: Path) -> None:
    f = tmp_path / "res.xml"
    f.write_text("""<OpenSimDocument><ForceSet name="r"><objects>
<CoordinateActuator name="a"><coordinate>theta</coordinate><optimal_force>5</optimal_force>
</CoordinateActuator>
<PointActuator name="FX"><body>link</body><point>0 -0.1 0</point><direction>1 0 0</direction>
<force_is_global>true</force_is_global><optimal_force>2</optimal_force></PointActuator>
</objects></ForceSet></OpenSimDocument>""")
    res = read_reserve_actuators(f)
    assert [r.kind for r in res] == ["coordinate", "point"] and res[0].optimal_force == 5
    pkg = _pendulum(muscles=True)
    som = so_model(pkg, res)
    qpos, qvel, _, J = map_state(som.idm, np.array([0.0]), np.zeros(1))
    from readysim_mj.so.problem import frame_matrices

    G = frame_matrices(som, mujoco.MjData(som.idm.model), qpos, qvel, J)["G"]
    # FX: 2 N along +x at 0.1 m below the pivot -> moment (0,-0.1,0) x (2,0,0) = +0.2 about z
    np.testing.assert_allclose(G[0], [5.0, 0.2], atol=1e-12)
    with pytest.raises(ModelError, match="nothere"):
        so_model(pkg, (Reserve("bad", "coordinate", 1.0, coordinate="nothere"),))


# ---------------------------------------------------------------------------------- shared data


@pytest.mark.slow
@pytest.mark.opensim
def test_so_opensim_quick(shared_data: Path) -> None:
    pytest.importorskip("opensim")
    from readysim_mj.checks.registry import CheckContext
    from readysim_mj.checks.so_checks import validate_so_opensim

    res = validate_so_opensim(CheckContext(shared_data, quick=True))
    assert res.passed, res.metrics
    assert res.metrics["id_rmse_nm_vs_opensim_max"] < 0.05


def test_min_activation_bounds_the_antagonist_and_is_checked() -> None:
    """min_activation keeps the antagonist at the tone (0 without it), the agonist makes up its
    moment; a bound outside [0, 1) is a clear error; the checkpoint fingerprint of the settings
    leaves the new field out at 0 (runs written before it resume) and counts it otherwise."""
    from readysim_mj.errors import ReadySimError
    from readysim_mj.parallel import _digest

    pkg = _pendulum(muscles=True)
    q0, tau = 0.2, 10.0
    r, F1 = _analytic_inputs(pkg, q0)
    reserve = (Reserve("theta_reserve", "coordinate", 1.0, coordinate="theta"),)
    sols = {}
    for a_min in (0.0, 0.05):
        som = so_model(pkg, reserve, SOSettings(min_activation=a_min))
        qpos, qvel, _, J = map_state(som.idm, np.array([q0]), np.zeros(1))
        sols[a_min] = solve_frame(som, qpos, qvel, J, np.array([tau]))
    off, on = sols[0.0], sols[0.05]
    assert off.converged and on.converged
    assert off.activation[1] == pytest.approx(0.0, abs=1e-6)
    assert on.activation[1] == pytest.approx(0.05, abs=1e-6) and on.activation.min() >= 0.05 - 1e-9
    # the agonist (and reserve) carry the antagonist's extra moment: torque still balanced
    moment = float(r @ (on.activation * F1)) + float(on.reserve_force[0])
    assert moment == pytest.approx(tau, abs=1e-5) and on.activation[0] > off.activation[0]
    for bad in (-0.1, 1.0):
        with pytest.raises(ReadySimError, match="min_activation"):
            so_model(pkg, reserve, SOSettings(min_activation=bad))
    import dataclasses

    # SOSettings as it was before min_activation: the same fingerprint as today's at 0
    before = dataclasses.make_dataclass(
        "SOSettings", [(f.name, f.type, dataclasses.field(default=f.default))
                       for f in dataclasses.fields(SOSettings) if f.name != "min_activation"], frozen=True)
    assert _digest(before()) == _digest(SOSettings())
    assert _digest(before()) != _digest(SOSettings(min_activation=0.01))


def _osim_muscles(tmp_path: Path, muscles: list[tuple[str, str]]) -> Path:
    """An .osim holding only muscles (kind, extra properties), each a two-point path on ground."""
    pts = ("<PathPoint name='a'><socket_parent_frame>/ground</socket_parent_frame><location>0 0 0"
           "</location></PathPoint><PathPoint name='b'><socket_parent_frame>/ground"
           "</socket_parent_frame><location>0 0.1 0</location></PathPoint>")
    body = "".join(f"<{kind} name='m{i}'>{props}<GeometryPath name='geometrypath'><PathPointSet>"
                   f"<objects>{pts}</objects></PathPointSet></GeometryPath></{kind}>"
                   for i, (kind, props) in enumerate(muscles))
    p = tmp_path / "muscles.osim"
    p.write_text("<?xml version='1.0' encoding='UTF-8' ?><OpenSimDocument Version='40000'>"
                 f"<Model name='t'><ForceSet name='forceset'><objects>{body}</objects></ForceSet>"
                 "</Model></OpenSimDocument>")
    return p


def test_declared_activation_floor_reads_the_model(tmp_path: Path) -> None:
    from readysim_mj.errors import ModelError
    from readysim_mj.so import declared_activation_floor

    # per muscle the larger of min_control and minimum_activation, the smallest over muscles
    p = _osim_muscles(tmp_path, [
        ("Millard2012EquilibriumMuscle", "<minimum_activation>0.02</minimum_activation>"),
        ("Thelen2003Muscle", "<min_control>0.05</min_control><minimum_activation>0.01</minimum_activation>")])
    assert declared_activation_floor(p) == pytest.approx(0.02)
    p = _osim_muscles(tmp_path, [
        ("Millard2012EquilibriumMuscle", "<minimum_activation>0.02</minimum_activation>"),
        ("Millard2012EquilibriumMuscle", "")])
    assert declared_activation_floor(p) == pytest.approx(0.01)  # OpenSim's default
    p = _osim_muscles(tmp_path, [
        ("Millard2012EquilibriumMuscle", "<minimum_activation>0.02</minimum_activation>"),
        ("DeGrooteFregly2016Muscle", "")])
    assert declared_activation_floor(p) == 0.0  # a muscle type with no activation floor
    p = _osim_muscles(tmp_path, [])
    with pytest.raises(ModelError, match="no muscles"):
        declared_activation_floor(p)
