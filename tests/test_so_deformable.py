"""Deformable-mode static optimization: a secondary coordinate solved with the activations."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from readysim_mj.errors import ModelError, ReadySimError
from readysim_mj.mjcf.package import ModelPackage
from readysim_mj.so import (
    Kinematics,
    SOResult,
    SOSettings,
    contact_pair_roles,
    deformable_model,
    inverse_dynamics,
    solve_frame_deformable,
    static_optimization,
    write_so_result,
)

K_SPRING = 2.0e4  # N/m
LEN = 0.4
MASS = 3.0


def _muscle(name: str, f0: float = 1000.0) -> dict:
    return {"name": name, "tendon": name, "type": "Millard2012EquilibriumMuscle",
            "max_isometric_force": f0, "optimal_fiber_length": 0.1,
            "tendon_slack_length": 0.32, "pennation_angle_at_optimal": 0.0,
            "max_contraction_velocity": 10.0, "curves": {}}


def _slider_pendulum(root: bool = False) -> ModelPackage:
    """A link on a hinge (primary theta), a small body on it sliding along the link's x axis
    on a spring (secondary s), and two muscles from the ground to that body. root: the ground
    is itself a body on a hinge (primary 'root', first) that carries the muscles' origins, so
    no muscle crosses it (as the pelvis free joint)."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.gravity = [0, -9.81, 0]
    w = spec.worldbody
    if root:
        w = w.add_body(name="base", pos=[0.05, 0.0, 0.0])
        w.add_joint(name="root", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], pos=[-0.05, 0, 0])
        w.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02])
        w.mass = 2.0
        w.inertia = [0.02, 0.02, 0.02]
        w.explicitinertial = True
    link = w.add_body(name="link")
    link.add_joint(name="theta", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    link.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02], pos=[0, -LEN, 0])
    link.ipos = [0, -LEN, 0]
    link.mass = MASS
    link.inertia = [0.05, 0.05, 0.05]
    link.explicitinertial = True
    sl = link.add_body(name="slider", pos=[0, -0.1, 0])
    sl.add_joint(name="s", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], stiffness=K_SPRING)
    sl.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01])
    sl.mass = 0.05
    sl.inertia = [1e-4, 1e-4, 1e-4]
    sl.explicitinertial = True
    meta_m = []
    for name, sx in (("flexor", 0.06), ("extensor", -0.06)):
        w.add_site(name=f"{name}_o", pos=[sx, 0.3, 0])
        sl.add_site(name=f"{name}_i", pos=[0.0, -0.02, 0])
        t = spec.add_tendon(name=name)
        t.wrap_site(f"{name}_o")
        t.wrap_site(f"{name}_i")
        meta_m.append(_muscle(name))
    model = spec.compile()
    rc = [{"name": "root", "motion_type": "rotational", "default": 0.0, "range": [-3, 3],
           "locked": False, "role": "primary"}] if root else []
    rj = [{"joint": "root", "coordinate": "root", "function": None}] if root else []
    meta = {"coordinates": [*rc,
        {"name": "theta", "motion_type": "rotational", "default": 0.0, "range": [-3, 3],
         "locked": False, "role": "primary"},
        {"name": "s", "motion_type": "translational", "default": 0.0, "range": [-0.05, 0.05],
         "locked": False, "role": "secondary"}],
        "joints": [*rj, {"joint": "theta", "coordinate": "theta", "function": None},
                   {"joint": "s", "coordinate": "s", "function": None}],
        "muscles": meta_m, "provenance": {"total_mass_kg": 5.05 if root else 3.05}}
    return ModelPackage(path=None, model=model, spec=spec, meta=meta)


def _kin(n: int = 4) -> Kinematics:
    t = np.linspace(0.0, 0.3, n)
    q = np.column_stack([0.3 + 0.5 * t, np.zeros(n)])
    qd = np.column_stack([np.full(n, 0.5), np.zeros(n)])
    return Kinematics(time=t, coordinates=("theta", "s"), q=q, qdot=qd, qddot=np.zeros_like(q))


def _tendon_dir_x(pkg: ModelPackage, q: np.ndarray) -> np.ndarray:
    """dL/ds of each muscle at q (the tension's pull on the slider along x is -F dL/ds)."""
    d = mujoco.MjData(pkg.model)
    d.qpos[:] = q
    mujoco.mj_forward(pkg.model, d)
    from readysim_mj.knee.ligaments import tendon_jacobian

    return tendon_jacobian(pkg.model, d)[:, 1]


def test_deformable_frame_balances_the_secondary_spring() -> None:
    pkg = _slider_pendulum()
    kin = _kin(3)
    idr = inverse_dynamics(pkg, kin)
    so = static_optimization(pkg, kin, idr, SOSettings(mode="deformable"))
    assert so.mode == "deformable" and so.secondary_names == ("s",)
    assert so.converged.all(), so.status
    # muscles hold the pendulum: the primary residual vanishes, reserves stay small
    assert np.max(np.abs(so.torque_residual[:, 0])) <= 1.0
    assert np.max(np.abs(so.muscle_force)) > 10.0
    # the slider deflects until the spring balances the tensions' pull along x (gravity on
    # the 50 g slider along x is m g sin(theta))
    for i in range(kin.n):
        q = np.array([kin.q[i, 0], so.secondary[i, 0]])
        dl = _tendon_dir_x(pkg, q)
        pull = -float(dl @ so.muscle_force[i])
        grav = -0.05 * 9.81 * np.sin(kin.q[i, 0])
        assert abs(so.secondary[i, 0]) > 1e-5
        assert K_SPRING * so.secondary[i, 0] == pytest.approx(-(pull + grav) * -1.0, abs=0.15)
    assert np.max(np.abs(so.secondary_residual)) <= SOSettings().eq_tol_force
    # no contact pairs and no ligaments: the knee loads are NaN, the frames report iterations
    assert np.isnan(so.tf_total_n).all() and so.ligament_force.shape == (3, 0)
    assert (so.iterations >= 1).all()


def test_deformable_differs_from_rigid_and_rigid_fills_nan() -> None:
    pkg = _slider_pendulum()
    kin = _kin(3)
    idr = inverse_dynamics(pkg, kin)
    rigid = static_optimization(pkg, kin, idr, SOSettings())
    assert rigid.mode == "rigid" and np.isnan(rigid.tf_total_n).all()
    assert rigid.tf_cop.shape == (3, 3) and np.isnan(rigid.tf_total_bw).all()
    np.testing.assert_array_equal(rigid.secondary[:, 0], kin.q[:, 1])
    deform = static_optimization(pkg, kin, idr, SOSettings(mode="deformable"))
    assert not np.allclose(deform.secondary, rigid.secondary)
    # the same call, positionally and by keyword, gives the same rigid numbers
    again = static_optimization(pkg, kin, idr, None, SOSettings())
    np.testing.assert_array_equal(again.activation, rigid.activation)


def test_warm_start_from_previous_frame_is_deterministic() -> None:
    pkg = _slider_pendulum()
    kin = _kin(2)
    idr = inverse_dynamics(pkg, kin)
    dm = deformable_model(pkg, None, SOSettings(mode="deformable"))
    a = solve_frame_deformable(dm, kin.q[0], kin.qdot[0], idr.generalized_forces[0])
    b1 = solve_frame_deformable(dm, kin.q[1], kin.qdot[1], idr.generalized_forces[1], a)
    b2 = solve_frame_deformable(dm, kin.q[1], kin.qdot[1], idr.generalized_forces[1], a)
    for k in ("activation", "secondary", "torque_residual"):
        np.testing.assert_array_equal(b1[k], b2[k])
    assert bool(b1["converged"]) and int(b1["iterations"]) <= int(a["iterations"]) + 5


def test_writer_writes_knee_tables_and_summary(tmp_path: Path) -> None:
    pkg = _slider_pendulum()
    kin = _kin(2)
    idr = inverse_dynamics(pkg, kin)
    so = static_optimization(pkg, kin, idr, SOSettings(mode="deformable"))
    paths = write_so_result(so, tmp_path, "x")
    for k in ("secondary", "ligaments", "knee", "summary", "activation"):
        assert paths[k].is_file()
    head = paths["knee"].read_text().splitlines()[0].split(",")
    assert {"tf_total_n", "tf_medial_bw", "pf_total_n", "secondary_residual_s"} <= set(head)
    doc = json.loads(paths["summary"].read_text())
    assert doc["mode"] == "deformable" and doc["converged_fraction"] == 1.0
    assert doc["tf_peak_n"] is None  # no contact in this model: no number, not NaN


def test_errors_are_clear() -> None:
    pkg = _slider_pendulum()
    kin = _kin(2)
    idr = inverse_dynamics(pkg, kin)
    with pytest.raises(ReadySimError, match="mode"):
        static_optimization(pkg, kin, idr, SOSettings(mode="elastic"))
    with pytest.raises(ReadySimError, match="serially"):
        static_optimization(pkg, kin, idr, SOSettings(mode="deformable", executor="process"))
    meta = dict(pkg.meta)
    meta["coordinates"] = [dict(c, role="primary") for c in pkg.meta["coordinates"]]
    flat = ModelPackage(path=None, model=pkg.model, spec=pkg.spec, meta=meta)
    with pytest.raises(ModelError, match="secondary"):
        static_optimization(flat, kin, idr, SOSettings(mode="deformable"))


def test_contact_pair_roles() -> None:
    lenhart = {"contact": {"pairs": [{"name": "tf_contact", "target": "femur_cartilage",
                                      "casting": "tibia_cartilage"},
                                     {"name": "pf_contact", "target": "femur_cartilage",
                                      "casting": "patella_cartilage"}]}}
    dm = {"contact": {"pairs": [{"name": "pf_contact", "target": "femur_implant",
                                 "casting": "patella_implant"},
                                {"name": "knee_contact", "target": "femur_implant",
                                 "casting": "tibia_implant"}]}}
    assert contact_pair_roles(lenhart) == ("tf_contact", "pf_contact")
    assert contact_pair_roles(dm) == ("knee_contact", "pf_contact")
    assert contact_pair_roles({}) == ("", "")
    from readysim_mj.mjcf.default_model import load_default

    tf, pf = contact_pair_roles(load_default().meta)  # one pair per compartment: all of them
    assert set(tf.split(",")) == {"tf_medial", "tf_lateral"}
    assert {"pf_medial", "pf_lateral"} <= set(pf.split(","))


def test_result_defaults_are_nan_shaped() -> None:
    n = 3
    r = SOResult(time=np.arange(n, dtype=float), muscle_names=("m",), reserve_names=(),
                 coordinates=("q",), activation=np.zeros((n, 1)), muscle_force=np.zeros((n, 1)),
                 reserve_control=np.zeros((n, 0)), reserve_force=np.zeros((n, 0)),
                 torque_residual=np.zeros((n, 1)), cost=np.zeros(n), converged=np.ones(n, bool),
                 frame_time_s=np.zeros(n), ligament_names=("a", "b"), body_weight_n=600.0)
    assert r.ligament_force.shape == (n, 2) and np.isnan(r.ligament_force).all()
    assert r.pf_cop.shape == (n, 3) and r.iterations.dtype.kind == "i"
    r2 = SOResult(**{**r.__dict__, "tf_total_n": np.array([600.0, 1200.0, 0.0])})
    np.testing.assert_allclose(r2.tf_total_bw, [1.0, 2.0, 0.0])


@pytest.mark.slow
def test_so_healthy_quick(shared_data: Path) -> None:
    from readysim_mj.checks.registry import CheckContext
    from readysim_mj.checks.so_checks import validate_so_healthy

    res = validate_so_healthy(CheckContext(data_dir=shared_data, quick=True))
    m = res.metrics
    assert m["frames"] == 4
    assert 1.0 < m["tf_median_bw_all_frames"] < 8.0 and m["pf_peak_bw_all_frames"] >= 0.0
    assert m["ligament_total_peak_n"] > 0.0
    # the activation floor lenhart2015.osim declares, with which every frame converges
    assert m["min_activation"] == pytest.approx(0.01) and m["converged_fraction"] == 1.0
    assert m["primary_residual_max"] <= 1.0 and m["secondary_residual_max"] <= 0.1


@pytest.mark.slow
def test_so_healthy_chapter4_protocol_quick(shared_data: Path) -> None:
    """protocol=ch4: time points from contralateral toe-off to heel strike, stress cubed."""
    from readysim_mj.checks.registry import CheckContext
    from readysim_mj.checks.so_checks import validate_so_healthy

    res = validate_so_healthy(CheckContext(data_dir=shared_data, options={"protocol": "ch4"}, quick=True))
    m, rows = res.metrics, res.tables["frames"]
    assert m["variant"] == "ch4" and m["frames"] == 3
    assert rows[0]["time"] == pytest.approx(m["cto_s"], abs=0.006)
    assert rows[-1]["time"] == pytest.approx(m["chs_s"], abs=0.006)


def test_methods_agree_and_bad_method_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    """The 'equilibrate' alternation, the 'reduced' SLSQP, the default 'polished' (the two in
    turn), the 'trust' SQP and the plain SQP find the same frame on the slider pendulum once the trust method's primary band is narrow; with its
    default band (half residual_tol) it meets the band and costs no more than the exact-row
    SQP (the band relaxes the rows); an unknown method is a clear error."""
    import readysim_mj.so.deformable as deformable

    pkg = _slider_pendulum()
    kin = _kin(2)
    idr = inverse_dynamics(pkg, kin)
    st = SOSettings(mode="deformable")
    dm = deformable_model(pkg, None, st)
    args = (dm, kin.q[1], kin.qdot[1], idr.generalized_forces[1])
    b = solve_frame_deformable(*args, method="sqp")
    c = solve_frame_deformable(*args, method="equilibrate")
    assert bool(b["converged"]) and bool(c["converged"]), (b["status"], c["status"])
    r = solve_frame_deformable(*args, method="reduced")
    e = solve_frame_deformable(*args)  # default: polished
    assert bool(r["converged"]) and bool(e["converged"]), (r["status"], e["status"])
    d = solve_frame_deformable(*args, method="trust")  # band 0.5 x residual_tol
    assert bool(d["converged"]), d["status"]
    prim = [j for j, n in enumerate(dm.som.idm.coordinates) if n not in dm.secondary_names]
    assert float(np.max(np.abs(d["torque_residual"][prim]))) <= (
        deformable.BAND_FRACTION * st.residual_tol + 0.05)
    assert float(d["cost"]) <= float(b["cost"]) + 1e-9
    monkeypatch.setattr(deformable, "BAND_FRACTION", 0.002)
    a = solve_frame_deformable(*args, method="trust")
    assert bool(a["converged"]), a["status"]
    assert float(np.max(np.abs(a["secondary_residual"]))) <= st.eq_tol_force
    for other in (b, c, r, e):
        np.testing.assert_allclose(a["secondary"], other["secondary"], atol=2e-4)
        np.testing.assert_allclose(a["muscle_force"], other["muscle_force"], rtol=0.05, atol=1.0)
    with pytest.raises(ReadySimError, match="method"):
        solve_frame_deformable(*args, method="newton")


def test_condense_eliminates_the_secondary_rows() -> None:
    """The condensed primary rows hold exactly when the full rows hold with the secondary step
    the secondary rows give: (A_p,x - M A_s,x) z - (b_p - M b_s) = A_p,x z + A_p,dq dq - b_p
    for dq = K_ss^-1 (b_s - A_s,x z), for any z; and a column acting on the secondary rows
    only (a quadriceps on a free patella) gets a primary entry through K (its effective moment
    arm), none without the coupling."""
    from readysim_mj.so.deformable import _condense

    rng = np.random.default_rng(3)
    nx, ns, n_prim = 5, 3, 2
    A = np.zeros((n_prim + ns, nx + 2 * ns))
    A[:, :nx] = rng.normal(size=(n_prim + ns, nx))
    A[:n_prim, 0] = 0.0  # column 0 acts on the secondary rows only
    Kss = rng.normal(size=(ns, ns)) + 4.0 * np.eye(ns)
    A[n_prim:, nx:nx + ns] = Kss
    A[:n_prim, nx:nx + ns] = rng.normal(size=(n_prim, ns))
    A[n_prim:, nx + ns:] = np.eye(ns)  # slacks: dropped by the elimination
    b = rng.normal(size=n_prim + ns)
    Ac, bc = _condense(A, b, nx, n_prim)
    for _ in range(3):
        z = rng.normal(size=nx)
        dq = np.linalg.solve(Kss, b[n_prim:] - A[n_prim:, :nx] @ z)
        full = A[:n_prim, :nx] @ z + A[:n_prim, nx:nx + ns] @ dq - b[:n_prim]
        np.testing.assert_allclose(Ac @ z - bc, full, atol=1e-10)
    assert np.all(np.abs(Ac[:, 0]) > 1e-6)
    A[:n_prim, nx:nx + ns] = 0.0
    assert np.all(np.abs(_condense(A, b, nx, n_prim)[0][:, 0]) < 1e-12)


def test_free_rows_are_pinned_by_their_reserves_not_levers(monkeypatch: pytest.MonkeyPatch) -> None:
    """A primary coordinate no muscle crosses (the root hinge carrying the muscles' origins,
    as the pelvis) leaves the optimisation: its reserve balances its row at the solution,
    whatever that reserve's weight, and the muscles are the same with a weight of 1 or 1e4;
    kept in the optimisation, a heavy weight makes the root's gravity moment (it moves with
    the slider) a lever on the activations."""
    import readysim_mj.so.deformable as deformable
    from readysim_mj.so.problem import Reserve

    pkg = _slider_pendulum(root=True)
    t = np.linspace(0.0, 0.1, 2)
    q = np.column_stack([np.full(2, 0.4), 0.3 + 0.5 * t, np.zeros(2)])
    qd = np.column_stack([np.zeros(2), np.full(2, 0.5), np.zeros(2)])
    kin = Kinematics(time=t, coordinates=("root", "theta", "s"), q=q, qdot=qd,
                     qddot=np.zeros_like(q))
    idr = inverse_dynamics(pkg, kin)
    st = SOSettings(mode="deformable")

    def solve(weight: float) -> tuple[dict, object]:
        res = (Reserve("root_reserve", "coordinate", 1.0, coordinate="root", weight=weight),
               Reserve("theta_reserve", "coordinate", 1.0, coordinate="theta"))
        dm = deformable_model(pkg, res, st)
        return solve_frame_deformable(dm, kin.q[1], kin.qdot[1], idr.generalized_forces[1]), dm

    light, dm = solve(1.0)
    rows, cols = deformable._free_rows(dm, kin.q[1], kin.qdot[1], mujoco.MjData(dm.som.idm.model))
    assert rows.tolist() == [dm.som.idm.coordinates.index("root")] and cols.tolist() == [0]
    # a torque on the link against the ground reaches the root row too: the root then stays
    # in the optimisation (its balance shares that reserve with a muscle-crossed row)
    shared = deformable_model(pkg, (
        Reserve("root_reserve", "coordinate", 1.0, coordinate="root"),
        Reserve("link_torque", "torque", 1.0, body="link", direction=(0.0, 0.0, 1.0))), st)
    got = deformable._free_rows(shared, kin.q[1], kin.qdot[1], mujoco.MjData(shared.som.idm.model))
    assert got[0].size == 0 and got[1].size == 0
    heavy, _ = solve(1e4)
    for r in (light, heavy):
        assert bool(r["converged"]), r["status"]
        assert abs(float(r["torque_residual"][rows[0]])) <= st.residual_tol
        assert abs(float(r["reserve_force"][0])) > 1.0  # it carries the root's moment
    # the pinned reserve is the root's own moment at the solution: the rigid inverse dynamics
    # at the settled slider (no muscle moves the root; the slider's inertia terms differ by
    # far less than the tolerance)
    at = Kinematics(time=t[1:], coordinates=kin.coordinates,
                    q=np.array([[kin.q[1, 0], kin.q[1, 1], float(light["secondary"][0])]]),
                    qdot=kin.qdot[1:], qddot=kin.qddot[1:])
    root_id = float(inverse_dynamics(pkg, at).generalized_forces[0, rows[0]])
    assert float(light["reserve_force"][0]) == pytest.approx(root_id, abs=2e-3)
    np.testing.assert_allclose(heavy["activation"], light["activation"], atol=1e-6)
    np.testing.assert_allclose(heavy["secondary"], light["secondary"], atol=1e-9)
    assert float(heavy["cost"]) > float(light["cost"])  # the pinned reserve's share counts
    monkeypatch.setattr(deformable, "_free_rows", lambda *a: (np.zeros(0, int), np.zeros(0, int)))
    lever, _ = solve(1e4)
    assert float(np.max(np.abs(lever["activation"] - light["activation"]))) > 1e-3


def test_reserve_lean_counts_muscle_crossed_coordinates_only() -> None:
    """The lean that triggers the cold start: reserves on primary coordinates some muscle
    crosses; a residual on a coordinate no muscle crosses (the pelvis) does not count."""
    from readysim_mj.so.deformable import _reserve_lean

    G = np.diag([1.0, 2.0, 1.0])  # one reserve per coordinate, the second of optimal force 2
    D = np.array([[0.0, 0.04, 0.0], [0.0, 0.0, 0.0]])  # two muscles, one crossing coordinate 1
    S = {"mats": {"G": G}, "D": D}
    x = np.array([0.3, 0.1, 50.0, 4.0, 80.0])  # two activations, then the reserve controls
    prim = np.array([0, 1, 2])
    assert _reserve_lean(S, x, 2, prim) == pytest.approx(8.0)
    assert _reserve_lean(S, x, 2, np.array([0, 2])) == 0.0


def test_frame_work_budget_stops_a_frame_and_says_so() -> None:
    """A zero work budget stops the alternation after its first linearisation; the frame is
    flagged (never reported converged unless that one linearisation converged) with the reason.
    A budget counted in model evaluations cuts a frame at the same iterate every time."""
    from dataclasses import replace

    from readysim_mj import work

    pkg = _slider_pendulum()
    kin = _kin(2)
    idr = inverse_dynamics(pkg, kin)
    full = deformable_model(pkg, None, SOSettings(mode="deformable"))
    w0 = work.now()
    a = solve_frame_deformable(full, kin.q[1], kin.qdot[1], idr.generalized_forces[1])
    assert int(a["evaluations"]) == work.now() - w0 > 0
    dm = deformable_model(pkg, None, SOSettings(mode="deformable", frame_work_limit=0))
    b = solve_frame_deformable(dm, kin.q[1], kin.qdot[1], idr.generalized_forces[1])
    assert int(b["iterations"]) <= 1
    if int(a["iterations"]) > 1:
        assert not bool(b["converged"])
        assert "work budget" in str(b["status"]) or str(b["status"]).startswith("equilibrium met")
    half = deformable_model(pkg, None, SOSettings(mode="deformable",
                                                  frame_work_limit=int(a["evaluations"]) // 2))
    c1, c2 = (solve_frame_deformable(half, kin.q[1], kin.qdot[1], idr.generalized_forces[1])
              for _ in range(2))
    for k in ("activation", "secondary", "iterations", "evaluations", "status"):
        assert np.array_equal(c1[k], c2[k]), k
    assert replace(SOSettings(), frame_work_limit=None).frame_work_limit is None


def test_saved_settings_of_the_cpu_budget_still_load() -> None:
    """A result saved with the retired CPU budget (frame_cpu_limit_s) loads; a key no version
    had is a FormatError that names the file."""
    from dataclasses import asdict

    from readysim_mj.errors import FormatError

    old = {**asdict(SOSettings(mode="deformable")), "frame_cpu_limit_s": 75.0}
    old.pop("frame_work_limit")
    st = SOSettings.from_saved(old, "run/so.npz")
    assert st.mode == "deformable" and st.frame_work_limit == SOSettings().frame_work_limit
    with pytest.raises(FormatError, match="frame_cpu_limt_s") as e:
        SOSettings.from_saved({**old, "frame_cpu_limt_s": 1.0}, "run/so.npz")
    assert "run/so.npz" in str(e.value)


def test_two_starts_keeps_the_better_result(monkeypatch: pytest.MonkeyPatch) -> None:
    """With TWO_STARTS a warm-started frame also runs from the cold start and keeps the better
    of the two (converged before unconverged, then the lower cost): never worse than warm."""
    import readysim_mj.so.deformable as deformable

    pkg = _slider_pendulum()
    kin = _kin(3)
    idr = inverse_dynamics(pkg, kin)
    dm = deformable_model(pkg, None, SOSettings(mode="deformable"))
    first = solve_frame_deformable(dm, kin.q[1], kin.qdot[1], idr.generalized_forces[1])
    args = (dm, kin.q[2], kin.qdot[2], idr.generalized_forces[2], first)
    monkeypatch.setattr(deformable, "TWO_STARTS", False)
    warm = solve_frame_deformable(*args)
    monkeypatch.setattr(deformable, "TWO_STARTS", True)
    both = solve_frame_deformable(*args)
    assert bool(warm["converged"]) and bool(both["converged"]), (warm["status"], both["status"])
    assert float(both["cost"]) <= float(warm["cost"]) + 1e-9
    np.testing.assert_allclose(both["muscle_force"], warm["muscle_force"], rtol=0.05, atol=1.0)


@pytest.mark.parametrize("solver,p", [("qp", 2.0), ("slsqp", 2.0), ("slsqp", 3.0)])
def test_solve_qp_band_relaxes_rows_to_their_band(solver: str, p: float) -> None:
    """min sum z^p with z1 + z2 = 1 inside a band of 0.2 meets the row at its lower edge
    (z = 0.4, 0.4), the exact row (no band) at z = 0.5, 0.5: for DAQP and SLSQP alike."""
    from types import SimpleNamespace

    from readysim_mj.so.problem import solve_qp

    som = SimpleNamespace(settings=SOSettings(exponent=p, solver=solver))
    A, b = np.array([[1.0, 1.0]]), np.array([1.0])
    s, o = np.ones(2), np.zeros(2)
    lo, hi = np.zeros(2), np.ones(2)
    z, ok, _, _ = solve_qp(som, A, b, s, o, lo, hi, np.zeros(2), np.array([0.2]))
    assert ok
    np.testing.assert_allclose(z, [0.4, 0.4], atol=1e-5)
    z, ok, _, _ = solve_qp(som, A, b, s, o, lo, hi, np.zeros(2))
    assert ok
    np.testing.assert_allclose(z, [0.5, 0.5], atol=1e-5)


def test_backward_passes_retry_unconverged_frames_from_their_successor() -> None:
    """Unconverged frames before a converged one are solved again warm from it, pass after
    pass backwards; the better result is kept, each frame is retried once, and a frame
    whose retry is worse keeps its own result."""
    from readysim_mj.so.deformable import _backward

    def res(ok: bool, cost: float, tag: float) -> dict:
        return {"converged": np.bool_(ok), "cost": np.float64(cost), "status": np.array(
                "converged" if ok else "work budget"), "secondary": np.array([tag]),
                "activation": np.array([tag]), "reserve_control": np.zeros(1),
                "muscle_force": np.zeros(1)}

    frames = [{"q": np.array([float(i)])} for i in range(6)]
    results = [res(False, 9.0, 0), res(False, 9.0, 1), res(False, 9.0, 2), res(True, 1.0, 3),
               res(False, 9.0, 4), res(True, 1.0, 5)]
    calls: list[list[tuple[int, float]]] = []

    def solve(batch: list[dict], k: int) -> list:
        calls.append([(int(f["q"][0]), float(f["warm_secondary"][0])) for f in batch])
        # frame 0's retry does not converge and costs more: its own result stays
        return ([res(int(f["q"][0]) != 0, 1.0 if int(f["q"][0]) else 50.0, 10 + f["q"][0])
                 for f in batch], np.array([k != 2 for _ in batch]))

    out, replaced, computed = _backward(frames, results, solve)
    assert calls == [[(2, 3.0), (4, 5.0)], [(1, 12.0)], [(0, 11.0)]]
    assert replaced.tolist() == [False, True, True, False, True, False]
    assert computed.tolist() == [False, False, True, False, True, False]  # pass 2: reloaded
    assert [bool(r["converged"]) for r in out] == [False, True, True, True, True, True]
    assert str(out[1]["status"]).startswith("backward pass 2") and out[0] is results[0]
    # nothing to do: a run whose frames all converged (or whose last frame is the only miss)
    done = [res(True, 1.0, 0), res(False, 9.0, 1)]
    assert _backward(frames[:2], done, solve)[1].tolist() == [False, False]


def test_deformable_frames_backward_pass_checkpoints_and_resumes(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """On a package on disk (the run_frames path): a frame that does not converge from its
    cold start is retried warm from its converged successor and replaced; the pass's
    checkpoints sit in out_dir/backward_*; a resumed run reloads everything and gives the same
    arrays; a fresh run into the same folder clears a former run's pass folders."""
    import readysim_mj.so.deformable as deformable
    from readysim_mj.mjcf.package import load_package, write_package

    src = _slider_pendulum()
    pkg = load_package(write_package(src.spec, src.meta, tmp_path / "pkg"))
    kin = _kin(3)
    idr = inverse_dynamics(pkg, kin)
    st = SOSettings(mode="deformable", chunk=2)  # frame 2 starts a chain of its own, cold
    real = deformable.solve_frame_deformable

    def cold_fails(dm, q, qdot, tau, warm=None, data=None, **kw):  # type: ignore[no-untyped-def]
        r = dict(real(dm, q, qdot, tau, warm, data, **kw))
        if warm is None and q[0] > 0.4:  # frame 2 (theta 0.45) from cold: flagged unconverged
            r["converged"], r["status"] = np.bool_(False), np.array("work budget (test)")
        return r

    monkeypatch.setattr(deformable, "solve_frame_deformable", cold_fails)
    monkeypatch.setattr(deformable, "RESTART", False)  # the backward pass alone (restart: below)
    out = tmp_path / "run"
    run, _ = deformable.deformable_frames(pkg, kin, idr, None, st, out_dir=out)
    assert [bool(r["converged"]) for r in run.results] == [True, True, False]  # no successor
    kin2 = _kin(4)  # now frame 2 has a converged successor (frame 3, warm from 2's result)
    kin2 = Kinematics(time=kin2.time, coordinates=kin2.coordinates,
                      q=kin2.q[[0, 1, 3, 2]], qdot=kin2.qdot, qddot=kin2.qddot)
    idr2 = inverse_dynamics(pkg, kin2)
    run2, _ = deformable.deformable_frames(pkg, kin2, idr2, None, st, out_dir=out)
    assert [bool(r["converged"]) for r in run2.results] == [True, True, True, True]
    assert str(run2.results[2]["status"]).startswith("backward pass 1")
    passes = sorted(p.name for p in out.glob("backward_*"))
    assert len(passes) == 1 and bool(run2.computed[2])
    again, _ = deformable.deformable_frames(pkg, kin2, idr2, None, st, out_dir=out, resume=True)
    assert not again.computed.any()
    for a, b in zip(again.results, run2.results, strict=True):
        np.testing.assert_array_equal(a["activation"], b["activation"])
        assert str(a["status"]) == str(b["status"])
    deformable.deformable_frames(pkg, kin, idr, None, st, out_dir=out)
    assert not list(out.glob("backward_*"))


def test_restart_pass_chains_each_unconverged_run_from_a_cold_predecessor() -> None:
    """Each run of unconverged frames after a converged one is solved again as one chain that
    starts cold at that converged frame; every frame keeps the better result; a run at the
    first frame has no predecessor and is left; nothing to do when no such run exists."""
    from readysim_mj.so.deformable import _restart

    def res(ok: bool, cost: float) -> dict:
        return {"converged": np.bool_(ok), "cost": np.float64(cost),
                "status": np.array("converged" if ok else "work budget")}

    frames = [{"q": np.array([float(i)])} for i in range(8)]
    pattern = [False, True, False, False, True, True, False, False]
    results = [res(ok, 1.0 if ok else 9.0) for ok in pattern]
    calls: list = []

    def solve(batch: list[dict], lengths: list[int]) -> tuple[list, np.ndarray]:
        qs = [int(f["q"][0]) for f in batch]
        calls.append((qs, list(lengths)))
        assert not any(k.startswith("warm_") for f in batch for k in f)
        # frame 6 stays unconverged (worse than before: kept), frame 5's cold result is
        # worse than its converged one (kept), the others converge
        return ([res(q != 6, 2.0 if q == 5 else (50.0 if q == 6 else 0.5)) for q in qs],
                np.array([True] * len(qs)))

    out, replaced, computed = _restart(frames, results, solve)
    assert calls == [([1, 2, 3, 5, 6, 7], [3, 3])]  # chains 1-3 and 5-7; frame 0 has no predecessor
    assert replaced.tolist() == [False, True, True, True, False, False, False, True]
    assert computed.tolist() == replaced.tolist()
    assert [bool(r["converged"]) for r in out] == [False, True, True, True, True, True, False, True]
    assert str(out[1]["status"]).startswith("restart pass, the chain's cold start")
    assert str(out[3]["status"]).startswith("restart pass, 2 frame(s) after")
    assert all(out[i] is results[i] for i in (0, 4, 5, 6))
    done = [res(True, 1.0), res(True, 1.0)]
    assert not _restart(frames[:2], done, solve)[1].any() and len(calls) == 1


def test_deformable_frames_restart_pass_checkpoints_and_resumes(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """On a package on disk: a frame that fails warm from its chain's predecessor but converges
    warm from a cold-started one is fixed by the restart pass; its checkpoints sit in
    out_dir/restart_*; a resume reloads everything with the same arrays."""
    import readysim_mj.so.deformable as deformable
    from readysim_mj.mjcf.package import load_package, write_package

    src = _slider_pendulum()
    pkg = load_package(write_package(src.spec, src.meta, tmp_path / "pkg"))
    kin = _kin(3)
    idr = inverse_dynamics(pkg, kin)
    st = SOSettings(mode="deformable", chunk=3)
    real = deformable.solve_frame_deformable

    def basin(dm, q, qdot, tau, warm=None, data=None, **kw):  # type: ignore[no-untyped-def]
        r = dict(real(dm, q, qdot, tau, warm, data, **kw))
        r["cold_chain"] = np.bool_(warm is None)  # this frame started cold
        if q[0] > 0.4 and not (warm is not None and bool(warm.get("cold_chain", False))):
            r["converged"], r["status"] = np.bool_(False), np.array("work budget (test)")
        return r

    monkeypatch.setattr(deformable, "solve_frame_deformable", basin)
    out = tmp_path / "run"
    monkeypatch.setattr(deformable, "RESTART", False)
    plain, _ = deformable.deformable_frames(pkg, kin, idr, None, st, out_dir=out)
    assert [bool(r["converged"]) for r in plain.results] == [True, True, False]
    monkeypatch.setattr(deformable, "RESTART", True)
    run, _ = deformable.deformable_frames(pkg, kin, idr, None, st, out_dir=out)
    assert [bool(r["converged"]) for r in run.results] == [True, True, True]
    assert str(run.results[2]["status"]).startswith("restart pass, 1 frame(s) after")
    assert len(list(out.glob("restart_*"))) == 1 and bool(run.computed[2])
    again, _ = deformable.deformable_frames(pkg, kin, idr, None, st, out_dir=out, resume=True)
    assert not again.computed.any()
    # the package held in memory runs the same passes in this process (its model is the one
    # before the package's write-out round trip: equal to ~1e-5)
    mem, _ = deformable.deformable_frames(src, kin, idr, None, st)
    for a, b, c in zip(again.results, run.results, mem.results, strict=True):
        np.testing.assert_array_equal(a["activation"], b["activation"])
        np.testing.assert_allclose(c["activation"], b["activation"], atol=1e-4)
        assert str(a["status"]) == str(b["status"]) and bool(c["converged"])
    assert str(mem.results[2]["status"]).startswith("restart pass, 1 frame(s) after")


def test_gait_metrics_on_a_synthetic_stance() -> None:
    """so-healthy's dissertation quantities on a stance the test builds: contralateral events
    from the force plates, group peaks over the stance and over single support, the value at
    an event only from a converged frame, the TF peaks and the two-peak verdict."""
    from types import SimpleNamespace

    from readysim_mj.checks.so_checks import _contralateral_events, _gait_metrics

    t_all = np.round(np.arange(0.0, 1.001, 0.01), 3)
    force = np.zeros((t_all.size, 2, 3))
    force[:, 0, 1] = np.where((t_all < 0.2) | (t_all >= 0.8), 300.0, 0.0)  # left foot: off 0.2-0.8 s
    force[:, 1, 1] = 500.0  # right foot in stance throughout
    ld = SimpleNamespace(bodies=("calcn_l", "calcn_r"), force=force)
    ev = _contralateral_events(ld, t_all, "calcn_r", (0.0, 1.0))
    assert ev == {"cto": 0.2, "chs": 0.8}
    assert _contralateral_events(ld, t_all, "calcn_l", (0.0, 1.0)) == {"cto": None, "chs": None}

    t = np.round(np.arange(0.0, 1.001, 0.1), 3)  # 11 frames
    n = t.size
    names = ("vasmed1_r", "vasmed2_r", "recfem_r", "semimem_r", "soleus_r", "gasmed_r", "vasmed_l")
    f = np.zeros((n, len(names)))
    f[:, 0] = f[:, 1] = 100.0 * (1.0 - np.abs(t - 0.2))  # quadriceps peak at 0.2 s (CTO)
    f[0, 3], f[5, 3] = 900.0, 300.0  # hamstrings: heel-strike spike, single-support peak at 0.5 s
    f[:, 4] = 1000.0 * t  # plantarflexors rise to toe-off
    f[:, 6] = 5000.0  # left-side muscle: in no group of the right leg
    tf = np.array([2.0, 3.0, 3.0, 2.5, 2.0, 1.5, 2.0, 2.5, 3.2, 2.0, 1.0])
    conv = np.ones(n, bool)
    conv[8] = False  # the CHS frame did not converge
    so = SimpleNamespace(time=t, converged=conv, muscle_names=names, muscle_force=f,
                         activation=f / 1000.0, tf_total_bw=tf, tf_medial_n=600.0 * tf * 0.7,
                         tf_lateral_n=600.0 * tf * 0.3, pf_total_bw=np.full(n, 0.5),
                         ligament_names=("ACLam1", "ACLpl1", "PCLal1"),
                         ligament_force=np.column_stack([10.0 * t, 5.0 * t, np.full(n, 7.0)]))
    m = _gait_metrics(so, (0.0, 1.0), ev, "_r")
    assert m["cto_pct_stance"] == pytest.approx(20.0) and m["chs_pct_stance"] == pytest.approx(80.0)
    assert m["quadriceps_peak_n"] == pytest.approx(200.0) and m["quadriceps_peak_pct_stance"] == pytest.approx(20.0)
    assert m["quadriceps_at_cto_n"] == pytest.approx(200.0)
    assert m["hamstrings_peak_n"] == pytest.approx(900.0) and m["hamstrings_peak_n_ss"] == pytest.approx(300.0)
    assert m["hamstrings_peak_pct_stance_ss"] == pytest.approx(50.0)
    assert m["hamstrings_activation_peak_pct_stance"] == pytest.approx(0.0)
    assert m["hamstrings_activation_peak_pct_stance_ss"] == pytest.approx(50.0)
    assert m["plantarflexors_peak_n"] == pytest.approx(1000.0)  # soleus at toe-off
    assert m["plantarflexors_peak_n_ss"] == pytest.approx(700.0)  # 0.8 s unconverged: 0.7 s
    assert np.isnan(m["plantarflexors_at_chs_n"]) and np.isnan(m["tf_medial_share_chs_pct"])
    assert m["tf_medial_share_cto_pct"] == pytest.approx(70.0)
    assert "iliopsoas_peak_n" not in m  # no such muscles
    assert m["tf_peak1_bw"] == pytest.approx(3.0) and m["tf_peak1_pct_stance"] == pytest.approx(10.0)
    assert m["tf_peak2_bw"] == pytest.approx(2.5)  # 3.2 at 0.8 s is unconverged
    assert m["tf_dip_bw"] == pytest.approx(1.5) and m["tf_two_peaks"] is True
    assert m["acl_peak_n_ss"] == pytest.approx(15.0 * 0.7) and m["pcl_peak_n_ss"] == pytest.approx(7.0)
    so.tf_total_bw = np.linspace(1.0, 3.0, n)  # rising through stance: one peak
    assert _gait_metrics(so, (0.0, 1.0), ev, "_r")["tf_two_peaks"] is False


def test_an_in_memory_edit_the_workers_would_lose_is_refused(tmp_path: Path) -> None:
    """The deformable SO's workers load the package from disk and carry only numeric muscle
    fields: another in-memory edit (a coordinate's role, a muscle's tendon) is an error that
    names the package and the field, not a run of the package on disk."""
    import copy
    from dataclasses import replace

    import readysim_mj.so.deformable as deformable
    from readysim_mj.mjcf.package import load_package, write_package

    src = _slider_pendulum()
    pkg = load_package(write_package(src.spec, src.meta, tmp_path / "pkg"))
    meta = copy.deepcopy(pkg.meta)
    meta["coordinates"][-1]["role"] = "held"
    with pytest.raises(ReadySimError, match="'coordinates'") as e:
        deformable._muscle_overrides(replace(pkg, meta=meta))
    assert str(tmp_path / "pkg") in str(e.value)
    meta = copy.deepcopy(pkg.meta)
    meta["muscles"][0]["tendon"] = "elsewhere"
    with pytest.raises(ReadySimError, match=r"muscles\[.*\]\.tendon"):
        deformable._muscle_overrides(replace(pkg, meta=meta))
    meta = copy.deepcopy(pkg.meta)
    meta["muscles"].pop()
    with pytest.raises(ReadySimError, match="muscle list"):
        deformable._muscle_overrides(replace(pkg, meta=meta))


def test_in_memory_strength_edit_reaches_the_workers(tmp_path: Path) -> None:
    """A package on disk whose muscles are made stronger in memory (as so-etibia's strength
    factor): its deformable frames, run through the workers that load the package from disk,
    use the edited strength (the same activations as the in-memory serial path), unlike the
    unedited package; no edit keeps the task arguments of the package as it is on disk."""
    import copy
    from dataclasses import replace

    import readysim_mj.so.deformable as deformable
    from readysim_mj.mjcf.package import load_package, write_package

    src = _slider_pendulum()
    pkg = load_package(write_package(src.spec, src.meta, tmp_path / "pkg"))
    assert deformable._muscle_overrides(pkg) == {}
    assert len(deformable.deformable_task(pkg.path, None, SOSettings()).init_args) == 3
    meta = copy.deepcopy(pkg.meta)
    for mu in meta["muscles"]:
        mu["max_isometric_force"] *= 2.0
    strong = replace(pkg, meta=meta)
    over = deformable._muscle_overrides(strong)
    assert set(over) == {"flexor", "extensor"} and all(set(v) == {"max_isometric_force"} for v in over.values())
    kin = _kin(2)
    idr = inverse_dynamics(pkg, kin)
    st = SOSettings(mode="deformable")
    base, _ = deformable.deformable_frames(pkg, kin, idr, None, st)
    edited, _ = deformable.deformable_frames(strong, kin, idr, None, st)
    memory, _ = deformable.deformable_frames(replace(strong, path=None), kin, idr, None, st)
    assert all(bool(r["converged"]) for r in (*edited.results, *memory.results))
    for e, m, b in zip(edited.results, memory.results, base.results, strict=True):
        np.testing.assert_allclose(e["activation"], m["activation"], atol=1e-6)
        assert float(np.max(e["activation"])) < 0.75 * float(np.max(b["activation"]))



class _Eq:
    """The fields of an Equilibrium that the load continuation reads."""

    def __init__(self, converged: bool, secondary: np.ndarray) -> None:
        self.converged, self.secondary = converged, secondary


def _basin(reach: float = 0.3, limit: float = np.inf, calls: list | None = None):
    """A knee solve in miniature: the equilibrium under tension F is q = F, found only from a
    start within ``reach`` of it; above ``limit`` the joint 'pulls apart' (SolverError)."""
    from readysim_mj.errors import SolverError

    def solve(F: float, start: np.ndarray, **opts) -> _Eq:
        if calls is not None:
            calls.append((float(F), opts.get("max_iter")))
        if F > limit:
            raise SolverError("pulled apart")
        ok = abs(float(np.asarray(start)[0]) - F) < reach
        return _Eq(ok, np.array([F if ok else float(np.asarray(start)[0])]))

    return solve


def test_solve_continued_reaches_what_a_direct_solve_misses_and_stops_where_the_branch_ends() -> None:
    from readysim_mj.knee.equilibrium import solve_continued

    solve = _basin()
    assert not solve(1.0, np.array([0.0])).converged  # the direct solve misses
    calls: list = []
    solve = _basin(calls=calls)
    eq = solve_continued(lambda s, x, last: solve(s, x, max_iter=None if last else 5), np.array([0.0]))
    assert eq is not None and eq.converged and eq.secondary[0] == pytest.approx(1.0)
    assert calls[-1] == (1.0, None) and all(it == 5 for _, it in calls[:-1])
    # past 0.6 the branch ends (raises): no result, and it gave up by halving the step
    calls.clear()
    solve = _basin(limit=0.6, calls=calls)
    assert solve_continued(lambda s, x, last: solve(s, x), np.array([0.0]), min_step=0.01) is None
    assert max(f for f, _ in calls if f <= 0.6) > 0.55  # it crept up to the branch's end


def _fake_dm(n_muscles: int = 1):
    from types import SimpleNamespace

    st = SOSettings(mode="deformable")
    som = SimpleNamespace(settings=st, muscle_names=tuple(f"m{k}" for k in range(n_muscles)),
                          idm=SimpleNamespace(coordinates=("q_s",)))
    return SimpleNamespace(som=som, sec=np.array([0]), pkg=None, lower=np.array([-10.0]),
                           upper=np.array([10.0]))


def test_settle_continues_a_failed_knee_solve_from_the_frames_equilibria(monkeypatch) -> None:
    import readysim_mj.knee.equilibrium as eqm
    from readysim_mj.errors import SolverError
    from readysim_mj.so import deformable as D

    calls: list = []
    basin = _basin(limit=5.0, calls=calls)
    monkeypatch.setattr(eqm, "solve_secondary", lambda pkg, q, loads, init, **o: basin(
        loads.muscle_forces["m0"], init, **o))
    dm, q, extra = _fake_dm(), np.zeros(1), np.zeros(1)
    # outside a frame: the plain solve
    assert not D._settle(dm, q, extra, np.array([1.0]), np.array([0.0])).converged
    anchors = D._Anchors()
    token = D._FRAME_ANCHORS.set(anchors)
    try:
        assert D._settle(dm, q, extra, np.array([0.0]), np.array([0.0])).converged  # an anchor
        eq = D._settle(dm, q, extra, np.array([1.0]), np.array([0.0]))
        assert eq.converged and eq.secondary[0] == pytest.approx(1.0) and anchors.stats == [1, 1]
        assert len(anchors.items) == 2
        # a capped solve (an approximate equilibrium serves) and CONTINUATION off: no continuation
        assert not D._settle(dm, q, extra, np.array([3.0]), np.array([0.0]), max_iter=3).converged
        monkeypatch.setattr(D, "CONTINUATION", False)
        assert not D._settle(dm, q, extra, np.array([3.0]), np.array([0.0])).converged
        monkeypatch.setattr(D, "CONTINUATION", True)
        assert anchors.stats == [1, 1]
        # a direct solve that raises is continued; where the continuation fails too, its error
        with pytest.raises(SolverError, match="pulled apart"):
            D._settle(dm, q, extra, np.array([6.0]), np.array([0.0]))
        tried = anchors.stats[0]
        assert tried >= 1 and anchors.stats[1] == 1
        # the same failed continuation is not run again
        with pytest.raises(SolverError):
            D._settle(dm, q, extra, np.array([6.0]), np.array([0.0]))
        assert anchors.stats[0] == tried
    finally:
        D._FRAME_ANCHORS.reset(token)


def test_anchors_order_and_the_frame_resets_them() -> None:
    from readysim_mj.so import deformable as D

    a = D._Anchors()
    assert a.starts(np.zeros(2)) == []
    for k in range(D.ANCHORS_KEPT + 3):
        a.add(np.array([float(k), 0.0]), np.array([10.0 * k]))
    a.add(np.array([1.0, 0.0]), np.array([99.0]))  # a known load: kept once
    assert len(a.items) == D.ANCHORS_KEPT and a.items[0][2][0] == 0.0  # the first stays
    target = np.array([D.ANCHORS_KEPT + 1.6, 0.0])
    starts = a.starts(target)
    assert [st[1][0] for st in starts] == [float(D.ANCHORS_KEPT + 2), 0.0][:D.CONTINUE_TRIES]
    a.mark(starts[0], target, False)  # tried: not offered again towards the same tensions
    assert all(st is not starts[0] for st in a.starts(target))
    assert any(st is starts[0] for st in a.starts(target + 1.0))
    a.stats[0] = D.MAX_CONTINUATIONS  # the frame's continuations spent
    assert a.starts(target + 1.0) == []
    # a frame that raises leaves no anchors behind
    with pytest.raises(ReadySimError, match="deformable method"):
        D.solve_frame_deformable(None, np.zeros(1), np.zeros(1), np.zeros(1), method="bogus")
    assert D._FRAME_ANCHORS.get() is None
