"""`readysim-mj demo`: what `make demo` runs: the whole pipeline on generated data, no external files.

1. **Subject.** The built-in default model (a right lower limb with a 6-DOF tibiofemoral
   and patellofemoral knee, ligament bundles, Hill muscles, appendix C markers) scaled
   uniformly by ``SUBJECT_SCALE`` (:func:`readysim_mj.scale.scale_model` on the model's own
   markers, stretched): the "subject" whose data the pipeline then has to recover.
2. **Activity** (:func:`generate_activity`, on the subject): sitting, a chair rise, standing,
   two gait cycles of the right leg (four steps) and standing again. Joint trajectories are
   smooth templates (cosine blends; gait after the shape of normal gait curves); the pelvis
   follows from the foot: while the right foot is on the ground its calcaneus origin stays at
   its landing point and the lower of heel and toe touches the floor (``y = 0``), in swing the
   pelvis moves on cubic Hermite curves between stances. The knee's secondary coordinates stay
   on the knee's loaded envelope: settled at each flexion under the model's standard load
   (:func:`knee_table`), the table the IK's ``settled`` knee mode then uses. Markers: the subject's marker sites by forward kinematics,
   plus a soft-tissue artefact on the thigh and shank markers (a displacement fixed in the
   segment, of amplitude ``STA_THIGH_M`` / ``STA_SHANK_M`` times ``sin(knee flexion)``, in a
   random direction per marker) and Gaussian noise ``NOISE_M`` per coordinate.
   A static trial (standing, 1 s) comes from the same model with the same noise.
3. **Foot loads** from inverse dynamics of the generated motion (:func:`foot_loads`). The
   whole body (mass ``BW / g``, BW the model's body weight) is lumped at the pelvis origin,
   so the ground and the chair together carry ``F = m (a_pelvis - g)``. Distribution rule:

   - the seat carries ``1 - r(t)`` of it while seated, the feet ``r(t)``: ``r = SEATED_FEET_SHARE``
     when seated, rising linearly to 1 at seat-off (``SEAT_OFF`` of the rise) and 1 after;
   - the right foot takes ``s(t)`` of the feet's part: 1/2 in double-leg stance (sitting,
     standing); in gait 0 -> 1 over the loading response (first 10 % of the cycle), 1 in single
     support, 1 -> 0 over pre-swing (50-60 %), 0 in swing; blended like the joint angles at the
     start and end of walking;
   - the right foot's force acts at its centre of pressure on the floor, moving from the heel
     to the toe through stance (mid-foot when standing), with no free moment;
   - everything the leg model lacks (trunk, arms, left leg, the seat) acts on the pelvis
     through the wrench ``rest_of_body`` (force and moment at the pelvis origin) that zeroes
     the pelvis residuals of the inverse dynamics of the model under the right-foot load.

4. **Pipeline** (:func:`readysim_mj.pipeline.run_pipeline` on ``demo.toml`` written next to the
   data): scale (from the static trial) -> marker IK -> rigid static optimization -> knee
   loads -> rerun recording -> report (markdown + PNG figures). ``demo_summary.json`` holds the
   headline numbers (``marker_rmse_mm``, ``so_converged_fraction``, recovered scale factors,
   joint-angle errors against the generated truth) and where the report and recording are.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import ReadySimError

__all__ = [
    "DemoActivity",
    "NOISE_M",
    "STA_SHANK_M",
    "STA_THIGH_M",
    "SUBJECT_SCALE",
    "activity_coordinates",
    "demo_summary",
    "knee_table",
    "demo_config_text",
    "foot_loads",
    "generate_activity",
    "make_subject",
    "marker_trial",
    "run_demo",
    "write_activity",
]

GRAVITY = 9.80665
SUBJECT_SCALE = 1.05  # the generated subject is the default model, 5 % larger
NOISE_M = 0.001  # marker noise, m (standard deviation per coordinate)
STA_THIGH_M = 0.006  # soft-tissue artefact amplitude of thigh markers at 90 deg knee flexion, m
STA_SHANK_M = 0.004  # of shank markers, m
THIGH_MARKERS = ("RTHI", "RQAD")
SHANK_MARKERS = ("RSHU", "RTIB", "RSHL")
SEATED_FEET_SHARE = 0.25  # fraction of the body weight on the feet while seated
SEAT_OFF = 0.3  # fraction of the rise at seat-off
RATE_HZ = 50.0
GAIT_CYCLE_S = 1.1
STANCE = 0.6  # stance fraction of the gait cycle
GAIT_START = 0.3  # gait phase at which walking starts and ends (mid-stance, close to standing)
GAIT_CYCLES = 2
KNEE_TABLE_DEG = tuple(range(-5, 116, 10))  # knee flexions of the settled secondary-coordinate table
SCALE_PAIRS = {
    "pelvis": (("RASI", "LASI"), ("RPSI", "LPSI")),
    "femur_r": (("RTRO", "RKNE"),),
    "tibia_r": (("RKNE", "RANK"), ("RMKNE", "RMED")),
    "calcn_r": (("RHEE", "RTOE"),),
}
TRIAL = "chair_rise_and_steps"
PRIMARY = ("hip_flex_r", "knee_flex_r", "ankle_flex_r")


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class DemoActivity:
    """A generated trial on the subject model (n frames, m markers), SI units.

    time (n,) s; coordinates (names) with q (n, nc) the true coordinates (rad or m);
    markers with xyz (n, m, 3) m (artefact and noise included); static_xyz (k, m, 3) m, the
    standing trial; phases: (label, start s, end s); right_share (n,) and feet_share (n,) of
    the distribution rule; foot_force / foot_cop (n, 3) N, m on calcn_r (ground frame);
    rest_force / rest_torque (n, 3) N, N m at the pelvis origin (ground frame);
    body_weight_n."""

    time: np.ndarray
    coordinates: tuple[str, ...]
    q: np.ndarray
    markers: tuple[str, ...]
    xyz: np.ndarray
    static_xyz: np.ndarray
    phases: tuple[tuple[str, float, float], ...]
    right_share: np.ndarray
    feet_share: np.ndarray
    foot_force: np.ndarray
    foot_cop: np.ndarray
    rest_force: np.ndarray
    rest_torque: np.ndarray
    body_weight_n: float

    @property
    def n(self) -> int:
        return int(self.time.shape[0])


def _smooth(x: np.ndarray) -> np.ndarray:
    """Cosine blend 0 -> 1 on [0, 1] (zero slope at both ends)."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def _bump(phi: np.ndarray, c: float, w: float) -> np.ndarray:
    """A periodic Gaussian bump of the gait phase (centre c, width w, cycle 1)."""
    d = (phi - c + 0.5) % 1.0 - 0.5
    return np.exp(-((d / w) ** 2))


def _gait_angles(phi: np.ndarray) -> dict[str, np.ndarray]:
    """Right-leg sagittal angles (rad) at gait phase ``phi`` (0 = heel strike), shaped after
    normal gait: hip 30 deg flexed at heel strike, 10 deg extended at 50 %; knee 15 deg in
    loading response, 60 deg in swing; ankle 10 deg dorsiflexed late in stance, 15 deg
    plantarflexed at toe-off."""
    hip = 10.0 + 20.0 * np.cos(2 * np.pi * phi)
    knee = 4.0 + 12.0 * _bump(phi, 0.15, 0.08) + 56.0 * _bump(phi, 0.72, 0.11)
    ankle = -5.0 * _bump(phi, 0.06, 0.04) + 10.0 * _bump(phi, 0.45, 0.1) - 17.0 * _bump(phi, 0.63, 0.06)
    return {"hip_flex_r": np.deg2rad(hip), "knee_flex_r": np.deg2rad(knee), "ankle_flex_r": np.deg2rad(ankle)}


def _timeline(rate: float) -> tuple[np.ndarray, dict[str, tuple[float, float]]]:
    seg = {"seated": (0.0, 0.4), "chair rise": (0.4, 1.9), "standing": (1.9, 2.3)}
    g0 = 2.3
    g1 = g0 + GAIT_CYCLES * GAIT_CYCLE_S
    seg["walking"] = (g0, g1)
    seg["stopping"] = (g1, g1 + 0.4)
    seg["standing again"] = (g1 + 0.4, g1 + 0.7)
    t = np.arange(0.0, g1 + 0.7 + 0.5 / rate, 1.0 / rate)
    return t, seg


def knee_table(pkg: Any, flexion_deg: Any = KNEE_TABLE_DEG) -> Any:
    """The knee's secondary coordinates over flexion, settled under the default model's
    standard load (0.5 BW quadriceps pull and 0.5 BW axial load,
    :func:`readysim_mj.mjcf.default_model.settle_path`), as a SettledTable."""
    from readysim_mj.ik.knee_modes import SettledTable
    from readysim_mj.mjcf.default_model import SECONDARY, settle_path, standard_load

    cmap = pkg.coordinate_map()
    flex = np.deg2rad(np.asarray(flexion_deg, float))
    qs = np.array(settle_path(pkg.model, cmap, flex, standard_load()))
    cols = [cmap.index(c) for c in SECONDARY]
    return SettledTable(flexion=flex, names=tuple(SECONDARY), values=qs[:, cols],
                        converged=np.ones(flex.shape[0], bool), residual_norm=np.zeros(flex.shape[0]))


def _table_splines(cmap: Any, table: Any) -> list[tuple[int, Any]]:
    """(coordinate index, SimmSpline of flexion) per secondary coordinate of ``table``: the
    splines the IK's 'settled' knee mode builds from the same table."""
    from readysim_mj.io.osim_functions import SimmSpline

    x = np.asarray(table.flexion, float)
    return [(cmap.index(c), SimmSpline(x=x.copy(), y=np.asarray(table.values[:, k], float).copy()))
            for k, c in enumerate(table.names)]


def _apply_table(q: np.ndarray, cmap: Any, splines: list[tuple[int, Any]]) -> None:
    """Secondary coordinates of ``q`` (n, nc) from the splines at each row's knee flexion."""
    flex = q[:, cmap.index("knee_flex_r")]
    for j, sp in splines:
        q[:, j] = np.asarray(sp.evaluate(flex), float)


def activity_coordinates(pkg: Any, rate: float = RATE_HZ, table: Any = None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(time (n,), q (n, nc) of ``pkg``'s coordinate map, info): the generated motion; the
    knee's secondary coordinates from ``table`` (a SettledTable; None: the model's neutral values).

    info: phases, the gait phase (NaN outside walking), the stance flag, the walking blend
    weight, and the rise progress, all (n,)."""
    import mujoco

    m = pkg.model
    cmap = pkg.coordinate_map()
    ci = {c: k for k, c in enumerate(cmap.coordinates)}
    for c in (*PRIMARY, "pelvis_tx", "pelvis_ty", "pelvis_tz"):
        if c not in ci:
            raise ReadySimError(f"the demo needs coordinate {c!r}, absent from the model")
    d = mujoco.MjData(m)
    calcn = m.body("calcn_r").id
    sites = {mk["name"]: m.site(mk["site"]).id for mk in pkg.meta["markers"]}
    heel, toe = sites["RHEE"], sites["RTOE"]

    t, seg = _timeline(rate)
    n = t.shape[0]
    q = np.tile(cmap.defaults, (n, 1))
    q[:, ci["pelvis_tx"]] = q[:, ci["pelvis_ty"]] = q[:, ci["pelvis_tz"]] = 0.0

    splines = _table_splines(cmap, table) if table is not None else []

    def fk(qrow: np.ndarray) -> tuple[np.ndarray, float, float]:
        if splines:
            qrow = qrow.copy()[None]
            _apply_table(qrow, cmap, splines)
            qrow = qrow[0]
        d.qpos[:] = cmap.qpos(qrow)
        mujoco.mj_kinematics(m, d)
        x = d.xmat[calcn].reshape(3, 3)[:, 0]
        return d.xpos[calcn].copy(), float(math.atan2(x[1], x[0])), float(min(d.site_xpos[heel][1], d.site_xpos[toe][1]))

    # foot pitch as a linear function of the three sagittal angles (parallel flexion axes)
    base = q[0].copy()
    _, p0, _ = fk(base)
    slope = []
    for c in PRIMARY:
        b = base.copy()
        b[ci[c]] += 1e-4
        slope.append((fk(b)[1] - p0) / 1e-4)

    # sitting -> standing: hip and knee from a cosine blend, the ankle keeping the foot flat
    sit = {"hip_flex_r": np.deg2rad(85.0), "knee_flex_r": np.deg2rad(90.0)}
    stand = {"hip_flex_r": np.deg2rad(2.0), "knee_flex_r": np.deg2rad(4.0)}
    r0, r1 = seg["chair rise"]
    rise = _smooth((t - r0) / (r1 - r0))
    for c in sit:
        q[:, ci[c]] = sit[c] + (stand[c] - sit[c]) * rise
    q[:, ci["pelvis_tilt"]] = -np.deg2rad(15.0) * np.sin(np.pi * np.clip((t - r0) / (r1 - r0), 0, 1)) ** 2

    def flat_ankle(rows: np.ndarray) -> None:
        dp = slope[0] * (q[rows, ci["hip_flex_r"]] - base[ci["hip_flex_r"]]) + slope[1] * (
            q[rows, ci["knee_flex_r"]] - base[ci["knee_flex_r"]])
        dp += q[rows, ci["pelvis_tilt"]] * (fk_pitch_tilt - p0) / 1e-4
        q[rows, ci["ankle_flex_r"]] = base[ci["ankle_flex_r"]] - dp / slope[2]

    b = base.copy()
    b[ci["pelvis_tilt"]] += 1e-4
    fk_pitch_tilt = fk(b)[1]
    g0, g1 = seg["walking"]
    before = t < g0
    flat_ankle(np.flatnonzero(before))
    q_stand = q[np.flatnonzero(before)[-1]].copy()

    # walking: gait templates blended in over the first 0.3 s and out over "stopping"
    phase = np.full(n, np.nan)
    w = np.zeros(n)
    walk = (t >= g0) & (t < g1)
    phase[walk] = GAIT_START + (t[walk] - g0) / GAIT_CYCLE_S
    w[walk] = _smooth((t[walk] - g0) / 0.3)
    s0, s1 = seg["stopping"]
    stop = (t >= g1) & (t < s1)
    phase[stop] = GAIT_START + GAIT_CYCLES
    w[stop] = 1.0 - _smooth((t[stop] - s0) / (s1 - s0))
    after = t >= g0
    ga = _gait_angles(np.nan_to_num(phase[after]) % 1.0)
    for c in PRIMARY:
        q[after, ci[c]] = (1 - w[after]) * q_stand[ci[c]] + w[after] * ga[c]
    q[after, ci["pelvis_tilt"]] = q_stand[ci["pelvis_tilt"]]
    stance = np.ones(n, bool)
    stance[after] = ~((np.nan_to_num(phase[after]) % 1.0 >= STANCE) & (w[after] > 0.999))

    # pelvis translation: before walking from the pinned foot (calcaneus origin fixed, the lower
    # of heel and toe on the floor); walking at the template's speed times the blend weight
    # (the stance foot may slide a little); height from the stance foot, cubic Hermite curves
    # in swing; then a 5 Hz zero-lag low-pass
    from readysim_mj.so.inputs import lowpass

    cx = np.zeros(n)
    cz = np.zeros(n)
    low = np.zeros(n)
    for i in range(n):
        c, _, lo = fk(q[i])
        cx[i], cz[i], low[i] = c[0], c[2], lo
    ph = np.linspace(0, STANCE, 31)
    qq = np.tile(q_stand, (ph.size, 1))
    for c, v in _gait_angles(ph).items():
        qq[:, ci[c]] = v
    xs = [-fk(r)[0][0] for r in qq]
    speed = (xs[-1] - xs[0]) / (STANCE * GAIT_CYCLE_S)
    i_g = int(np.flatnonzero(before)[-1])
    tx = -cx + cx[0]
    v = speed * w
    tx[i_g + 1 :] = tx[i_g] + np.cumsum(0.5 * (v[i_g:-1] + v[i_g + 1 :]) / rate)
    ty = -low.copy()
    i = 0
    while i < n:  # swing runs: Hermite between the neighbouring stance heights
        if stance[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and not stance[j + 1]:
            j += 1
        i0, i1 = i - 1, min(j + 1, n - 1)
        h = t[i1] - t[i0]
        s = (t[i0 : i1 + 1] - t[i0]) / h
        v0 = (ty[i0] - ty[i0 - 1]) * rate
        v1 = (ty[i1 + 1] - ty[i1]) * rate if i1 + 1 < n else 0.0
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        ty[i0 : i1 + 1] = h00 * ty[i0] + h10 * h * v0 + h01 * ty[i1] + h11 * h * v1
        i = j + 1
    tx = lowpass(tx[:, None], 1.0 / rate, 5.0)[:, 0]
    ty = lowpass(ty[:, None], 1.0 / rate, 5.0)[:, 0]
    if splines:
        _apply_table(q, cmap, splines)
    q[:, ci["pelvis_tx"]] = tx
    q[:, ci["pelvis_ty"]] = ty
    q[:, ci["pelvis_tz"]] = -cz[0]
    info = {"phases": tuple((k, float(v[0]), float(v[1])) for k, v in seg.items()), "phase": phase,
            "stance": stance, "walk_weight": w, "rise": rise, "seat_off": r0 + SEAT_OFF * (r1 - r0),
            "rise_span": (r0, r1)}
    return t, q, info


def _shares(t: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(right foot share s, feet share r) of the distribution rule (see the module docstring)."""
    r0, _ = info["rise_span"]
    r = np.where(t < r0, SEATED_FEET_SHARE,
                 np.clip(SEATED_FEET_SHARE + (1 - SEATED_FEET_SHARE) * (t - r0) / (info["seat_off"] - r0), 0, 1))
    phi = np.nan_to_num(info["phase"]) % 1.0
    gait = np.interp(phi, [0.0, 0.1, 0.5, STANCE, 1.0], [0.0, 1.0, 1.0, 0.0, 0.0])
    w = info["walk_weight"]
    s = (1 - w) * 0.5 + w * gait
    return s, r


def foot_loads(pkg: Any, t: np.ndarray, q: np.ndarray, info: dict[str, Any], cutoff_hz: float = 6.0):
    """Right-foot GRF, its COP and the rest-of-body wrench on the pelvis (module docstring).

    Returns (foot_force, foot_cop, rest_force, rest_torque, right_share, feet_share), each
    (n, 3) or (n,), ground frame, N, m, N m; the kinematics are low-passed at ``cutoff_hz``
    as the pipeline's SO does."""
    import mujoco

    from readysim_mj.io.table import Table
    from readysim_mj.so import (
        ExternalLoadSet,
        id_model,
        inverse_dynamics,
        map_state,
        prepare_kinematics,
    )

    cmap = pkg.coordinate_map()
    table = Table(columns=["time", *cmap.coordinates], data=np.column_stack([t, q]), header={"name": "demo"})
    kin = prepare_kinematics(table, pkg.meta, cutoff_hz=cutoff_hz)
    idm = id_model(pkg)
    ix = {c: k for k, c in enumerate(kin.coordinates)}
    bw = _body_weight(pkg)
    mass = bw / GRAVITY
    acc = np.stack([kin.qddot[:, ix[c]] for c in ("pelvis_tx", "pelvis_ty", "pelvis_tz")], axis=1)
    total = mass * (acc + np.array([0.0, GRAVITY, 0.0]))
    s, r = _shares(t, info)
    force = (s * r)[:, None] * total
    force[force[:, 1] <= 0] = 0.0

    # centre of pressure: heel -> toe through stance, mid-foot otherwise, on the floor
    m = idm.model
    d = mujoco.MjData(m)
    qpos, qvel, qacc, J = map_state(idm, kin.q, kin.qdot, kin.qddot)
    sites = {mk["name"]: m.site(mk["site"]).id for mk in pkg.meta["markers"]}
    phi = np.nan_to_num(info["phase"]) % 1.0
    w = info["walk_weight"]
    u = (1 - w) * 0.5 + w * np.clip(phi / STANCE, 0, 1)
    cop = np.zeros((kin.n, 3))
    for i in range(kin.n):
        d.qpos[:] = qpos[i]
        mujoco.mj_kinematics(m, d)
        h, e = d.site_xpos[sites["RHEE"]], d.site_xpos[sites["RTOE"]]
        cop[i] = h + u[i] * (e - h)
    cop[:, 1] = 0.0
    z3 = np.zeros((kin.n, 1, 3))
    foot = ExternalLoadSet(time=kin.time, names=("right_foot",), bodies=("calcn_r",), force_frame=("ground",),
                           point_frame=("ground",), force=force[:, None, :], point=cop[:, None, :],
                           torque=z3.copy(), has_point=(True,))
    idr = inverse_dynamics(idm, kin, foot)
    root = list(idm.root)
    pelvis = idm.body_ids["pelvis"]
    rest_f = np.zeros((kin.n, 3))
    rest_m = np.zeros((kin.n, 3))
    for i in range(kin.n):
        d.qpos[:] = qpos[i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        cols = []
        for k in range(6):  # generalized force of a unit wrench at the pelvis origin
            f, tq = np.zeros(3), np.zeros(3)
            (f if k < 3 else tq)[k % 3] = 1.0
            qf = np.zeros(m.nv)
            mujoco.mj_applyFT(m, d, f, tq, d.xpos[pelvis].copy(), pelvis, qf)
            cols.append((J[i].T @ qf)[root])
        wr = np.linalg.solve(np.array(cols).T, idr.generalized_forces[i, root])
        rest_f[i], rest_m[i] = wr[:3], wr[3:]
    return force, cop, rest_f, rest_m, s, r


def _body_weight(pkg: Any) -> float:
    c = pkg.meta.get("contact") or {}
    bw = c.get("body_weight_n") if isinstance(c, dict) else None
    return float(bw) if bw else float(np.sum(pkg.model.body_mass)) * GRAVITY


def _marker_positions(pkg: Any, q: np.ndarray) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """(marker names, site positions (n, m, 3), body rotations (n, m, 3, 3)) by forward kinematics."""
    import mujoco

    m = pkg.model
    cmap = pkg.coordinate_map()
    d = mujoco.MjData(m)
    names = tuple(mk["name"] for mk in pkg.meta["markers"])
    sid = np.array([m.site(mk["site"]).id for mk in pkg.meta["markers"]])
    bid = m.site_bodyid[sid]
    xyz = np.zeros((q.shape[0], len(names), 3))
    rot = np.zeros((q.shape[0], len(names), 3, 3))
    for i in range(q.shape[0]):
        d.qpos[:] = cmap.qpos(q[i])
        mujoco.mj_kinematics(m, d)
        xyz[i] = d.site_xpos[sid]
        rot[i] = d.xmat[bid].reshape(-1, 3, 3)
    return names, xyz, rot


def generate_activity(subject: Any, rate: float = RATE_HZ, seed: int = 0, noise_m: float = NOISE_M,
                      sta: bool = True, table: Any = None) -> DemoActivity:
    """The demo trial on the ``subject`` package (see the module docstring); the knee's
    secondary coordinates follow ``table`` (a SettledTable; None: held at neutral)."""
    t, q, info = activity_coordinates(subject, rate, table)
    cmap = subject.coordinate_map()
    names, xyz, rot = _marker_positions(subject, q)
    rng = np.random.default_rng(seed)
    if sta:
        flex = q[:, cmap.index("knee_flex_r")]
        for j, name in enumerate(names):
            amp = STA_THIGH_M if name in THIGH_MARKERS else STA_SHANK_M if name in SHANK_MARKERS else 0.0
            if amp == 0.0:
                continue
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            xyz[:, j] += amp * np.sin(flex)[:, None] * np.einsum("nij,j->ni", rot[:, j], u)
    xyz += rng.normal(scale=noise_m, size=xyz.shape)
    stand = np.tile(q[-1], (int(rate), 1))
    _, sxyz, _ = _marker_positions(subject, stand)
    sxyz += rng.normal(scale=noise_m, size=sxyz.shape)
    force, cop, rf, rm, s, r = foot_loads(subject, t, q, info)
    return DemoActivity(time=t, coordinates=tuple(cmap.coordinates), q=q, markers=names, xyz=xyz, static_xyz=sxyz,
                        phases=info["phases"], right_share=s, feet_share=r, foot_force=force, foot_cop=cop,
                        rest_force=rf, rest_torque=rm, body_weight_n=_body_weight(subject))


def make_subject(pkg: Any, out_dir: Path, factor: float = SUBJECT_SCALE) -> Any:
    """The demo's subject: ``pkg`` scaled by ``factor`` (scale_model on its own default-pose
    markers stretched about their centroid), written to ``out_dir``."""
    import mujoco

    from readysim_mj.scale import scale_model

    m = pkg.model
    cmap = pkg.coordinate_map()
    d = mujoco.MjData(m)
    d.qpos[:] = cmap.qpos(cmap.defaults)
    mujoco.mj_kinematics(m, d)
    names = [mk["name"] for mk in pkg.meta["markers"]]
    x = d.site_xpos[[m.site(mk["site"]).id for mk in pkg.meta["markers"]]]
    c = x.mean(axis=0)
    xs = np.tile(c + factor * (x - c), (5, 1, 1))
    res = scale_model(pkg, marker_trial(names, xs, RATE_HZ), float(np.sum(m.body_mass)),
                      pairs={k: [list(p) for p in v] for k, v in SCALE_PAIRS.items()}, out_dir=out_dir)
    return res.package


def marker_trial(names: Any, xyz: np.ndarray, rate: float) -> Any:
    """A MarkerTrial (m) of ``xyz`` (n, m, 3) at ``rate`` Hz from t = 0."""
    from readysim_mj.io.trc import MarkerTrial

    n = xyz.shape[0]
    return MarkerTrial(time=np.arange(n) / rate, frame=np.arange(1, n + 1), markers=list(names), xyz=xyz,
                       rate=rate, units_in_file="mm", path=None)


def write_activity(act: DemoActivity, data_dir: Path) -> dict[str, Path]:
    """static.trc, activity.trc, activity_grf.mot, activity_loads.xml and truth.mot in ``data_dir``."""
    from readysim_mj.io.table import Table, write_table
    from readysim_mj.io.trc import write_trc

    data_dir.mkdir(parents=True, exist_ok=True)
    rate = 1.0 / float(act.time[1] - act.time[0])
    p = {"static": data_dir / "static.trc", "markers": data_dir / "activity.trc",
         "grf": data_dir / "activity_grf.mot", "loads": data_dir / "activity_loads.xml",
         "truth": data_dir / "truth.mot"}
    write_trc(marker_trial(act.markers, act.static_xyz, rate), p["static"])
    tr = marker_trial(act.markers, act.xyz, rate)
    write_trc(tr, p["markers"])
    cols = ["time"]
    data = [act.time[:, None]]
    for pre, arr in (("right_foot_v", act.foot_force), ("right_foot_p", act.foot_cop),
                     ("right_foot_torque_", np.zeros_like(act.foot_force)), ("rest_of_body_v", act.rest_force),
                     ("rest_of_body_p", np.zeros_like(act.rest_force)), ("rest_of_body_torque_", act.rest_torque)):
        cols += [pre + a for a in "xyz"]
        data.append(arr)
    write_table(Table(columns=cols, data=np.hstack(data), header={"name": "demo ground reaction and rest of body"}),
                p["grf"])
    force = ("  <ExternalForce name=\"{n}\">\n    <applied_to_body>{b}</applied_to_body>\n"
             "    <force_expressed_in_body>ground</force_expressed_in_body>\n"
             "    <point_expressed_in_body>{pb}</point_expressed_in_body>\n"
             "    <force_identifier>{n}_v</force_identifier>\n    <point_identifier>{n}_p</point_identifier>\n"
             "    <torque_identifier>{n}_torque_</torque_identifier>\n  </ExternalForce>\n")
    p["loads"].write_text(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<OpenSimDocument Version=\"40000\">\n"
        "<ExternalLoads name=\"demo_loads\">\n<objects>\n"
        + force.format(n="right_foot", b="calcn_r", pb="ground")
        + force.format(n="rest_of_body", b="pelvis", pb="pelvis")
        + "</objects>\n<datafile>activity_grf.mot</datafile>\n</ExternalLoads>\n</OpenSimDocument>\n",
        encoding="utf-8")
    write_table(Table(columns=["time", *act.coordinates], data=np.column_stack([act.time, act.q]),
                      header={"name": "demo true coordinates"}), p["truth"])
    return p


def demo_config_text(executor: str = "serial") -> str:
    """The demo's pipeline config (TOML; paths relative to the config's folder)."""
    pairs = "\n".join(f"{seg} = {json.dumps([list(p) for p in v])}" for seg, v in SCALE_PAIRS.items())
    return f"""# readysim-mj demo: the pipeline on generated data (rerun with `readysim-mj run demo.toml`)
[subject]
sex = "female"

[model]
source = "default"

[scale]
static = "data/static.trc"
model_pose = "default"
place_markers = false

[scale.pairs]
{pairs}

[[trial]]
name = "{TRIAL}"
markers = "data/activity.trc"
loads = "data/activity_loads.xml"

[ik]
knee = "settled"
knee_table = "data/knee_table.npz"
executor = "{executor}"

[so]
mode = "rigid"
cost = "activation"
exponent = 2.0
cutoff_hz = 6.0
reserve_optimal_force = 10.0
load_threshold_n = -1.0
executor = "{executor}"

[output]
dir = "run"
record = true
report = true
"""


# ----------------------------------------------------------------------------- run


def _angle_errors(act: DemoActivity, tr: Any) -> dict[str, float]:
    """RMS error (deg) of the IK's primary angles against the generated truth."""
    out = {}
    for c in PRIMARY:
        if c in tr.ik.coordinates:
            k = list(tr.ik.coordinates).index(c)
            truth = np.interp(tr.ik.time, act.time, act.q[:, act.coordinates.index(c)])
            out[c] = float(np.rad2deg(np.sqrt(np.mean((tr.ik.q[:, k] - truth) ** 2))))
    return out


def demo_summary(act: DemoActivity, result: Any, wall_s: float, cpu_s: float) -> dict[str, Any]:
    """The demo's headline numbers (demo_summary.json)."""
    tr = result.trials[0]
    ik, so, kn = tr.ik, tr.so, tr.knee
    factors = {f"{r['segment']}:{r['axis']}": float(r["factor"]) for r in result.scale_table}
    seg = {}
    for k, v in factors.items():
        seg.setdefault(k.split(":")[0], v)
    return {
        "frames": int(ik.n_frames),
        "duration_s": float(act.time[-1] - act.time[0]),
        "phases": [list(p) for p in act.phases],
        "marker_rmse_mm": float(1e3 * np.sqrt(np.nanmean(ik.marker_errors**2))),
        "marker_rms_mean_mm": float(1e3 * np.nanmean(ik.rms)),
        "marker_max_mm": float(1e3 * np.nanmax(ik.max)),
        "ik_converged_fraction": float(np.mean(ik.converged)),
        "so_frames": int(so.time.shape[0]),
        "so_converged_fraction": float(np.mean(so.converged)),
        "angle_rmse_deg": _angle_errors(act, tr),
        "subject_scale": SUBJECT_SCALE,
        "scale_factors": seg,
        "peak_muscle_force_n": float(np.max(so.muscle_force)) if so.muscle_force.size else 0.0,
        "peak_reserve": float(np.max(np.abs(so.reserve_force))) if so.reserve_force.size else 0.0,
        "peak_contact_bw": float(np.max(kn.contact_magnitude) / kn.body_weight_n) if kn.contact_names else 0.0,
        "peak_foot_grf_bw": float(np.max(act.foot_force[:, 1]) / act.body_weight_n),
        "peak_ligament_force_n": float(np.max(kn.ligament_force)) if kn.ligament_force.size else 0.0,
        "report": str(result.report) if result.report else None,
        "figures": [str(f) for f in result.figures],
        "recording": str(tr.recording) if tr.recording else None,
        "run_dir": str(result.out_dir),
        "wall_s": wall_s,
        "cpu_s": cpu_s,
    }


def run_demo(out_dir: Path, *, rate: float = RATE_HZ, record: bool = True, report: bool = True,
             quiet: bool = False) -> int:
    """Generate the demo data in ``out_dir/data``, run the pipeline into ``out_dir/run`` and
    write ``out_dir/demo_summary.json``; prints a summary. Returns 0, or 1 when IK or SO did
    not converge on every frame."""
    from readysim_mj.mjcf.default_model import load_default
    from readysim_mj.pipeline import read_config, run_pipeline

    t0, c0 = time.perf_counter(), time.process_time()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    pkg = load_default()
    m = pkg.model
    say("readysim-mj demo: the built-in default model and a generated activity (no external data)")
    say(f"  model: {m.nbody - 1} bodies, {len(pkg.meta['coordinates'])} coordinates, {len(pkg.meta['muscles'])} "
        f"muscles, {len(pkg.meta['ligaments'])} ligament bundles, {len(pkg.meta['markers'])} markers")
    print("generating the subject and the activity ...", file=sys.stderr, flush=True)
    subject = make_subject(pkg, out_dir / "data" / "subject")
    table = knee_table(subject)
    act = generate_activity(subject, rate=rate, table=table)
    files = write_activity(act, out_dir / "data")
    files["knee_table"] = out_dir / "data" / "knee_table.npz"
    table.save(files["knee_table"])
    say(f"  subject: the model scaled by {SUBJECT_SCALE:g}; activity: "
        + ", ".join(f"{k} {a:.1f}-{b:.1f} s" for k, a, b in act.phases)
        + f" ({act.n} frames at {rate:g} Hz)")
    say(f"  markers: forward kinematics + soft-tissue artefact (thigh {1e3 * STA_THIGH_M:g} mm, shank "
        f"{1e3 * STA_SHANK_M:g} mm x sin(knee flexion)) + {1e3 * NOISE_M:g} mm noise; right-foot load from "
        f"inverse dynamics, peak {np.max(act.foot_force[:, 1]) / act.body_weight_n:.2f} BW")
    text = demo_config_text()
    if not record or not report:
        text = text.replace("record = true", f"record = {str(record).lower()}").replace(
            "report = true", f"report = {str(report).lower()}")
    cfg_path = out_dir / "demo.toml"
    cfg_path.write_text(text, encoding="utf-8")
    result = run_pipeline(read_config(cfg_path))
    summary = demo_summary(act, result, time.perf_counter() - t0, time.process_time() - c0)
    summary["data"] = {k: str(v) for k, v in files.items()}
    summary["config"] = str(cfg_path)
    (out_dir / "demo_summary.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    say("")
    say("demo summary")
    rows = [
        ("marker RMSE (IK)", f"{summary['marker_rmse_mm']:.2f} mm (max {summary['marker_max_mm']:.1f} mm)"),
        ("joint angle RMSE vs truth", ", ".join(f"{k} {v:.2f} deg" for k, v in summary["angle_rmse_deg"].items())),
        (f"scale factors (truth {SUBJECT_SCALE:.2f})", ", ".join(f"{k} {v:.3f}" for k, v in summary["scale_factors"].items())),
        ("IK converged", f"{100 * summary['ik_converged_fraction']:.0f} % of {summary['frames']} frames"),
        ("SO converged", f"{100 * summary['so_converged_fraction']:.0f} % of {summary['so_frames']} frames"),
        ("peak muscle force", f"{summary['peak_muscle_force_n']:.0f} N"),
        ("peak knee contact", f"{summary['peak_contact_bw']:.2f} BW"),
        ("peak ligament force", f"{summary['peak_ligament_force_n']:.0f} N"),
        ("report", summary["report"] or "-"),
        ("recording", (summary["recording"] + "  (readysim-mj view FILE)") if summary["recording"] else "-"),
        ("summary", str(out_dir / "demo_summary.json")),
        ("time", f"{summary['wall_s']:.1f} s wall, {summary['cpu_s']:.1f} s CPU"),
    ]
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        say(f"  {k.ljust(w)}  {v}")
    ok = summary["ik_converged_fraction"] == 1.0 and summary["so_converged_fraction"] == 1.0
    return 0 if ok else 1
