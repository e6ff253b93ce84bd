"""The run the gap is measured on: markers -> IK -> ID -> SO, with every knob an effect may turn.

:class:`RunInputs` gathers what a run consumes (model, measured markers and force plates) and
the modelling choices the effect library edits (marker offsets and soft-tissue artefact per
marker in its body frame, a COP correction, Hill parameters, an activation floor, tendon
compliance, the secondary-knee table). :func:`run_pipeline` turns it into predicted channel
groups:

- ``marker`` (m): model marker positions at the IK pose, columns ``NAME.x|y|z``;
- ``kinematics`` (rad, m): knee flexion and the 5 secondary tibiofemoral coordinates;
- ``torque`` (N m): inverse-dynamics torques of the hip, knee and ankle coordinates (the knee
  flexion torque of the prescribed knee: its secondary generalized forces coupled in through
  the spline's slope, so muscles acting on the patella have a knee moment arm);
- ``activation`` (-): static-optimization activations per muscle.

Stages. Knee table: the secondary coordinates settled (ligaments and contact, the model's own
``settle``) on a grid of knee flexions under a standard load, interpolated by a cubic spline
(the "spline-prescribed" knee; an effect that changes ligaments or cartilage changes the
table). IK: per frame Gauss-Newton on the primary coordinates (forward-difference Jacobian of
the weighted marker residuals, secondary coordinates from the table), warm-started from the
previous frame. Kinematics: zero-lag Butterworth low-pass and spline derivatives
(:mod:`readysim_mj.so.inputs`). ID: :func:`readysim_mj.so.inverse_dynamics`. SO: activations
minimise sum a^2 + w sum x_res^2 subject to the torques of the primary leg coordinates (QP,
DAQP), with lower bounds = the activation floor; a compliant tendon (strain ``tendon_strain``
at F0) is handled by sequential linearisation of the Hill tendon force in activation.
A stage whose inputs an effect does not touch is reused from a cached run (``reuse``).
A deformable knee (``extra['knee_deformable_share']`` = s > 0): the secondary coordinates are
prescribed + s (settled - prescribed), settled per frame under the prescribed-knee run's poses,
muscle forces and plate loads (:mod:`readysim_mj.gap.deform`); IK, ID and SO then run on them
(the SO's coupling keeps the prescription's slope: the settled offset is taken as independent of
flexion).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from readysim_mj.errors import ModelError, SolverError
from readysim_mj.gap.channels import ChannelSet

__all__ = [
    "RunInputs",
    "RunOutput",
    "STAGES",
    "TORQUE_COORDS",
    "KNEE_COORDS",
    "make_inputs",
    "knee_table",
    "marker_positions",
    "run_pipeline",
]

STAGES = ("knee", "ik", "id", "so")
TORQUE_COORDS = ("hip_flex_r", "hip_add_r", "hip_rot_r", "knee_flex_r", "ankle_flex_r")
KNEE_COORDS = ("knee_flex_r", "knee_add_r", "knee_rot_r", "knee_tx_r", "knee_ty_r", "knee_tz_r")
PRIMARY = ("pelvis_tilt", "pelvis_list", "pelvis_rot", "pelvis_tx", "pelvis_ty", "pelvis_tz",
           "hip_flex_r", "hip_add_r", "hip_rot_r", "knee_flex_r", "ankle_flex_r")
KNEE_GRID = tuple(np.round(np.linspace(-0.1, 1.6, 7), 4))
_TABLE_CACHE: dict[str, np.ndarray] = {}


@dataclass(frozen=True, eq=False)
class RunInputs:
    """Inputs and modelling choices of one run.

    model/meta: MjModel and package metadata (effects copy the model before editing it);
    time (n,) s; markers (n, K, 3) m measured (NaN = missing) for marker_names (K,), with IK
    weights marker_weight (K,); marker_offset (K, 3) m and marker_sta (K, 3) m per rad of knee
    flexion, both in the marker's body frame; loads: readysim_mj.so.ExternalLoadSet (ground
    frame points); cop_offset (3,) m added to every load point; hill: HillParams of the muscles
    (muscle_tendons: MuJoCo tendon ids); activation_floor (M,); tendon_strain: tendon strain at
    F0 (0 = rigid tendon); knee_load: the settle load of the knee table; cutoff_hz of the
    kinematics filter."""

    model: Any
    meta: dict[str, Any]
    time: np.ndarray
    markers: np.ndarray
    marker_names: tuple[str, ...]
    marker_weight: np.ndarray
    marker_offset: np.ndarray
    marker_sta: np.ndarray
    loads: Any
    cop_offset: np.ndarray
    hill: Any
    muscle_tendons: np.ndarray
    activation_floor: np.ndarray
    tendon_strain: float = 0.0
    knee_load: Any = None
    cutoff_hz: float = 6.0
    extra: dict[str, Any] = field(default_factory=dict)

    def replace(self, **kw: Any) -> RunInputs:
        return dataclasses.replace(self, **kw)

    @property
    def cmap(self):
        from readysim_mj.mjcf.coords import CoordinateMap

        return CoordinateMap.from_meta(self.meta, self.model)


@dataclass(frozen=True, eq=False)
class RunOutput:
    """A run: predicted channel groups and the stage intermediates (q (n, nc) coordinates,
    tau (n, nc) ID forces, activation (n, M), muscle_force (n, M))."""

    channels: dict[str, ChannelSet]
    q: np.ndarray
    tau: np.ndarray
    activation: np.ndarray
    muscle_force: np.ndarray
    table: np.ndarray
    knee_settle: Any = None


def make_inputs(pkg: Any, time: np.ndarray, markers: np.ndarray | None, loads: Any,
                marker_names: Sequence[str] | None = None) -> RunInputs:
    """Baseline RunInputs of a ModelPackage (markers from meta['markers'] when not named)."""
    from readysim_mj.mjcf.default_model import standard_load
    from readysim_mj.so.problem import _muscle_params

    meta = pkg.meta
    mk = {m["name"]: m for m in meta.get("markers", [])}
    names = tuple(marker_names) if marker_names is not None else tuple(mk)
    for n in names:
        if n not in mk:
            raise ModelError(f"marker {n!r} is not in the model's marker set")
    muscles = [m for m in meta.get("muscles", []) if m.get("applies_force", True)]
    tids = np.array([mujoco.mj_name2id(pkg.model, mujoco.mjtObj.mjOBJ_TENDON, m.get("tendon", m["name"]))
                     for m in muscles], int)
    if np.any(tids < 0):
        raise ModelError("a muscle names a tendon absent from the MJCF")
    n, k = len(time), len(names)
    xyz = np.full((n, k, 3), np.nan) if markers is None else np.asarray(markers, float)
    return RunInputs(
        model=pkg.model, meta=meta, time=np.asarray(time, float), markers=xyz, marker_names=names,
        marker_weight=np.array([float(mk[n].get("weight", 1.0)) for n in names]),
        marker_offset=np.zeros((k, 3)), marker_sta=np.zeros((k, 3)), loads=loads,
        cop_offset=np.zeros(3), hill=_muscle_params(list(muscles)), muscle_tendons=tids,
        activation_floor=np.zeros(len(muscles)), knee_load=standard_load())


# ------------------------------------------------------------------------------ knee table


def contact_law(inp: RunInputs) -> str:
    """The knee solver's contact law of a run: ``extra['contact_law']`` ("auto" by default:
    MuJoCo's contact of primitive pairs, the elastic foundation of contact meshes; "ef": the
    elastic foundation everywhere, as a twin's truth uses it for a withheld contact effect)."""
    return str(inp.extra.get("contact_law", "auto"))


def _table_key(model: Any, load: Any, law: str = "auto", contact: Any = None) -> str:
    h = hashlib.sha1()
    for arr in (model.tendon_stiffnesspoly, model.tendon_lengthspring, model.pair_solref,
                model.pair_solimp, model.body_mass):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(repr(load).encode())
    h.update(repr((law, (contact or {}).get("ef_modulus_scale", 1.0))).encode())
    return h.hexdigest()


def knee_table(inp: RunInputs) -> np.ndarray:
    """Settled coordinates (len(KNEE_GRID), nc) on the knee-flexion grid (cached per model
    stiffness, load and contact law). Models without the built-in settle keep their default
    coordinates."""
    from readysim_mj.mjcf.default_model import SECONDARY, settle_path

    cmap = inp.cmap
    law = contact_law(inp)
    key = _table_key(inp.model, inp.knee_load, law, inp.meta.get("contact"))
    if key in _TABLE_CACHE:
        return _TABLE_CACHE[key].copy()
    if not all(s in cmap.coordinates for s in SECONDARY) or inp.model.npair == 0:
        tab = np.tile(cmap.defaults, (len(KNEE_GRID), 1))
        tab[:, cmap.index("knee_flex_r")] = KNEE_GRID
    else:
        tab = np.array(settle_path(inp.model, cmap, KNEE_GRID, inp.knee_load, contact=law,
                                   contact_meta=inp.meta.get("contact")))
    _TABLE_CACHE[key] = tab
    return tab.copy()


def _secondary_fn(table: np.ndarray, cmap: Any):
    from scipy.interpolate import CubicSpline

    from readysim_mj.mjcf.default_model import SECONDARY

    sec = [cmap.index(s) for s in SECONDARY if s in cmap.coordinates]
    spl = CubicSpline(np.array(KNEE_GRID), table[:, sec], axis=0) if sec else None

    def fill(q: np.ndarray, flex: np.ndarray | float) -> np.ndarray:
        if spl is not None:
            q[..., sec] = spl(np.clip(flex, KNEE_GRID[0], KNEE_GRID[-1]))
        return q

    return fill


def _secondary_slope(table: np.ndarray, cmap: Any, flex: np.ndarray) -> np.ndarray:
    """d q / d knee_flex (n, nc) of the prescribed knee: the knee table spline's derivative on
    the secondary columns (0 elsewhere; 0 outside the table's flexion range, where it is clamped)."""
    from scipy.interpolate import CubicSpline

    from readysim_mj.mjcf.default_model import SECONDARY

    flex = np.asarray(flex, float)
    out = np.zeros((flex.size, len(cmap.coordinates)))
    sec = [cmap.index(s) for s in SECONDARY if s in cmap.coordinates]
    if sec:
        d = CubicSpline(np.array(KNEE_GRID), table[:, sec], axis=0).derivative()
        inside = (flex >= KNEE_GRID[0]) & (flex <= KNEE_GRID[-1])
        out[:, sec] = d(np.clip(flex, KNEE_GRID[0], KNEE_GRID[-1])) * inside[:, None]
    return out


def _couple(tau: np.ndarray, slope: np.ndarray, ki: int) -> np.ndarray:
    """Generalized forces of the prescribed-knee leg: the knee flexion row gains the secondary
    rows through the coupling, tau_flex + sum_s tau_s dq_s/dflex (virtual work); the secondary
    rows are left as they are (constraint forces of the prescription)."""
    out = np.array(tau, float)
    out[:, ki] = tau[:, ki] + np.sum(tau * slope, axis=1)
    return out


# ------------------------------------------------------------------------------ markers / IK


def _marker_frames(inp: RunInputs) -> tuple[np.ndarray, np.ndarray]:
    model = inp.model
    sids, bids = [], []
    mk = {m["name"]: m for m in inp.meta.get("markers", [])}
    for n in inp.marker_names:
        s = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, mk[n].get("site", f"marker_{n}"))
        if s < 0:
            raise ModelError(f"marker {n!r}: site absent from the MJCF")
        sids.append(s)
        bids.append(int(model.site_bodyid[s]))
    return np.array(sids), np.array(bids)


def marker_positions(inp: RunInputs, q: np.ndarray, data: Any = None) -> np.ndarray:
    """Model marker positions (n, K, 3) at coordinates q (n, nc): site + R (offset + sta * flex)."""
    model, cmap = inp.model, inp.cmap
    data = data or mujoco.MjData(model)
    sids, bids = _marker_frames(inp)
    ki = cmap.index("knee_flex_r")
    q2 = np.atleast_2d(q)
    out = np.zeros((q2.shape[0], len(sids), 3))
    for i, qi in enumerate(q2):
        data.qpos[:] = cmap.qpos(qi)
        mujoco.mj_kinematics(model, data)
        rot = data.xmat[bids].reshape(-1, 3, 3)
        local = inp.marker_offset + inp.marker_sta * qi[ki]
        out[i] = data.site_xpos[sids] + np.einsum("kij,kj->ki", rot, local)
    return out


def _ik(inp: RunInputs, fill, q_init: np.ndarray, iters: int = 6,
        offsets: np.ndarray | None = None) -> np.ndarray:
    """``q_init``: (nc,) start of the first frame, or (n, nc) a start per frame; ``offsets``
    (n, nc): added to the prescribed secondary coordinates of each frame (a settled knee)."""
    model, cmap = inp.model, inp.cmap
    data = mujoco.MjData(model)
    sids, bids = _marker_frames(inp)
    ki = cmap.index("knee_flex_r")
    prim = np.array([cmap.index(c) for c in PRIMARY if c in cmap.coordinates])
    lo, hi = cmap.ranges[prim, 0], cmap.ranges[prim, 1]
    sw = np.sqrt(inp.marker_weight)
    cur = [np.zeros(len(cmap.coordinates))]  # this frame's settled-knee offset
    if offsets is not None:
        prescribed = fill

        def fill(qv: np.ndarray, flex: Any) -> np.ndarray:  # noqa: F811 - prescribed + offset
            prescribed(qv, flex)
            qv += cur[0]
            return qv

    carriers = all(lk.function is None for lk in cmap.links if lk.coordinate is not None)
    adr = np.array([lk.qpos_adr for lk in cmap.links if lk.coordinate is not None], int)
    cix = np.array([cmap.index(lk.coordinate) for lk in cmap.links if lk.coordinate is not None], int)

    def res(qv: np.ndarray, meas: np.ndarray, ok: np.ndarray, refill: bool = True) -> np.ndarray:
        if refill:
            fill(qv, qv[ki])
        if carriers:
            data.qpos[adr] = qv[cix]
        else:
            data.qpos[:] = cmap.qpos(qv)
        mujoco.mj_kinematics(model, data)
        rot = data.xmat[bids].reshape(-1, 3, 3)
        local = inp.marker_offset + inp.marker_sta * qv[ki]
        p = data.site_xpos[sids] + np.einsum("kij,kj->ki", rot, local)
        return ((p - meas) * sw[:, None])[ok].ravel()

    n = inp.markers.shape[0]
    out = np.zeros((n, len(cmap.coordinates)))
    starts = np.asarray(q_init, float)
    q = starts.copy() if starts.ndim == 1 else starts[0].copy()
    for i in range(n):
        if starts.ndim == 2:
            q = starts[i].copy()
        if offsets is not None:
            cur[0] = offsets[i]
        meas = inp.markers[i]
        ok = np.all(np.isfinite(meas), axis=1)
        if ok.sum() < 4:
            raise SolverError(f"IK frame {i}: {int(ok.sum())} markers present, expected >= 4")
        meas0 = np.where(ok[:, None], meas, 0.0)
        r = res(q, meas0, ok)
        for _ in range(iters):
            jac = np.zeros((r.size, prim.size))
            for j, c in enumerate(prim):
                qj = q.copy()
                qj[c] += 1e-6
                jac[:, j] = (res(qj, meas0, ok, c == ki) - r) / 1e-6
            step = np.linalg.lstsq(jac.T @ jac + 1e-8 * np.eye(prim.size), -jac.T @ r, rcond=None)[0]
            qn = q.copy()
            qn[prim] = np.clip(q[prim] + step, lo, hi)
            rn = res(qn, meas0, ok)
            if rn @ rn <= r @ r:
                q, r = qn, rn
            if np.max(np.abs(step)) < 2e-5:
                break
        fill(q, q[ki])
        out[i] = q
    return out


# ------------------------------------------------------------------------------ ID / SO


def _pkg(inp: RunInputs):
    from readysim_mj.mjcf.package import ModelPackage

    return ModelPackage(path=None, model=inp.model, spec=None, meta=inp.meta)


def _kinematics(inp: RunInputs, q: np.ndarray, filtered: bool = True):
    from readysim_mj.so.inputs import Kinematics, differentiate, lowpass

    t = inp.time
    dt = float(np.median(np.diff(t)))
    qf = lowpass(q, dt, inp.cutoff_hz) if filtered and inp.cutoff_hz else q
    qd, qdd = differentiate(t, qf)
    return Kinematics(time=t, coordinates=tuple(inp.cmap.coordinates), q=qf, qdot=qd, qddot=qdd,
                      cutoff_hz=inp.cutoff_hz)


def _loads(inp: RunInputs):
    ld = inp.loads
    if not np.any(inp.cop_offset) or ld.k == 0:
        return ld
    pt = ld.point.copy()
    for k in range(ld.k):
        if ld.point_frame[k] == "ground":
            pt[:, k] += inp.cop_offset
    return dataclasses.replace(ld, point=pt)


def _tendon_params(inp: RunInputs):
    """Hill parameters with a compliant tendon of strain ``tendon_strain`` at F0."""
    from readysim_mj.muscles.curves import TendonForceLengthParams
    from readysim_mj.muscles.hill import hill_params

    h = inp.hill
    cps = tuple((c[0], c[1], c[2], TendonForceLengthParams(strain_at_one_norm_force=float(inp.tendon_strain)))
                for c in h.curve_params)
    return hill_params(h.names, h.max_isometric_force, h.optimal_fiber_length, h.tendon_slack_length,
                       h.pennation_angle_at_optimal, h.max_contraction_velocity,
                       fiber_damping=h.fiber_damping, minimum_activation=h.minimum_activation,
                       maximum_pennation_angle=h.maximum_pennation_angle, rigid_tendon=False,
                       curve_params=cps)


def _so(inp: RunInputs, kin: Any, tau: np.ndarray,
        slope: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Activations (n, M) and muscle forces (n, M) of the torque rows TORQUE_COORDS.

    ``slope`` (n, nc): d q / d knee_flex of the prescribed secondary coordinates; the moment
    arms are then total derivatives -dL/dq through the coupling (a quadriceps pulls the
    patella, whose prescribed motion turns it into a knee extensor), matching ``tau`` coupled by
    :func:`_couple`."""
    import daqp

    from readysim_mj.knee.ligaments import tendon_jacobian
    from readysim_mj.muscles.hill import hill_force
    from readysim_mj.so.inverse_dynamics import id_model, map_state

    idm = id_model(_pkg(inp))
    cmap = inp.cmap
    rows = [cmap.index(c) for c in TORQUE_COORDS if c in cmap.coordinates]
    qpos, qvel, _, J = map_state(idm, kin.q, kin.qdot, kin.qddot)
    if slope is not None:
        ki = cmap.index("knee_flex_r")
        J = J.copy()
        J[:, :, ki] += np.einsum("nqc,nc->nq", J, slope)
    data = mujoco.MjData(idm.model)
    n, m = kin.n, inp.hill.n
    L, V, R = np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, len(rows), m))
    for i in range(n):
        data.qpos[:], data.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_kinematics(idm.model, data)
        mujoco.mj_comPos(idm.model, data)
        mujoco.mj_tendon(idm.model, data)
        TJ = tendon_jacobian(idm.model, data)[inp.muscle_tendons]
        L[i] = data.ten_length[inp.muscle_tendons]
        V[i] = TJ @ qvel[i]
        R[i] = -(TJ @ J[i])[:, rows].T
    rigid = hill_force(inp.hill, L, V, 1.0, tendon="rigid")
    F1 = rigid.active_force * np.cos(rigid.pennation)
    F0 = np.zeros((n, m))
    hc = _tendon_params(inp) if inp.tendon_strain > 0 else None
    nres = len(rows)
    w_res = 1e-4  # reserves: 1 N m per unit control, cost weight (as a^2 terms)
    act, force = np.zeros((n, m)), np.zeros((n, m))
    floor = np.clip(inp.activation_floor, 0.0, 0.99)
    a_prev = np.full((n, m), 0.05)
    passes = 3 if hc is not None else 1
    for _ in range(passes):
        if hc is not None:
            da = 1e-3
            f_lo = hill_force(hc, L, 0.0, np.maximum(a_prev - da, 0.011), tendon="compliant").tendon_force
            f_hi = hill_force(hc, L, 0.0, np.maximum(a_prev - da, 0.011) + 2 * da, tendon="compliant").tendon_force
            slope = (f_hi - f_lo) / (2 * da)
            F0 = 0.5 * (f_lo + f_hi) - slope * np.maximum(a_prev, 0.011)
            F1 = slope
        for i in range(n):
            A = np.hstack([R[i] * F1[i][None, :], np.eye(nres)])
            b = tau[i, rows] - R[i] @ F0[i]
            H = np.diag(np.concatenate([np.full(m, 2.0), np.full(nres, 2.0 * w_res)]))
            f = np.zeros(m + nres)
            lo = np.concatenate([floor, np.full(nres, -1e6)])
            hi = np.concatenate([np.ones(m), np.full(nres, 1e6)])
            bu = np.concatenate([hi, b])
            bl = np.concatenate([lo, b])
            sense = np.concatenate([np.zeros(m + nres, np.int32), np.full(nres, 5, np.int32)])
            x, _, flag, _ = daqp.solve(H, f, np.ascontiguousarray(A), bu, bl, sense)
            if flag != 1:
                raise SolverError(f"SO frame {i}: DAQP exit flag {flag}")
            act[i] = np.asarray(x[:m])
            force[i] = act[i] * F1[i] + F0[i]
        a_prev = act.copy()
    return act, force


# ------------------------------------------------------------------------------ run


def _channels(inp: RunInputs, q: np.ndarray, tau: np.ndarray, act: np.ndarray) -> dict[str, ChannelSet]:
    cmap = inp.cmap
    xyz = marker_positions(inp, q)
    mcols = tuple(f"{n}.{a}" for n in inp.marker_names for a in "xyz")
    kc = tuple(c for c in KNEE_COORDS if c in cmap.coordinates)
    tc = tuple(c for c in TORQUE_COORDS if c in cmap.coordinates)
    nan = np.full
    return {
        "marker": ChannelSet("marker", mcols, ("m",) * len(mcols), xyz.reshape(len(q), -1),
                             nan(len(mcols), np.nan)),
        "kinematics": ChannelSet("kinematics", kc,
                                 tuple("m" if c.split("_")[1].startswith("t") else "rad" for c in kc),
                                 q[:, [cmap.index(c) for c in kc]], nan(len(kc), np.nan)),
        "torque": ChannelSet("torque", tc, ("N m",) * len(tc), tau[:, [cmap.index(c) for c in tc]],
                             nan(len(tc), np.nan)),
        "activation": ChannelSet("activation", tuple(inp.hill.names), ("-",) * inp.hill.n, act,
                                 nan(inp.hill.n, np.nan)),
    }


def run_pipeline(inp: RunInputs, *, q_known: np.ndarray | None = None, start: str = "knee",
                 reuse: RunOutput | None = None) -> RunOutput:
    """Run the stages from ``start`` (earlier ones taken from ``reuse``). ``q_known``: skip IK
    and use these coordinates (their secondary ones refilled from the knee table): the truth
    side of a twin."""
    from readysim_mj.so.inverse_dynamics import inverse_dynamics

    if start not in STAGES:
        raise ModelError(f"unknown pipeline stage {start!r}, expected one of {', '.join(STAGES)}")
    s = STAGES.index(start) if reuse is not None else 0
    cmap = inp.cmap
    table = knee_table(inp) if s <= 0 else reuse.table
    fill = _secondary_fn(table, cmap)
    share = float(inp.extra.get("knee_deformable_share", 0.0))
    settle, offsets = None, None
    if share > 0 and s <= 1:
        settle = _knee_settle(inp, fill, q_known, reuse)
        offsets = share * settle.offsets
    if s <= 1:
        if q_known is not None:
            q = np.array(q_known, float)
            fill(q, q[:, cmap.index("knee_flex_r")])
            if offsets is not None:
                q += offsets
        else:
            q0 = cmap.defaults.copy()
            q = _ik(inp, fill, q0 if reuse is None else reuse.q, offsets=offsets)
    else:
        q = reuse.q
    if s <= 2:
        kin = _kinematics(inp, q)
        ki = cmap.index("knee_flex_r")
        slope = _secondary_slope(table, cmap, kin.q[:, ki])
        tau = _couple(inverse_dynamics(_pkg(inp), kin, _loads(inp)).generalized_forces, slope, ki)
    else:
        kin, tau = _kinematics(inp, q), reuse.tau
        slope = _secondary_slope(table, cmap, kin.q[:, cmap.index("knee_flex_r")])
    act, frc = _so(inp, kin, tau, slope)
    return RunOutput(channels=_channels(inp, q, tau, act), q=q, tau=tau, activation=act,
                     muscle_force=frc, table=table,
                     knee_settle=settle if settle is not None else (reuse.knee_settle if reuse and s > 1 else None))


def _knee_settle(inp: RunInputs, fill, q_known: np.ndarray | None, reuse: RunOutput | None):
    """Per-frame settled knee offsets (:func:`readysim_mj.gap.deform.settle_frames`) at the
    poses and muscle forces of the prescribed-knee run: ``reuse`` (the baseline) when given,
    else a run of ``inp`` without the deformable knee."""
    from readysim_mj.gap.deform import SETTLE_STEP, settle_frames

    if reuse is None:
        extra = {k: v for k, v in inp.extra.items() if k != "knee_deformable_share"}
        reuse = run_pipeline(inp.replace(extra=extra), q_known=q_known)
    q = np.array(reuse.q, float)
    fill(q, q[:, inp.cmap.index("knee_flex_r")])  # prescribed by this run's knee table
    return settle_frames(inp, q, reuse.muscle_force, int(inp.extra.get("knee_settle_step", SETTLE_STEP)))
