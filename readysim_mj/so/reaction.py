"""Tibiofemoral contact force of a rigid-knee static optimization: the knee's joint reaction.

A rigid-knee SO (secondary knee coordinates prescribed, here functions of flexion) chooses muscle
forces but no contact. The contact is what is left of the load the femur must pass to the tibia
once the muscles and ligaments crossing the knee are taken out. In the MuJoCo model the tibia
hangs from the femur by the knee's six joints (dofs ``k``); per frame, with the state mapped from
the coordinates (qpos, qvel, qacc),

    Q_need = (qfrc_inverse - qfrc_ext)[k]     (mj_inverse, constraints off: M qacc + c - passive;
                                               passive = ligament springs, joint damping)
    Q_mus  = sum_i -J_ten,i[k] F_i            muscles crossing the tibiofemoral joint directly
    Q_pt   = F_pt * u_pt,  u_pt = mean over the patellar tendon bundles of -J_ten[k]
    Q_c    = Q_need - Q_mus - Q_pt            the generalized force left to the contact

The quadriceps pull on the patella (a child of the femur), so they reach the tibia only through
the patellar tendon: its force ``F_pt`` is the one whose moment about the knee's flexion hinge
(patella fixed to the femur) equals the quadriceps' knee-extension moment in the SO's own
coupled kinematics, ``F_pt r_pt = sum_q F_q r_q`` (r = -dL/dq_flexion). ``Q_c`` is turned into
the spatial load the femur's condyles put on the tibia, ``[f; m] = (A^T)^-1 Q_c`` with
``A = [jacp; jacr][:, k]`` the tibia's Jacobian at a point O (six independent dofs: invertible).

Compartments (Winby et al. 2009, J Biomech 42:2294, moment balance about the contact points):
the contact acts at a medial point C_m and a lateral point C_l along the tibia's long axis y.
The points come from the model's contact geometry, per frame: the femoral component's mesh
vertices in the tibia frame, split by the sign of z (the tibia's sagittal plane; +z lateral on a
right knee), each side's ``N_LOWEST`` most distal vertices (lowest y) averaged; without a
femoral mesh, the centroids of the tibial insert's mesh halves (fixed). With O = (C_m + C_l) / 2, d = |(C_m - C_l) x y|,
a = (C_m - C_l) x y / d, N = -f . y (compression, positive),

    m_O = m + (P - O) x f,    F_m = N / 2 - (m_O . a) / d,    F_l = N - F_m.

Contact is compressive only: where the lever rule would put one compartment in tension, that
condyle lifts off and the whole compression N goes to the other (``KneeReaction.lift_off``).
The frontal moment left over is then unbalanced here: a real knee would turn in adduction
until its collateral ligaments took it, which a rigid knee whose adduction comes from the
markers cannot. Shear is taken to act at O (no frontal moment). Every force is in N; ``*_bw``
divides by body weight.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from readysim_mj.errors import ModelError, ReadySimError, SolverError

__all__ = [
    "KneeReactionModel",
    "KneeReaction",
    "compartment_split",
    "spatial_load_from_generalized",
    "contact_points_from_mesh",
    "knee_reaction_model",
    "knee_reaction",
    "condyle_points",
]

N_LOWEST = 25


@dataclass(frozen=True)
class KneeReactionModel:
    """What the reaction needs of a model: the tibia body, its six knee dofs (``dofs``), the
    flexion hinge dof, medial/lateral contact points and long axis in the tibia frame (m),
    tendon ids of the muscles crossing the tibiofemoral joint (``direct``: index into the SO's
    muscles), of the patellar muscles (``patellar``) and the patellar tendon bundles
    (``pt_tendons``), and the flexion coordinate's column in the SO coordinates."""

    tibia_body: int
    dofs: tuple[int, ...]
    flexion_dof: int
    flexion_column: int
    medial_point: tuple[float, float, float]
    lateral_point: tuple[float, float, float]
    axis: tuple[float, float, float]
    direct: tuple[int, ...]
    patellar: tuple[int, ...]
    pt_tendons: tuple[int, ...]
    muscle_tendons: tuple[int, ...]
    femur_body: int = -1
    condyle_vertices: np.ndarray | None = None  # (nv, 3) m, femur frame; None: fixed points
    lateral_sign: float = 1.0


@dataclass(frozen=True, eq=False)
class KneeReaction:
    """Per frame (n,): total, medial, lateral compressive contact force (N); force (n, 3) and
    moment (n, 3) of the contact on the tibia at the midpoint O (world, N and N m);
    pt_force (n,) the patellar tendon force (N); body_weight_n; spacing (n,) m, the distance d
    between the contact points across the tibial axis; point (n, 3) m, O in the world;
    lift_off (n,) bool: frames where one condyle lifts off (its lever-rule force was tensile)."""

    time: np.ndarray
    total: np.ndarray
    medial: np.ndarray
    lateral: np.ndarray
    force: np.ndarray
    moment: np.ndarray
    pt_force: np.ndarray
    body_weight_n: float
    spacing: np.ndarray | None = None
    point: np.ndarray | None = None
    lift_off: np.ndarray | None = None

    @property
    def total_bw(self) -> np.ndarray:
        return self.total / self.body_weight_n

    @property
    def medial_bw(self) -> np.ndarray:
        return self.medial / self.body_weight_n

    @property
    def lateral_bw(self) -> np.ndarray:
        return self.lateral / self.body_weight_n


# ------------------------------------------------------------------------------ pure math


def compartment_split(force: np.ndarray, moment: np.ndarray, point: np.ndarray, axis: np.ndarray,
                      medial: np.ndarray, lateral: np.ndarray,
                      lift_off: bool = True) -> tuple[float, float, float]:
    """(total, medial, lateral) compressive force [N] of a contact load on the tibia.

    force (3,) N and moment (3,) N m act on the tibia at ``point`` (3,) m; ``axis`` the tibia's
    long axis (pointing to the femur); ``medial``/``lateral`` the two contact points, all in one
    frame. See the module docstring for the formulas. ``lift_off``: a compartment the lever
    rule puts in tension carries 0 and the other the whole compression (with a positive
    total); False: the lever rule's signed values."""
    f, m, p = (np.asarray(v, float).reshape(3) for v in (force, moment, point))
    y = np.asarray(axis, float).reshape(3)
    ny = np.linalg.norm(y)
    if not ny > 0:
        raise ReadySimError(f"compartment_split: the tibial axis {y} has no length")
    y = y / ny
    cm, cl = np.asarray(medial, float).reshape(3), np.asarray(lateral, float).reshape(3)
    c = np.cross(cm - cl, y)
    d = float(np.linalg.norm(c))
    if not d > 1e-6:
        raise ReadySimError(f"compartment_split: the contact points are {d:.3g} m apart across the "
                            "tibial axis; expected two distinct condyles")
    a = c / d
    o = 0.5 * (cm + cl)
    m_o = m + np.cross(p - o, f)
    total = -float(f @ y)
    med = 0.5 * total - float(m_o @ a) / d
    if lift_off and total > 0:
        med = min(max(med, 0.0), total)
    return total, med, total - med


def spatial_load_from_generalized(jacp: np.ndarray, jacr: np.ndarray, q_gen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(force, moment) at the Jacobian's point whose generalized force on the dofs is ``q_gen``:
    solves [jacp; jacr]^T [f; m] = q_gen (6 dofs, (3, 6) Jacobians)."""
    A = np.vstack([np.asarray(jacp, float), np.asarray(jacr, float)])
    if A.shape != (6, 6):
        raise ReadySimError(f"expected 6 knee dofs (Jacobian 6 x 6), found {A.shape}")
    try:
        w = np.linalg.solve(A.T, np.asarray(q_gen, float))
    except np.linalg.LinAlgError:
        raise ReadySimError("the knee's six dofs do not span a spatial motion of the tibia "
                            "(singular Jacobian)") from None
    return w[:3], w[3:]


# ------------------------------------------------------------------------------ model


def condyle_points(vertices_tibia: np.ndarray, lateral_sign: float = 1.0,
                   n_lowest: int = N_LOWEST) -> tuple[np.ndarray, np.ndarray]:
    """(medial, lateral) contact points [m, tibia frame]: on each side of z = 0, the mean of the
    ``n_lowest`` vertices of lowest y (the femoral condyles' most distal points)."""
    V = np.asarray(vertices_tibia, float)
    lat = lateral_sign * V[:, 2] > 0
    if lat.all() or not lat.any():
        raise ModelError("the femoral contact mesh lies on one side of the tibia's sagittal plane; "
                         "expected a medial and a lateral condyle")
    out = []
    for sel in (~lat, lat):
        side = V[sel]
        k = min(n_lowest, side.shape[0])
        out.append(side[np.argsort(side[:, 1])[:k]].mean(axis=0))
    return out[0], out[1]


def _mesh_vertices(model: Any, geoms: Sequence[int], body: int) -> np.ndarray:
    pts = []
    for g in geoms:
        if int(model.geom_bodyid[g]) != body or int(model.geom_dataid[g]) < 0:
            continue
        mid = int(model.geom_dataid[g])
        a, n = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        v = np.asarray(model.mesh_vert[a:a + n], float)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, model.geom_quat[g])
        pts.append(v @ R.reshape(3, 3).T + model.geom_pos[g])
    return np.vstack(pts) if pts else np.zeros((0, 3))


def contact_points_from_mesh(model: Any, geoms: Sequence[int], body: int,
                             lateral_sign: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(medial, lateral) centroids [m, body frame] of the vertices of ``geoms`` (mesh geoms on
    ``body``), split by the sign of the body-frame z (``lateral_sign`` * z > 0: lateral)."""
    P = _mesh_vertices(model, geoms, body)
    if not P.shape[0]:
        raise ModelError("the tibial contact mesh has no mesh geom on the tibia body")
    lat = lateral_sign * P[:, 2] > 0
    if lat.all() or not lat.any():
        raise ModelError("the tibial contact mesh lies on one side of the tibia's sagittal plane; "
                         "expected a medial and a lateral plateau")
    return P[~lat].mean(axis=0), P[lat].mean(axis=0)


def _joint_dofs(model: Any, body: int) -> list[int]:
    out = []
    for j in range(model.njnt):
        if int(model.jnt_bodyid[j]) == body:
            t = int(model.jnt_type[j])
            n = {0: 6, 1: 3}.get(t, 1)
            out += list(range(int(model.jnt_dofadr[j]), int(model.jnt_dofadr[j]) + n))
    return out


def knee_reaction_model(pkg: Any, muscle_names: Sequence[str], coordinates: Sequence[str], *,
                        tibia: str | None = None, patella: str = "patella_r",
                        flexion: str = "knee_flex_r", tibial_mesh: str | None = None,
                        pt_prefix: str = "PT", qpos: np.ndarray | None = None) -> KneeReactionModel:
    """The reaction model of a converted OpenSim-JAM right knee (package ``pkg``, the SO's
    muscles and coordinates). Muscles are sorted by their tendon Jacobian at ``qpos`` (default
    the package's default pose): nonzero on the tibia's dofs = direct, on the patella's =
    patellar. The tibial mesh: the contact mesh on the tibia (meta['contact']['meshes']).
    ``tibia``: the body the knee's 6 DOFs move, by default the body of the ``flexion`` joint
    (DM.osim: tibia_r; lenhart2015: tibia_proximal_r, which carries the tibial cartilage)."""
    m = pkg.model
    if tibia is None:
        jf = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, flexion)
        if jf < 0:
            raise ModelError(f"the model has no joint {flexion!r}; expected the knee flexion hinge")
        tibia = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.jnt_bodyid[jf]))
    tid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, tibia)
    pid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, patella)
    if tid < 0:
        raise ModelError(f"the model has no body {tibia!r}")
    dofs = _joint_dofs(m, tid)
    if len(dofs) != 6:
        raise ModelError(f"body {tibia!r} has {len(dofs)} joint dofs, expected the 6 of a "
                         "6-DOF knee")
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, flexion)
    if jid < 0 or int(m.jnt_bodyid[jid]) != tid:
        raise ModelError(f"no joint {flexion!r} on {tibia!r}; expected the knee flexion hinge")
    if flexion not in coordinates:
        raise ModelError(f"the SO coordinates lack {flexion!r}")
    meshes = (pkg.meta.get("contact") or {}).get("meshes", [])
    cand = [mm for mm in meshes if isinstance(mm, Mapping) and mm.get("body") == tibia
            and (tibial_mesh is None or mm.get("name") == tibial_mesh)]
    if not cand:
        raise ModelError(f"no contact mesh on {tibia!r} in the package's metadata (meshes: "
                         f"{', '.join(str(mm.get('name')) for mm in meshes) or 'none'}); the "
                         "medial/lateral split needs the tibial contact geometry")
    geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in cand[0].get("geoms", [])]
    side = -1.0 if tibia.endswith("_l") else 1.0
    med, lat = contact_points_from_mesh(m, [g for g in geoms if g >= 0], tid, side)
    fid = int(m.body_parentid[tid])
    fem = [mm for mm in meshes if isinstance(mm, Mapping) and mm.get("body") == m.body(fid).name]
    cverts = None
    if fem:
        fg = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in fem[0].get("geoms", [])]
        V = _mesh_vertices(m, [g for g in fg if g >= 0], fid)
        cverts = V if V.shape[0] else None
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0 if qpos is None else qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_tendon(m, d)
    from readysim_mj.knee.ligaments import tendon_jacobian

    TJ = tendon_jacobian(m, d)
    pdofs = _joint_dofs(m, pid) if pid >= 0 else []
    tend, direct, patellar = [], [], []
    by_name = {mu["name"]: mu for mu in pkg.meta.get("muscles", [])}
    for i, name in enumerate(muscle_names):
        mu = by_name.get(name)
        t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, (mu or {}).get("tendon", name))
        if t < 0:
            raise ModelError(f"muscle {name!r} has no tendon in the MJCF")
        tend.append(t)
        if np.any(np.abs(TJ[t, dofs]) > 1e-9):
            direct.append(i)
        elif pdofs and np.any(np.abs(TJ[t, pdofs]) > 1e-9):
            patellar.append(i)
    pts = []
    for li in pkg.meta.get("ligaments", []):
        if str(li["name"]).startswith(pt_prefix) and li.get("applies_force", True):
            t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, li["name"])
            if t >= 0 and np.any(np.abs(TJ[t, dofs]) > 1e-9):
                pts.append(t)
    if patellar and not pts:
        raise ModelError(f"the quadriceps insert on {patella!r} but no patellar tendon bundle "
                         f"(ligaments named {pt_prefix}*) joins it to {tibia!r}")
    return KneeReactionModel(
        tibia_body=tid, dofs=tuple(dofs), flexion_dof=int(m.jnt_dofadr[jid]),
        flexion_column=list(coordinates).index(flexion),
        medial_point=tuple(float(x) for x in med), lateral_point=tuple(float(x) for x in lat),
        axis=(0.0, 1.0, 0.0), direct=tuple(direct), patellar=tuple(patellar),
        pt_tendons=tuple(pts), muscle_tendons=tuple(tend), femur_body=fid,
        condyle_vertices=cverts, lateral_sign=side)


def knee_reaction(krm: KneeReactionModel, idm: Any, kin: Any, loads: Any, muscle_force: np.ndarray,
                  body_weight_n: float, *, ligaments: bool = True) -> KneeReaction:
    """Contact force per frame of ``kin`` (the SO's kinematics on ``idm``, an IDModel), under
    ``loads`` (sampled at kin.time) and the SO's ``muscle_force`` (n, M) N. ``ligaments``
    False: the passive forces (ligament springs, joint damping) are left out of the balance
    (slack ligaments, as Winby et al. 2009), i.e. ``Q_need`` = (qfrc_inverse + qfrc_passive -
    qfrc_ext)[k]."""
    from readysim_mj.knee.ligaments import tendon_jacobian
    from readysim_mj.so.inverse_dynamics import external_generalized_force, map_state

    n = kin.n
    F = np.asarray(muscle_force, float)
    if F.shape != (n, len(krm.muscle_tendons)):
        raise ModelError(f"muscle forces {F.shape}, expected ({n}, {len(krm.muscle_tendons)})")
    m = idm.model
    d = mujoco.MjData(m)
    qpos, qvel, qacc, J = map_state(idm, kin.q, kin.qdot, kin.qddot)
    k = list(krm.dofs)
    tend = np.array(krm.muscle_tendons, int)
    direct, pat = list(krm.direct), list(krm.patellar)
    pts = list(krm.pt_tendons)
    cm, cl, ax = (np.array(v) for v in (krm.medial_point, krm.lateral_point, krm.axis))
    out = {key: np.zeros(n) for key in ("total", "medial", "lateral", "pt", "spacing")}
    fo, mo, po = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    lifted = np.zeros(n, bool)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for i in range(n):
        d.qpos[:], d.qvel[:], d.qacc[:] = qpos[i], qvel[i], qacc[i]
        mujoco.mj_inverse(m, d)
        ext = external_generalized_force(idm, d, loads, i)
        q_need = (d.qfrc_inverse - ext)[k]
        if not ligaments:
            q_need = q_need + d.qfrc_passive[k]
        TJ = tendon_jacobian(m, d)
        q_mus = -(TJ[tend[direct]][:, k].T @ F[i, direct]) if direct else np.zeros(6)
        f_pt = 0.0
        q_pt = np.zeros(6)
        if pat:
            r_q = -(TJ[tend[pat]] @ J[i][:, krm.flexion_column])  # coupled extension arms
            u = -TJ[pts].mean(axis=0)
            r_pt = float(u[krm.flexion_dof])
            if abs(r_pt) < 1e-5:
                raise SolverError(f"frame {i}: the patellar tendon has no moment arm about "
                                      "the knee flexion hinge")
            f_pt = float(r_q @ F[i, pat]) / r_pt
            q_pt = f_pt * u[k]
        q_c = q_need - q_mus - q_pt
        R = d.xmat[krm.tibia_body].reshape(3, 3)
        x0 = d.xpos[krm.tibia_body]
        if krm.condyle_vertices is not None:
            Rf = d.xmat[krm.femur_body].reshape(3, 3)
            vw = d.xpos[krm.femur_body] + krm.condyle_vertices @ Rf.T
            cm, cl = condyle_points((vw - x0) @ R, krm.lateral_sign)
        wm, wl = x0 + R @ cm, x0 + R @ cl
        o = 0.5 * (wm + wl)
        mujoco.mj_jac(m, d, jacp, jacr, o, krm.tibia_body)
        f, mom = spatial_load_from_generalized(jacp[:, k], jacr[:, k], q_c)
        tot, med, lat = compartment_split(f, mom, o, R @ ax, wm, wl)
        lifted[i] = tot > 0 and (med == 0.0 or lat == 0.0)
        out["total"][i], out["medial"][i], out["lateral"][i], out["pt"][i] = tot, med, lat, f_pt
        out["spacing"][i] = float(np.linalg.norm(np.cross(wm - wl, R @ ax)))
        fo[i], mo[i], po[i] = f, mom, o
    return KneeReaction(time=np.asarray(kin.time, float).copy(), total=out["total"],
                        medial=out["medial"], lateral=out["lateral"], force=fo, moment=mo,
                        pt_force=out["pt"], body_weight_n=float(body_weight_n),
                        spacing=out["spacing"], point=po, lift_off=lifted)
