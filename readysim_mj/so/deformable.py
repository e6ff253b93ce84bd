"""Deformable-knee static optimization: activations and the knee's secondary coordinates per frame.

Unknowns per frame: activations a (M,) in [0, 1], reserve controls x (R,) and the secondary
coordinates q_s (``secondary_names(meta)``: 5 tibiofemoral + 6 patellofemoral on lenhart2015).
With muscle tensions F = a F1 + P (``readysim_mj.so.problem``), the generalized force balance of
every coordinate is

    T(q_s, F) - G x = 0,     T(q_s, F) = tau_s(q) + e + (dL/dq)^T F,

tau_s(q) = J^T qfrc_inverse(q, 0, 0) the static generalized force of the knee model (gravity,
minus ligament and joint springs, minus cartilage contact and limit forces: the quantity
``readysim_mj.knee.equilibrium`` balances) and e = tau_ID - J^T qfrc_inverse_nc(q_IK, 0, 0) the
frame's inertial and external-load share from inverse dynamics (held in coordinate space: the
secondary motion moves the loads' points by millimetres). Primary rows are the SO's
constraints (reserves act there only); secondary rows are the knee's equilibrium (no reserves).

Default method 'polished': the 'equilibrate' alternation below, then, when it has not converged,
the 'reduced' SLSQP from its result (``_polished_loop``). Method 'reduced': the secondary
coordinates are a function of the activations, q_s(z), the knee solver's equilibrium under the
tensions of z, so the unknowns are z = [a, x]: min sum |s z + o|^p subject to the primary
residual r_p(z) = 0, with d r_p / d z through K by the implicit function theorem
(``_condense``) and SLSQP's quasi-Newton model of the Lagrangian for the curvature a
linearisation misses (the moment arms move as the knee deforms under the muscle forces);
converged at a feasible iterate after ``REDUCED_CALM`` SLSQP steps that change the activations
by < tol_activation and the cost by < tol_activation^2 (SLSQP's own test also wants the
constraint violation below its ftol, which the knee solves' tolerance keeps out of reach).
Alone, from a warm start with the quadriceps off, SLSQP stays there: with the patellar ligament
slack the derivative gives the quadriceps no knee moment arm (a kink of the tension-only
bundles), so that corner is a local optimum; the alternation's knee re-settles under the
proposed tensions step over it, hence the order. The alternation too can converge there from
a warm start (the derivative sees no moment arm in either), so a warm frame whose reserves on
muscle-crossed coordinates carry more than ``LEAN_RETRY`` also runs from the cold start, and
the better result (converged first, then the lower cost) is kept (``_reserve_lean``).
The alternation's QP has its secondary rows eliminated the same way (``CONDENSE``): a box on
the predicted secondary step (``TRUST_MAX``, 5 mm) kept the QP from the step a quadriceps needs
to tighten a patellar ligament near slack, so the QP left the knee's extension moment to the
1 N m reserve (measured on lenhart2015 overground_17, session-4 default: knee_flex_r reserve
up to 32.5 N m over 1.365-1.565 s with the quadriceps at 0 N, frames reported 'converged').
Measured there (serial chain 1.305-1.425 s, 7 frames): 'polished' converges all 7 with the
quadriceps on from 1.345 s (vastus medialis 183-560 N, knee reserve <= 0.2 N m, PF 0.25-0.80
BW) at 12-56 s CPU a frame; 'reduced' alone from the chain converges onto the quadriceps-off
corner (knee reserve 13-32 N m). The QP cost there was dominated by the pelvis residuals (their
1 N reserves carry the loads' dynamic inconsistency, 50-300 N, and no muscle acts on them), so
a relative cost test is blind to the muscles: the "flat optimum" an earlier version of these
notes described (cost within 3e-6 relative) was that. They were also a lever: the gravity of the
displaced shank and patella moves the pelvis rows by a fraction of a N m, which a 100 N residual
squares into cost (measured at 1.725 s: the converged optimum paid 1.47 more in activations,
the biceps femoris short head against the vasti, TF 5.52 BW, to lower the pelvis residuals'
cost by 5.8). So the rows no muscle crosses (pelvis, left leg, trunk, arms on lenhart2015)
leave the optimisation, their reserves pinned by their own balance at the solution
(``_free_rows``, ``_fill_free``), as a rigid SO's residuals are: at 1.705-1.745 s, TF 2.3-2.6
BW instead of 5.05-5.52. (An earlier try gave those reserves zero weight instead; its run only
looked stuck: the default chunk of 32 frames had given one worker 32 of the 34 frames.)
The chain's first frames (heel strike, cold started) then run out of their budget while the
frames after them converge, so ``deformable_frames`` ends with backward passes (``BACKWARD``,
``_backward``): an unconverged frame whose successor converged is solved again warm from it.
Late stance (1.725-1.845 s) failed in the chain with the quadriceps off and the patella barely
loaded (PF 0.006-0.03 BW): the basin the chain carried into them. A restart pass (``RESTART``,
``_restart``) solves each run of unconverged frames again as one chain from a cold start at the
converged frame before it. In ``validate so-healthy`` (75 s budget, 2 workers) the chain from a
cold 1.705 s converged all 8 frames 1.705-1.845 s (1.4-155 s CPU each; PF 0.004-0.31 BW, TF
2.3-3.2 BW), so all 34 stance frames converged (6 of them by backward passes).

An activation floor (``SOSettings.min_activation``; ``validate so-healthy`` takes the 0.01
lenhart2015.osim declares) keeps the patella seated: with the quadriceps off nothing holds it
in the trochlea, the knee's only equilibrium has it rolled off (lenhart2015 overground_17 at
1.305-1.325 s: pf_flex 1.1-1.3 rad, 0.2 rad seated), and from there no knee solve under a
small quadriceps force converged, so the QP's activations oscillated between the two branches
(proposals 0.006-0.09, the vasti off and on): with no floor 29 of the 34 stance frames
converged in 70 minutes on 2 cores, with 0.01 all 34 in the warm chain alone, in 112 s
(measured). A knee solve inside a frame that does not converge (or raises) is continued in
the load from the frame's converged equilibria (``_settle``, ``CONTINUATION``).

Method 'equilibrate' (``solve_frame_deformable(..., method="equilibrate")``): the
secondary coordinates are always the knee solver's equilibrium
(:func:`readysim_mj.knee.equilibrium.solve_secondary`, analytic contact stiffness, 0.1 N /
0.01 N m) under the current tensions and the frame's inertial/external share; the first one
settles the IK secondary values (deep in contact) under the start tensions. Each iteration
forms K (below), solves the QP of step 2 for new activations (its secondary step only a
prediction, |dq| <= ``TRUST_MAX``), applies the activation change under-relaxed (halved when
the change reverses direction, down to ``RELAX_MIN``: the rough contact makes the QP's
proposals oscillate) and re-settles the knee from q_s + dq. Far from the fixed point (activation
change > ``SETTLE_FAR_DA``) the knee solve is capped at ``SETTLE_ITER_FAR`` iterations.
Converged (strict) when the knee solve converged, the secondary residual (this module's own
evaluation) is within eq_tol_force / eq_tol_torque, the primary residual within residual_tol
and the QP's proposed activation change < tol_activation. A frame that meets the equilibrium
and primary tolerances for ``FEASIBLE_STALL`` linearisations while the activation proposals keep
moving stops with ``converged=False`` and a status starting "equilibrium met" (the physically
feasible frame with the smallest activation proposal change is returned): feasible, not
optimal to tol_activation. Measured on lenhart2015 overground_17 (see the report of the
change): the SQP below stalls at 14-1500x the tolerance; the alternation meets the strict
tolerances on the frames it converges.

Both 'equilibrate' and 'trust' (below) form K with the tensions following the fibre lengths
at the current activations (``K_AT_ACTIVATIONS``: the derivative the activation update needs;
the 'sqp' method keeps the tensions fixed), and a cold-started frame takes its first
activations from a QP at its start pose before the first knee solve (``COLD_QP_FIRST``: a knee
solve under passive tensions alone leaves the unloaded patella on its soft modes and stalls).
The warm chain can carry a worse local optimum along the stance (measured on lenhart2015
overground_17 at 1.505 s: both starts converge strictly, cost 8473.5 warm with the quadriceps
off and PF 0.014 BW, 8217.9 cold with PF 0.377 BW). With ``TWO_STARTS`` a warm-started frame
also runs from the cold start and keeps the better result (converged before feasible before
the rest, then the lower cost; ``frame_work_limit`` applies to each start). Measured over the
34 stance frames (2 workers): the chain moves to the quadriceps-on basin (PF 0.3-1.0 BW from
1.365 s) but converges strictly on 7 of 34 frames instead of 14, at 17.3 s CPU per frame
(median) instead of 3.07 s; off by default until the activation fixed point converges in that
basin.
These measurements (and the ones below) were taken with the boxed, uncondensed QP
(``CONDENSE`` off): the quadriceps-off optimum of the warm chain was the knee reserve's (above).
Earlier notes of the frames that stay "equilibrium met": with the cost printed per linearisation
it held within 3e-6 relative while the proposals moved activations by 0.001-0.004 (the pelvis
residuals' share, above); an optimality stop at relative cost change < 1e-4 moved 1.365 s to
the quadriceps-on side (TF 3.52 BW, PF 0.56 BW, cost 13468.6 vs 13641.9: the difference is
the knee reserve's 13.2 N m squared). A bound
of 1 mm on the predicted secondary step with 30 feasible linearisations instead of 10
converges 13 of 34 frames (not 14), two of them lose the equilibrium (1.905, 1.925 s), 7.7 s
CPU per frame: not adopted.
No method puts a reserve on a secondary row (``_qp_rows``): the knee solver has none there, so
the QP's predictions leant on reserves the knee never applied (measured on lenhart2015
overground_17, 34 stance frames, with the two changes above: primary residual max 78.7 ->
0.072 N m, secondary residual max 1.22 -> 0.098, no frame left infeasible; 7.95 -> 3.07 s CPU
per frame, median).

Method 'trust': a trust-region SQP in the reduced space of settled knees: every iterate is a
knee equilibrium (solved to ``SETTLE_TIGHT`` of the tolerances, re-settled under its own
tensions), the QP's activation step is boxed (doubling after good steps, a quarter of the
refused step after bad ones) and accepted on the l1 merit cost + ``MERIT_MU`` x the residuals'
excess over the QP's bands (primary rows within ``BAND_FRACTION`` x residual_tol, secondary rows
exact, the predicted secondary step weighted ``STEP_WEIGHT_TRUST`` and the slack
``SLACK_WEIGHT_TRUST`` so that the step is the knee's response, not a lever along the patella's
soft modes). Measured on lenhart2015 overground_17 (4 warm-chained mid-stance frames, 1.505-
1.565 s): it never accepts a worse iterate, but all four stall (the trust region collapses)
with the QP's full proposal still moving the activations by 0.006-0.06 (the refused steps'
primary residuals miss the linear prediction by ~0.02 N m), at twice the CPU of 'equilibrate'
(1 of the 4 strict, the others 'equilibrium met' at proposals 0.0018-0.0028), whose TF loads it
matches within 0.11 BW; it is not the default.

Method 'sqp' (the former default), sequential linearisation (a trust-region SQP), per
iteration k at q_s^k:

1. K = dT/dq_s (all coordinates x secondary) by forward differences at the current tensions,
   with a secant step ``_FD`` = 50 um / 50 urad: the cartilage contact force of the converted
   meshes is rough below ~10 um (second differences of hundreds of N over 10 um steps), so a
   1 um derivative misleads the steps;
2. one QP in z = [a, x, dq, sigma]: every constrained coordinate's row linearised in dq,
   -D^T F1 a + G x - K dq (+ sigma on secondary rows) = tau + D^T P, |dq_j| within the trust
   region, cost sum |F_i / ...|^p + reserves + (STEP_WEIGHT dq)^2 + (SLACK_WEIGHT sigma)^2 (the
   slack keeps the QP feasible); the muscles thus act through the secondary motion too (a
   quadriceps inserting on a free patella extends the knee through the patellar ligament);
3. the step is taken when the true residual merit sum r_p^2 + sum (r_s scaled)^2 at
   (q_s + dq, a, x) is below ``NONMONOTONE`` x the current one (the best iterate is kept),
   else the trust region shrinks;
4. converged when the secondary residuals are within eq_tol_force / eq_tol_torque, the primary
   residual within residual_tol and the activations changed by < tol_activation.

A frame that does not converge in ``max_outer`` iterations returns its best iterate with
``converged=False`` and the reason in 'status'. Frames run through
:func:`readysim_mj.parallel.run_frames` (model loaded once per worker; a frame warm-starts from
its predecessor in the chunk), so the results do not depend on the executor.

The static forces are evaluated on this module's own copy of the package's model, not
through the knee solver's private state, with the knee solver's contact law: the elastic
foundation of the contact meshes (:mod:`readysim_mj.knee.ef_forces`) where every pair names
two, else MuJoCo's contact of the model's pairs (every explicit pair).
"""

from __future__ import annotations

import contextvars
import copy
import logging
import math
import os
import shutil
import time as _time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from readysim_mj import work
from readysim_mj.errors import ModelError, ReadySimError, SolverError
from readysim_mj.knee.kinematics import side_loads

_log = logging.getLogger(__name__)

__all__ = [
    "DeformableModel",
    "deformable_model",
    "solve_frame_deformable",
    "deformable_frames",
    "deformable_task",
    "deformable_init",
    "deformable_frame",
    "contact_pair_roles",
    "body_weight_n",
    "ContactLoad",
]

_LS = 0.05  # m: rotations count as rad x this length (and torques / this length as forces)
_FD = 5e-5  # m or rad: a secant step, longer than the contact roughness (see module docs)
TRUST_COLD = 0.002  # m: first trust region of a cold-started frame
TRUST0 = 0.001  # m: first trust region of a warm-started frame
TRUST_MAX = 0.005  # m
STEP_WEIGHT = 10.0  # cost weight on the secondary step (per m): keeps the QP strictly convex
SLACK_WEIGHT = 30.0  # cost weight on the secondary rows' slack (per N)
SETTLE_FAR_DA = 0.05  # activation change above which the knee solve is capped (equilibrate)
SETTLE_ITER_FAR = 20  # its iteration cap there
SETTLE_RESTARTS = 1  # perturbed restarts of a knee solve that stalls (equilibrate)
FORCE_PASSES = 3  # re-settles under the tensions at the settled pose (equilibrate)
ADAPT_TRUST_EQ = False  # adapt the predicted-step trust region to K's prediction quality
TRUST_MIN_EQ = 5e-5  # m: the smallest trust region on the predicted step (equilibrate)
FEASIBLE_STALL = 10  # equilibrate: feasible linearisations without settled activations -> stop
POLISH_AFTER = FEASIBLE_STALL  # polished: feasible linearisations of the alternation before SLSQP
#   takes over (measured on lenhart2015 overground_17, 1.305-1.425 s: 3 leaves two of 7 frames
#   unconverged, one at the 300 s budget; 10 converges all 7)
FEASIBLE_PREFIX = "equilibrium met"  # status of a feasible frame whose activations did not settle
RELAX_MIN = 0.05  # the smallest under-relaxation of the activation update (equilibrate)
NONMONOTONE = 1.5  # a step may raise the merit by this factor (the contact force is rough)
K_AT_ACTIVATIONS = True  # equilibrate: K with the tensions following the fibre lengths
DEFAULT_METHOD = "polished"  # solve_frame_deformable's method when none is given
STEP_WEIGHT_TRUST = 300.0  # trust: cost weight on the predicted secondary step (per m): 1 mm
#   costs as much as 0.3 activation; the step is the knee's response, not a lever along the
#   patella's soft modes
SLACK_WEIGHT_TRUST = 1e4  # trust: cost weight on the secondary rows' slack (per N): a cheap
#   slack lets the step slide along the soft modes the rows would forbid
BAND_FRACTION = 0.5  # trust: the QP's primary rows within this fraction of residual_tol
MERIT_MU = 10.0  # trust: l1 penalty on the residuals in the merit, per N m (rotations) or N
TRUST_A0 = 0.1  # trust: first trust region on the activation step (warm start)
TRUST_A_MIN = 1e-4  # trust: the trust region below which a frame stops as stalled
SETTLE_TIGHT = 0.1  # trust: knee solves to this fraction of the equilibrium tolerances (the
#   primary residuals follow the settled pose: a looser solve makes the merit noisy)
LEAN_RETRY = 2.0  # N m (or N): a warm frame whose reserves on muscle-crossed coordinates carry
#   more than this also runs from the cold start (the better result is kept)
TWO_STARTS = False  # equilibrate/trust: a warm-started frame also runs from the cold start, the
#   better result (converged, then feasible, then lower cost) is kept (off: see module docs)
COLD_QP_FIRST = True  # equilibrate, cold start: the first QP before the first knee solve
REDUCED_FTOL = 1e-6  # reduced: SLSQP's tolerance on the cost change
REDUCED_CALM = 3  # reduced: this many consecutive SLSQP steps with activations changing by
#   < tol_activation and the cost by < tol_activation^2 at a feasible iterate end the solve
#   (measured: SLSQP's own test also wants the constraint violation below its ftol, which the
#   knee solves' tolerance keeps out of reach: 40 iterations at 3e-4 N m, steps <= 5e-5)
BACKWARD = True  # deformable_frames: unconverged frames retried warm from a converged successor
RESTART = True  # deformable_frames: runs of unconverged frames re-solved in a chain from a cold start
FRAME_REVISION = 2  # the frame algorithm's revision, in the checkpoints' fingerprint: raised
#   when a change moves results (2: the knee solves' load continuation), so that --resume refuses
#   a folder of frames an earlier algorithm computed instead of chaining on from them
CONTINUATION = True  # _settle: a failed knee solve is continued in the load from the frame's anchors
ANCHORS_KEPT = 8  # _settle: converged knee equilibria a frame keeps as continuation starts
CONTINUE_TRIES = 2  # _settle: anchors a failed knee solve is continued from
CONTINUE_STEP = 0.25  # _settle: first step of the continuation's load parameter
CONTINUE_MIN_STEP = 1.0 / 32  # _settle: the step below which a continuation gives up
CONTINUE_ITER = 30  # _settle: iteration cap of a continuation's intermediate solve
MAX_CONTINUATIONS = 12  # _settle: continuations per frame (all its starts together)
CONDENSE = True  # equilibrate: the QP's secondary rows eliminated through K_ss (see module docs)


@dataclass(frozen=True, eq=False)
class DeformableModel:
    """A deformable-mode SO model: the rigid SOModel, the package (for the knee solver), the
    secondary coordinate indices, the primary rows constrained by the SO, the ligament names,
    the TF and PF contact pair names (comma-separated, '' when absent) and the body weight (N)."""

    som: Any
    pkg: Any
    secondary_names: tuple[str, ...]
    sec: np.ndarray
    prim_rows: np.ndarray
    rot: np.ndarray
    ligament_names: tuple[str, ...]
    tf_pair: str
    pf_pair: str
    body_weight_n: float
    lower: np.ndarray
    upper: np.ndarray
    cold_start: np.ndarray | None = None


def contact_pair_roles(meta: Mapping[str, Any]) -> tuple[str, str]:
    """(tibiofemoral pairs, patellofemoral pairs) of the package's contacts, each a
    comma-separated list of pair names ('' when absent): a pair whose name or meshes mention
    the patella (or whose name starts with 'pf') is PF, every other one TF. The built-in model
    has one pair per compartment (tf_medial, tf_lateral; pf_medial, ...): their loads add up."""
    tf: list[str] = []
    pf: list[str] = []
    for p in (meta.get("contact") or {}).get("pairs", []):
        text = " ".join(str(p.get(k, "")) for k in ("name", "target", "casting")).lower()
        (pf if "patell" in text or str(p.get("name", "")).startswith("pf") else tf).append(str(p["name"]))
    return ",".join(tf), ",".join(pf)


def body_weight_n(pkg: Any) -> float:
    """Total mass (``meta['provenance']['total_mass_kg']`` or the bodies' sum) x |gravity|."""
    prov = pkg.meta.get("provenance", {}) or {}
    m = prov.get("total_mass_kg") or float(np.sum(pkg.model.body_mass))
    g = float(np.linalg.norm(pkg.model.opt.gravity)) or 9.80665
    return float(m) * g


def deformable_model(pkg: Any, reserves: Sequence[Any] | None = None, settings: Any = None,
                     *, som: Any = None) -> DeformableModel:
    """DeformableModel of a ModelPackage with secondary coordinates (ModelError without)."""
    from readysim_mj.knee.equilibrium import secondary_names
    from readysim_mj.so.problem import SOSettings, so_model

    settings = settings or SOSettings(mode="deformable")
    som = som or so_model(pkg, reserves, settings)
    names = secondary_names(pkg.meta)
    if not names:
        raise ModelError("deformable SO needs a package with secondary knee coordinates "
                         "(meta['coordinates'][i]['role'] == 'secondary'); found none",
                         getattr(pkg, "path", None))
    coords = som.idm.coordinates
    missing = [n for n in names if n not in coords]
    if missing:
        raise ModelError(f"secondary coordinates {missing} are not coordinates of the model")
    sec = np.array([coords.index(n) for n in names], int)
    prim = np.array([r for r in som.rows if r not in set(sec.tolist())], int)
    rot = np.array([som.idm.motion_types[j] != "translational" for j in sec])
    tf, pf = contact_pair_roles(pkg.meta)
    ligs = tuple(lg["name"] for lg in pkg.meta.get("ligaments", []))
    cmap = pkg.coordinate_map()
    defaults = {c["name"]: c.get("default", 0.0) for c in pkg.meta["coordinates"]}
    if settings.cold_start not in ("default", "kinematics"):
        raise ReadySimError(f"cold_start {settings.cold_start!r}, expected 'default' or "
                            "'kinematics'")
    rng = np.array([cmap.ranges[cmap.index(n)] for n in names], float)
    span = rng[:, 1] - rng[:, 0]
    return DeformableModel(som=som, pkg=pkg, secondary_names=names, sec=sec, prim_rows=prim,
                           rot=rot, ligament_names=ligs, tf_pair=tf, pf_pair=pf,
                           body_weight_n=body_weight_n(pkg),
                           lower=rng[:, 0] + 1e-9 * np.maximum(span, 1.0),
                           upper=rng[:, 1] - 1e-9 * np.maximum(span, 1.0),
                           cold_start=(np.array([float(defaults[n]) for n in names])
                                       if settings.cold_start == "default" else None))


# ------------------------------------------------------------------------------- per frame


@dataclass(eq=False)
class _KneeModel:
    """This module's own copy of the package's model with contact on (gravity, ligaments,
    cartilage contact, limits), its data, the coordinate map and the contact bookkeeping."""

    model: Any
    data: Any
    cmap: Any
    lig_ids: np.ndarray
    lig_names: tuple[str, ...]
    pairs: list[tuple[str, int, int]]  # (name, target mesh index, casting mesh index)
    geom_mesh: np.ndarray
    mesh_body: list[int]
    ef: Any = None  # EFContacts: the elastic-foundation contact, on a model with contact off


_KNEE_CACHE: dict[int, tuple[Any, _KneeModel]] = {}


def _knee_model(pkg: Any) -> _KneeModel:
    hit = _KNEE_CACHE.get(id(pkg.model))
    if hit is not None and hit[0] is pkg.model:
        return hit[1]
    from readysim_mj.knee.ef_forces import try_ef_contacts
    from readysim_mj.knee.ligaments import ligament_tendon_ids

    model = pkg.model.__copy__()
    model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    # the same contact law as the knee solver's default ("auto"): the elastic foundation of
    # the contact meshes where every pair names two, MuJoCo's soft contact otherwise
    efc, _ = try_ef_contacts(model, pkg.meta.get("contact") or {})
    if efc is not None:
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    ligs = tuple(lg["name"] for lg in pkg.meta.get("ligaments", []))
    lig_ids = ligament_tendon_ids(model, list(ligs)) if ligs else np.zeros((0, 2), int)
    cmeta = pkg.meta.get("contact") or {}
    meshes = cmeta.get("meshes", [])
    idx = {m["name"]: k for k, m in enumerate(meshes)}
    geom_mesh = -np.ones(model.ngeom, int)
    mesh_body = []
    for k, mesh in enumerate(meshes):
        mesh_body.append(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, mesh["body"]))
        for g in mesh.get("geoms", []):
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g)
            if gid >= 0:
                geom_mesh[gid] = k
    pairs = []
    for p in cmeta.get("pairs", []):
        if "target" not in p and len(p.get("geoms") or ()) == 2:
            # the built-in model's form: two primitive geoms, each its own pseudo-mesh
            ends = []
            for g in p["geoms"]:
                gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, str(g))
                if gid < 0:
                    ends.append(-1)
                    continue
                if geom_mesh[gid] < 0:
                    geom_mesh[gid] = len(mesh_body)
                    mesh_body.append(int(model.geom_bodyid[gid]))
                ends.append(int(geom_mesh[gid]))
            pairs.append((str(p["name"]), ends[0], ends[1]))
        else:
            pairs.append((str(p["name"]), idx.get(p.get("target"), -1), idx.get(p.get("casting"), -1)))
    km = _KneeModel(model, mujoco.MjData(model), pkg.coordinate_map(), lig_ids, ligs, pairs,
                    geom_mesh, mesh_body, efc)
    if len(_KNEE_CACHE) > 4:
        _KNEE_CACHE.clear()
    _KNEE_CACHE[id(pkg.model)] = (pkg.model, km)
    return km


@dataclass(frozen=True)
class ContactLoad:
    """One contact pair's load: magnitude |sum of forces on the casting body| (N), medial /
    lateral sums of normal forces (N; lateral = +z of the casting body for a right limb),
    centre of pressure in the casting body's frame (m; NaN without contact), contacts (MuJoCo
    contacts, or casting triangles in contact with the elastic foundation); total:
    the summed force on the casting body (N, world frame); body: the casting body's name."""

    magnitude: float
    medial: float
    lateral: float
    cop: np.ndarray
    n_contacts: int
    total: np.ndarray = field(default_factory=lambda: np.zeros(3))
    body: str = ""


def _contact_loads(km: _KneeModel) -> dict[str, ContactLoad]:
    """Per contact pair, from the contacts of ``km.data`` (after mj_inverse), or from the
    elastic foundation's last evaluation."""
    m, d = km.model, km.data
    if km.ef is not None:
        from readysim_mj.knee.ef_forces import pair_loads

        return {n: ContactLoad(float(np.linalg.norm(v["total"])), v["medial"], v["lateral"],
                               v["cop"], v["n"], v["total"], v["body"])
                for n, v in pair_loads(km.ef, d).items()}
    res = np.zeros(6)
    key = {frozenset((t, c)): (n, c) for n, t, c in km.pairs}
    items: dict[str, list] = {n: [] for n, _, _ in km.pairs}
    for i in range(d.ncon):
        con = d.contact[i]
        hit = key.get(frozenset((km.geom_mesh[con.geom1], km.geom_mesh[con.geom2])))
        if hit is None or con.efc_address < 0:
            continue
        mujoco.mj_contactForce(m, d, i, res)
        fn = float(res[0])
        if fn <= 0:
            continue
        normal = np.array(con.frame[:3])
        on2 = km.geom_mesh[con.geom2] == hit[1]  # the normal pushes geom2 along it
        items[hit[0]].append((fn * normal if on2 else -fn * normal, fn, np.array(con.pos)))
    out = {}
    for name, _, cast in km.pairs:
        its = items[name]
        if not its or cast < 0:
            out[name] = ContactLoad(0.0, 0.0, 0.0, np.full(3, np.nan), 0)
            continue
        bid = km.mesh_body[cast]
        R, x0 = d.xmat[bid].reshape(3, 3), d.xpos[bid]
        fv = np.array([it[0] for it in its])
        fnv = np.array([it[1] for it in its])
        bname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, bid) or ""
        medial, lateral, cop = side_loads((np.array([it[2] for it in its]) - x0) @ R, fnv, bname)
        out[name] = ContactLoad(float(np.linalg.norm(fv.sum(axis=0))), medial, lateral, cop,
                                len(its), fv.sum(axis=0), bname)
    return out


class _Static:
    """Static generalized forces tau_s(q) = J^T qfrc_inverse(q, 0, 0) with contact, and the
    muscles' length Jacobians, at one primary pose (secondary coordinates varied)."""

    def __init__(self, dm: DeformableModel, base: np.ndarray) -> None:
        self.km = _knee_model(dm.pkg)
        self.jmap = self.km.cmap.jacobian(base)
        self.qpos0 = self.km.cmap.qpos(base)
        adr = {lk.coordinate: lk.qpos_adr for lk in self.km.cmap.links if lk.function is None}
        dep = {lk.coordinate for lk in self.km.cmap.links if lk.function is not None}
        self.fast = (np.array([adr[n] for n in dm.secondary_names], int)
                     if all(n in adr and n not in dep for n in dm.secondary_names) else None)
        self.base = base
        self.dm = dm

    def eval(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tau_s (nc,), dL/dq (M, nc)) at the secondary coordinates qs."""
        from readysim_mj.knee.ligaments import tendon_jacobian

        m, d = self.km.model, self.km.data
        work.tick()
        if self.fast is not None:
            d.qpos[:] = self.qpos0
            d.qpos[self.fast] = qs
        else:
            c = self.base.copy()
            c[self.dm.sec] = qs
            d.qpos[:] = self.km.cmap.qpos(c)
        d.qvel[:] = 0.0
        d.qacc[:] = 0.0
        mujoco.mj_inverse(m, d)
        if self.km.ef is not None:
            from readysim_mj.knee.ef_forces import ef_generalized

            tau = self.jmap.T @ (d.qfrc_inverse - ef_generalized(self.km.ef, m, d))
        else:
            tau = self.jmap.T @ d.qfrc_inverse
        TJ = tendon_jacobian(m, d)[self.dm.som.tendon_ids]
        return tau, TJ @ self.jmap

    def report(self) -> dict[str, Any]:
        """Contacts (by pair name) and ligament forces at the last ``eval``."""
        km = self.km
        lig = np.zeros(len(km.lig_names))
        if len(km.lig_names):
            from readysim_mj.knee.ligaments import ligament_forces

            lig = np.asarray(ligament_forces(km.model, km.data, km.lig_ids), float)
        return {"contacts": _contact_loads(km), "ligament_names": km.lig_names,
                "ligament_force": lig}


def _ls_solve(K: np.ndarray, B: np.ndarray) -> np.ndarray:
    """K^-1 B, least squares when K is (near) singular."""
    try:
        if np.linalg.cond(K) < 1e12:
            return np.linalg.solve(K, B)
    except np.linalg.LinAlgError:
        pass
    return np.linalg.lstsq(K, B, rcond=1e-12)[0]


def _static_nc(dm: DeformableModel, data: Any, qpos: np.ndarray, J: np.ndarray) -> np.ndarray:
    """J^T qfrc_inverse at zero velocity/acceleration on the ID model (no constraints)."""
    m = dm.som.idm.model
    data.qpos[:] = qpos
    data.qvel[:] = 0.0
    data.qacc[:] = 0.0
    mujoco.mj_inverse(m, data)
    return J.T @ data.qfrc_inverse


def solve_frame_deformable(dm: DeformableModel, q: np.ndarray, qdot: np.ndarray, tau: np.ndarray,
                           warm: Mapping[str, np.ndarray] | None = None,
                           data: Any | None = None, *,
                           method: str | None = None) -> dict[str, np.ndarray]:
    """One deformable frame. q, qdot (nc,): the kinematics (secondary entries: the start when
    there is no warm start); tau (nc,): inverse dynamics at q. warm: the previous frame's result
    (its 'secondary', 'activation', 'reserve_control', 'muscle_force' start this one). Returns
    the frame's arrays (see :func:`deformable_frames`).

    Each linearisation solves one QP in z = [a, x, dq, sigma]: the constraints of every
    constrained coordinate, linearised in the secondary step dq (|dq_j| <= trust region),
    with slacks sigma on the secondary rows (weight ``SLACK_WEIGHT``, so the QP is always
    feasible) and a small cost on dq; a step whose actual residual is not smaller is refused
    and the trust region shrunk."""
    stats = [0, 0]  # the frame's knee-solve continuations (``_settle``): run, converged
    token = _FRAME_ANCHORS.set(_Anchors(stats))
    try:
        return _solve_frame(dm, q, qdot, tau, warm, data, method, stats)
    finally:
        _FRAME_ANCHORS.reset(token)


def _solve_frame(dm: DeformableModel, q: np.ndarray, qdot: np.ndarray, tau: np.ndarray,
                 warm: Mapping[str, np.ndarray] | None, data: Any | None,
                 method: str | None, stats: list[int]) -> dict[str, np.ndarray]:
    """:func:`solve_frame_deformable`'s body, with the frame's anchors set; each start gets
    anchors of its own (``_settle``), the continuation counts ``stats`` shared."""
    from readysim_mj.so.inverse_dynamics import map_state
    from readysim_mj.so.problem import frame_matrices

    t0, c0, w0 = _time.perf_counter(), _time.process_time(), work.now()
    method = DEFAULT_METHOD if method is None else method
    if method not in ("trust", "equilibrate", "sqp", "reduced", "polished"):
        raise ReadySimError(f"deformable method {method!r}, expected 'polished', 'reduced', "
                            "'trust', 'equilibrate' or 'sqp'")
    som, st = dm.som, dm.som.settings
    idm = som.idm
    data = mujoco.MjData(idm.model) if data is None else data
    q = np.asarray(q, float).copy()
    qdot = np.asarray(qdot, float)
    nm, nr, ns = len(som.muscle_names), len(som.reserves), len(dm.sec)
    sec, prim = dm.sec, dm.prim_rows
    dm_all = dm
    qpos0, _, _, J0 = map_state(idm, q, qdot)
    extra = np.asarray(tau, float) - _static_nc(dm, data, qpos0, J0)  # inertia and external loads
    usable = warm is not None and bool(np.all(np.isfinite(warm["secondary"])))
    qs = (np.asarray(warm["secondary"], float).copy() if usable
          else (dm.cold_start.copy() if dm.cold_start is not None else q[sec].copy()))
    lo_s, hi_s = dm.lower, dm.upper
    qs = np.clip(qs, lo_s, hi_s)
    nx = nm + nr
    x = (np.concatenate([warm["activation"], warm["reserve_control"]]) if usable
         else np.zeros(nx))
    lo_x, hi_x = som.min_control.copy(), som.max_control.copy()
    x = np.clip(x, lo_x, hi_x)
    static = _Static(dm, q)
    # rows no muscle crosses (the pelvis residuals) are pinned by their own reserves: out of
    # the optimisation, filled at the solution (``_free_rows``)
    prim_all = prim
    free, fcols = _free_rows(dm, q, qdot, data)
    if free.size:
        prim = prim_all[~np.isin(prim_all, free)]
        dm = replace(dm, prim_rows=prim)
        x[nm + fcols] = np.clip(0.0, lo_x[nm + fcols], hi_x[nm + fcols])  # in no constraint now
    rows = np.concatenate([prim, sec])
    scale = np.where(dm.rot, _LS, 1.0)  # dq -> m
    rscale = np.where(dm.rot, 1.0 / _LS, 1.0)  # secondary residual -> N
    tol_s = np.where(dm.rot, st.eq_tol_torque, st.eq_tol_force)
    trust = TRUST0 if usable else TRUST_COLD
    cache: dict[str, Any] = {}

    def state(qs_: np.ndarray) -> dict[str, Any]:
        c = q.copy()
        c[sec] = qs_
        qpos, qvel, _, J = map_state(idm, c, qdot)
        mats = frame_matrices(som, data, qpos, qvel, J)
        tau_s, D = static.eval(qs_)
        return {"qs": qs_.copy(), "mats": mats, "tau": tau_s + extra, "D": D}

    def residual(S: dict[str, Any], z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(muscle tensions F, primary residual achieved - needed, secondary residual r)."""
        mats = S["mats"]
        F = z[:nm] * mats["F1"] + mats["P"]
        T = S["tau"] + S["D"].T @ F
        rp = mats["G"][prim] @ z[nm:] - T[prim]
        return F, rp, T[sec]

    def merit(rp: np.ndarray, rs: np.ndarray) -> float:
        return float(np.sum(rp ** 2) + np.sum((rs * rscale) ** 2))

    tdata = mujoco.MjData(idm.model)

    def tensions(qs_: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Muscle tensions at activations z[:M] with the secondary coordinates at qs_ (the
        muscle geometry only, no contact: what K's tension term needs)."""
        c = q.copy()
        c[sec] = qs_
        qpos, qvel, _, J = map_state(idm, c, qdot)
        mats = frame_matrices(som, tdata, qpos, qvel, J)
        return z[:nm] * mats["F1"] + mats["P"]

    def finish(qs_: np.ndarray, x_: np.ndarray, F_: np.ndarray, rp_: np.ndarray, rs_: np.ndarray,
               converged_: bool, reason_: str, it_: int, cost_: float) -> dict[str, np.ndarray]:
        """The frame's result: the pinned reserves filled and checked at the solution."""
        x_, rp_, whole = _fill_free(som, state(qs_), x_, F_, nm, prim_all, free, fcols, lo_x, hi_x,
                                    cost_)
        converged_, reason_ = _pinned_check(rp_, prim_all, free, st.residual_tol, converged_, reason_)
        report = static.report()  # state(qs_) left the knee solver's data at the solution
        out = _frame_result(dm_all, x_, F_, qs_, report, rp_, rs_, converged_, reason_, it_,
                            _time.perf_counter() - t0, _time.process_time() - c0,
                            work.now() - w0, whole, cost_)
        out["continuations"] = np.array(stats, np.int64)  # knee solves continued, converged
        return out

    if method in ("equilibrate", "trust", "reduced", "polished"):
        loop = {"equilibrate": _equilibrate_loop, "trust": _trust_loop,
                "reduced": _reduced_loop, "polished": _polished_loop}[method]

        def attempt(qs0: np.ndarray, x0: np.ndarray, warm_: bool) -> tuple:
            # a start continues knee solves from its own equilibria only: a cold start is
            # there to leave the warm one's branch
            tok = _FRAME_ANCHORS.set(_Anchors(stats))
            try:
                return loop(dm, q, extra, qs0, x0, state, residual, static, warm_, tensions)
            except (SolverError, ReadySimError, np.linalg.LinAlgError) as e:
                F0, rp0, rs0 = residual(state(qs0), x0)
                return (qs0, x0, F0, rp0, rs0, False, f"{type(e).__name__}: {e}", 0,
                        float("nan"))
            finally:
                _FRAME_ANCHORS.reset(tok)

        out = attempt(qs, x, usable)
        lean = _reserve_lean(state(out[0]), out[1], nm, prim) if usable and not TWO_STARTS else 0.0
        if lean > LEAN_RETRY:
            # a reserve on a coordinate the muscles cross carries load: the warm chain may sit
            # in the corner where a slack ligament hides a muscle's moment arm (measured: the
            # quadriceps off through the loading response, the knee reserve at 13-32 N m);
            # the cold start competes, the better wins
            cold_qs = np.clip(dm.cold_start.copy() if dm.cold_start is not None
                              else q[sec].copy(), lo_s, hi_s)
            other = attempt(cold_qs, np.clip(np.zeros(nx), lo_x, hi_x), False)
            if _start_rank(other) < _start_rank(out):
                out = (*other[:6], f"{other[6]} (cold start; the warm one leant {lean:.3g} on a "
                       f"reserve)", *other[7:])
        if usable and TWO_STARTS:
            # the warm start can carry a worse local optimum along the chain (measured: the
            # quadriceps stay off through stance): the cold start competes, the better wins
            cold_qs = np.clip(dm.cold_start.copy() if dm.cold_start is not None
                              else q[sec].copy(), lo_s, hi_s)
            other = attempt(cold_qs, np.clip(np.zeros(nx), lo_x, hi_x), False)
            if _start_rank(other) < _start_rank(out):
                out = other
        return finish(*out)
    S = state(qs)
    F, rp, rs = residual(S, x)
    phi = merit(rp, rs)
    best = (phi, qs, x, F, rp, rs, float("nan"))
    converged, reason = False, f"no convergence in {st.max_outer} linearisations"
    it = 0
    cost = float("nan")
    K = None
    status = ""
    try:
        while it < st.max_outer:
            it += 1
            if K is None:
                K = _fd_stiffness(dm, static, qs, extra, F, S["tau"] + S["D"].T @ F)
                cache["K"] = K
            mats = S["mats"]
            A, b = _qp_rows(S, K, rows, prim.shape[0], nm, nx, rscale)
            zs, qp_ok, status, s_, o_ = _qp_step(som, mats, A, b, x, qs, lo_x, hi_x, lo_s, hi_s, trust, scale)
            if zs is None:
                reason = f"QP failed ({status})"
                break
            xn, dq = zs[:nx], zs[nx:nx + ns]
            Sn = state(qs + dq)
            Fn, rpn, rsn = residual(Sn, xn)
            phin = merit(rpn, rsn)
            step = float(np.max(np.abs(dq * scale)))
            da = float(np.max(np.abs(xn[:nm] - x[:nm]), initial=0.0))
            if phin <= NONMONOTONE * phi or step < st.tol_secondary:
                qs, x, F, rp, rs, phi, S = Sn["qs"], xn, Fn, rpn, rsn, phin, Sn
                cost = float(np.sum(np.abs(s_ * xn + o_) ** som.settings.exponent))
                K = None
                if phin < best[0]:
                    best = (phin, qs, x, F, rp, rs, cost)
                if step > 0.5 * trust:
                    trust = min(2.0 * trust, TRUST_MAX)
                ok = (bool(np.all(np.abs(rs) <= tol_s))
                      and float(np.max(np.abs(rp), initial=0.0)) <= st.residual_tol)
                if ok and qp_ok and da < st.tol_activation:
                    converged, reason = True, "converged"
                    break
            else:
                trust *= 0.25
                if trust < 1e-7:
                    reason = "stalled: the trust region collapsed"
                    break
                continue
        if not converged:  # report the best iterate, flagged
            _, qs, x, F, rp, rs, cost = best
        if not converged and reason.startswith("no convergence"):
            reason += (f" (secondary residual {np.max(np.abs(rs) / tol_s):.3g} x tol, primary "
                       f"{np.max(np.abs(rp), initial=0.0):.3g}, QP {status})")
    except (SolverError, ReadySimError, np.linalg.LinAlgError) as e:
        reason = f"{type(e).__name__}: {e}"
        converged = False
    return finish(qs, x, F, rp, rs, converged, reason, it, cost)


def _free_rows(dm: DeformableModel, q: np.ndarray, qdot: np.ndarray,
               data: Any) -> tuple[np.ndarray, np.ndarray]:
    """(primary rows that no muscle crosses and that reserves of their own act on, those
    reserves' indices). No activation changes such a row (the pelvis free joint: a muscle's
    forces are internal), so its reserves are pinned by its own balance; left in the
    optimisation they are a lever on the knee (the displaced shank's gravity moves the pelvis
    rows by a fraction of a N m, which a 100 N residual squares into cost: measured at 1.725 s
    of lenhart2015 overground_17, an optimum paying 1.47 more in activations, a hamstring
    against the vasti, to lower that cost by 5.8). Judged at the frame's kinematics: the
    tendon Jacobian's columns of a root joint vanish identically."""
    from readysim_mj.so.inverse_dynamics import map_state
    from readysim_mj.so.problem import frame_matrices

    som, prim = dm.som, dm.prim_rows
    qpos, qvel, _, J = map_state(som.idm, q, qdot)
    mats = frame_matrices(som, data, qpos, qvel, J)
    D, G = mats["dLdq"], mats["G"]
    if G.shape[1] == 0 or prim.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    crossed = np.any(np.abs(D[:, prim]) > 1e-6, axis=0) if D.shape[0] else np.zeros(prim.size, bool)
    cand = prim[~crossed]
    on = np.abs(G) > 0
    others = np.ones(G.shape[0], bool)
    others[cand] = False
    cols = np.flatnonzero(on[cand].any(axis=0) & ~on[others].any(axis=0))
    mine = np.zeros(G.shape[1], bool)
    mine[cols] = True
    # a row some shared reserve acts on (a point force on the femur reaches the pelvis rows
    # too) stays in the optimisation, as do that shared reserve's rows
    rows = np.array([r for r in cand if on[r].any() and not (on[r] & ~mine).any()], int)
    cols = np.flatnonzero(on[rows].any(axis=0)) if rows.size else np.zeros(0, int)
    return rows, cols


def _fill_free(som: Any, S: Mapping[str, Any], x: np.ndarray, F: np.ndarray, nm: int, prim: np.ndarray,
               free: np.ndarray, fcols: np.ndarray, lo_x: np.ndarray, hi_x: np.ndarray,
               cost: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Controls x with the free rows' reserves (``_free_rows``) set by those rows' balance at
    the state S (least squares, within their bounds), the primary residual over every primary
    row ``prim`` and the cost with their share added."""
    from readysim_mj.so.problem import _weights

    mats = S["mats"]
    G = mats["G"]
    T = S["tau"] + S["D"].T @ F
    x = np.asarray(x, float).copy()
    if free.size:
        s_, o_ = _weights(som, mats["F1"], mats["P"])
        j = nm + fcols
        p = som.settings.exponent
        before = float(np.sum(np.abs(s_[j] * x[j] + o_[j]) ** p))  # in the loop's cost already
        sol = np.linalg.lstsq(G[np.ix_(free, fcols)], T[free], rcond=None)[0]
        x[j] = np.clip(sol, lo_x[j], hi_x[j])
        cost = float(cost) - before + float(np.sum(np.abs(s_[j] * x[j] + o_[j]) ** p))
    rp = G[prim] @ x[nm:] - T[prim]
    return x, rp, cost


def _pinned_check(rp: np.ndarray, prim: np.ndarray, free: np.ndarray, tol: float,
                  converged: bool, reason: str) -> tuple[bool, str]:
    """A frame whose pinned rows miss their balance (a reserve at its bound, fewer reserves
    than rows) is not converged, whatever its loop said."""
    if not free.size:
        return converged, reason
    miss = float(np.max(np.abs(rp[np.isin(prim, free)]), initial=0.0))
    if miss <= tol:
        return converged, reason
    return False, (f"rows no muscle crosses unbalanced by {miss:.3g} (their reserves at a bound "
                   f"or too few); {reason}")


def _reserve_lean(S: Mapping[str, Any], x: np.ndarray, nm: int, prim: np.ndarray) -> float:
    """The largest |force| (N m or N) of a reserve on a primary coordinate that a muscle
    crosses (a moment arm above 1e-6 m there), at the state S and controls x; the pelvis
    residuals (no muscle acts on the free joint) are not counted."""
    G, D = S["mats"]["G"], S["D"]
    crossed = np.zeros(G.shape[0], bool)
    crossed[prim] = np.any(np.abs(D[:, prim]) > 1e-6, axis=0)
    if not np.any(crossed) or G.shape[1] == 0:
        return 0.0
    f = np.abs(G[crossed] * x[nm:][None, :])
    return float(np.max(f, initial=0.0))


def _start_rank(out: tuple) -> tuple[int, float]:
    """Order of two starts' results (qs, x, F, rp, rs, converged, reason, it, cost): converged
    first, then feasible ('equilibrium met'), then the rest; within a class the lower cost."""
    converged, reason, cost = out[5], str(out[6]), float(out[8])
    cls = 0 if converged else (1 if reason.startswith(FEASIBLE_PREFIX) else 2)
    return cls, cost if np.isfinite(cost) else np.inf


def _qp_step(som: Any, mats: Mapping[str, Any], A: np.ndarray, b: np.ndarray, x: np.ndarray,
             qs: np.ndarray, lo_x: np.ndarray, hi_x: np.ndarray, lo_s: np.ndarray, hi_s: np.ndarray,
             trust: float, scale: np.ndarray, band: np.ndarray | None = None,
             step_weight: float = STEP_WEIGHT, slack_weight: float = SLACK_WEIGHT,
             ) -> tuple[np.ndarray | None, bool, Any, np.ndarray, np.ndarray]:
    """One linearised QP over z = (activations and reserves, secondary step, slacks): cost
    weights from the muscles plus STEP_WEIGHT on the step and SLACK_WEIGHT on the slacks, the
    step inside the trust region and the coordinate range. Returns (z clipped to its bounds, or
    None when the QP gives non-finite values; whether the QP solved; its status; the muscle
    weights s_, o_)."""
    from readysim_mj.so.problem import _weights, solve_qp

    ns = qs.shape[0]
    s_, o_ = _weights(som, mats["F1"], mats["P"])
    sw = np.concatenate([s_, np.full(ns, step_weight) * scale, np.full(ns, slack_weight)])
    ow = np.concatenate([o_, np.zeros(2 * ns)])
    lo = np.concatenate([lo_x, np.maximum(-trust / scale, lo_s - qs), np.full(ns, -np.inf)])
    hi = np.concatenate([hi_x, np.minimum(trust / scale, hi_s - qs), np.full(ns, np.inf)])
    z0 = np.concatenate([x, np.zeros(2 * ns)])
    zs, qp_ok, status, _ = solve_qp(som, A, b, sw, ow, lo, hi, np.clip(z0, lo, hi), band)
    if not np.all(np.isfinite(zs)):
        return None, bool(qp_ok), status, s_, o_
    return np.clip(zs, lo, hi), bool(qp_ok), status, s_, o_


def _qp_condensed(som: Any, mats: Mapping[str, Any], A: np.ndarray, b: np.ndarray, x: np.ndarray,
                  n_prim: int, lo_x: np.ndarray, hi_x: np.ndarray,
                  ) -> tuple[np.ndarray | None, bool, Any, np.ndarray, np.ndarray]:
    """The QP of ``_qp_rows`` with the secondary rows eliminated: they give the secondary step
    dq = K_ss^-1 (b_s - A_s,x x) (no slack), which the primary rows take in, so the QP is over
    the activations and reserves alone, and a muscle acting through the secondary motion (a
    quadriceps on a free patella, through the patellar ligament) enters with its effective
    moment arm, with no box on the step it needs (a stiff ligament near slack needs a long
    one). Returns what ``_qp_step`` returns, z = [x, dq, 0]."""
    from readysim_mj.so.problem import _weights, solve_qp

    nx = x.shape[0]
    ns = (A.shape[1] - nx) // 2
    As = A[n_prim:]
    Ac, bc = _condense(A, b, nx, n_prim)
    s_, o_ = _weights(som, mats["F1"], mats["P"])
    xs, qp_ok, status, _ = solve_qp(som, Ac, bc, s_, o_, lo_x, hi_x, np.clip(x, lo_x, hi_x))
    if not np.all(np.isfinite(xs)):
        return None, bool(qp_ok), status, s_, o_
    xs = np.clip(xs, lo_x, hi_x)
    dq = _ls_solve(As[:, nx:nx + ns], b[n_prim:] - As[:, :nx] @ xs)
    return np.concatenate([xs, dq, np.zeros(ns)]), bool(qp_ok), status, s_, o_


def _qp_rows(S: Mapping[str, Any], K: np.ndarray, rows: np.ndarray, n_prim: int, nm: int, nx: int,
             rscale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The QP's equality rows in z = [a, x, dq, sigma] (primary rows first, then secondary):
    -D^T F1 a + G x - K dq (+ sigma on secondary rows) = tau + D^T P, with no reserve on the
    secondary rows: the knee's equilibrium (the knee solver, ``residual``) has none, so a
    reserve there would be a lever the QP sees and the knee does not."""
    mats, D = S["mats"], S["D"]
    ns = K.shape[1]
    A = np.zeros((rows.shape[0], nx + 2 * ns))
    A[:, :nm] = -D[:, rows].T * mats["F1"][None, :]
    A[:n_prim, nm:nx] = mats["G"][rows[:n_prim]]
    A[:, nx:nx + ns] = -K[rows]
    A[n_prim:, nx + ns:] = np.diag(1.0 / rscale)
    return A, S["tau"][rows] + D[:, rows].T @ mats["P"]


def _fd_stiffness(dm: DeformableModel, static: _Static, qs: np.ndarray, extra: np.ndarray,
                  F: np.ndarray, T0: np.ndarray, tensions: Any = None) -> np.ndarray:
    """dT/dq_s (nc, ns) by forward secants of length ``_FD``: at fixed tensions F, or, given
    ``tensions`` (qs -> F at the current activations), with the tensions following the fibre
    lengths (the derivative at fixed activations, the one the activation update needs)."""
    K = np.zeros((T0.shape[0], qs.shape[0]))
    for j in range(qs.shape[0]):
        xp = qs.copy()
        h = _FD if xp[j] + _FD <= dm.upper[j] else -_FD
        xp[j] += h
        tj, Dj = static.eval(xp)
        Fj = F if tensions is None else tensions(xp)
        K[:, j] = (tj + extra + Dj.T @ Fj - T0) / h
    return K


class _Anchors:
    """The knee equilibria one start of a frame has converged so far (serial number, muscle
    tensions, secondary coordinates), the starts of ``_settle``'s load continuation, with the
    continuations already tried (none is repeated) and the frame's counts in ``stats``
    ([continued, of which converged], shared by the frame's starts). Set for one start of one
    frame (``_FRAME_ANCHORS``, per thread: a Dask worker's threads keep their own)."""

    def __init__(self, stats: list[int] | None = None) -> None:
        self.items: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.tried: set[tuple[int, bytes]] = set()
        self.stats = [0, 0] if stats is None else stats
        self._serial = 0

    def add(self, F: np.ndarray, qs: np.ndarray) -> None:
        F = np.asarray(F, float)
        if any(np.array_equal(F, a[1]) for a in self.items):
            return  # a known load: its first equilibrium stays
        self.items.append((self._serial, F.copy(), np.asarray(qs, float).copy()))
        self._serial += 1
        if len(self.items) > ANCHORS_KEPT:
            del self.items[1]  # the start's first equilibrium stays (its seat)

    def starts(self, F: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Anchors to continue from towards tensions F, best first: the one nearest in tension
        (max |dF|), the start's first, the latest; at most ``CONTINUE_TRIES``, none already
        tried towards these very tensions, and none once the frame has run
        ``MAX_CONTINUATIONS``."""
        F = np.asarray(F, float)
        if not self.items or self.stats[0] >= MAX_CONTINUATIONS:
            return []
        near = min(self.items, key=lambda a: float(np.max(np.abs(a[1] - F), initial=0.0)))
        out: list[tuple[int, np.ndarray, np.ndarray]] = []
        for a in (near, self.items[0], self.items[-1]):
            if all(a[0] != b[0] for b in out) and (a[0], F.tobytes()) not in self.tried:
                out.append(a)
        return out[:CONTINUE_TRIES]

    def mark(self, a: tuple[int, np.ndarray, np.ndarray], F: np.ndarray, converged: bool) -> None:
        self.tried.add((a[0], np.asarray(F, float).tobytes()))
        self.stats[0] += 1
        self.stats[1] += int(converged)


_FRAME_ANCHORS: contextvars.ContextVar[_Anchors | None] = contextvars.ContextVar(
    "readysim_frame_anchors", default=None)


def _settle(dm: DeformableModel, q: np.ndarray, extra: np.ndarray, F: np.ndarray,
            init: np.ndarray, **kw: Any) -> Any:
    """The knee solver's equilibrium of the secondary coordinates at the primary pose of q under
    the muscle tensions F and the frame's inertial/external share (coordinate forces -extra on
    the secondary rows): :func:`readysim_mj.knee.equilibrium.solve_secondary`.

    Inside a frame (``_FRAME_ANCHORS`` set, ``CONTINUATION`` on) a full solve (the caller did
    not cap ``max_iter``: a capped solve only needs an approximate equilibrium) that does not
    converge from ``init``, or raises SolverError, is continued in the load from the start's
    converged equilibria (``_Anchors.starts``): the tensions moved from an anchor's to F by
    :func:`readysim_mj.knee.equilibrium.solve_continued`. The knee's equilibrium is not
    unique where a muscle is slack, and the solver's path from a far start decides which it
    finds: measured on lenhart2015 overground_17 at 1.325 s (no activation floor), with the
    vasti at 0.01-0.04 activation every direct solve stalled (residual 63-296 x tol) with the
    patella rolled to pf_flex 0.8-1.1 rad, including from the seat of the next frame, while the
    continuation from the vasti at 0.09 (converged, pf_flex 0.21 rad) converged at every level
    down to 0.005 in 3-4 iterations each (pf_flex 0.17-0.23 rad). The frame's status counts
    the continuations run."""
    from readysim_mj.knee.equilibrium import Loads, solve_continued, solve_secondary

    st = dm.som.settings
    names = dm.som.idm.coordinates
    opts = {"tol_force": st.eq_tol_force, "tol_torque": st.eq_tol_torque, **kw}

    def solve(Fv: np.ndarray, start: np.ndarray, **o: Any) -> Any:
        loads = Loads(muscle_forces=dict(zip(dm.som.muscle_names, map(float, Fv), strict=True)),
                      coordinate_forces={names[j]: -float(extra[j]) for j in dm.sec})
        return solve_secondary(dm.pkg, q, loads, init=np.asarray(start, float), **o)

    anchors = _FRAME_ANCHORS.get()
    if anchors is None or not CONTINUATION or "max_iter" in kw:
        return solve(F, init, **opts)
    F = np.asarray(F, float)
    error: SolverError | None = None
    try:
        eq = solve(F, init, **opts)
    except SolverError as e:
        eq, error = None, e
    if eq is None or not eq.converged:
        inner = {**opts, "max_iter": CONTINUE_ITER, "max_restarts": 0}
        for a in anchors.starts(F):
            Fa = a[1]
            got = solve_continued(
                lambda s, x, last, Fa=Fa: solve(Fa + s * (F - Fa), x, **(opts if last else inner)),
                a[2], step=CONTINUE_STEP, min_step=CONTINUE_MIN_STEP)
            anchors.mark(a, F, got is not None)
            if got is not None:
                eq = got
                break
        if eq is None:  # the direct solve raised and no continuation converged
            assert error is not None
            raise error
    if eq.converged:
        anchors.add(F, np.clip(np.asarray(eq.secondary, float), dm.lower, dm.upper))
    return eq


def _over_budget(limit: int | None, w_start: int, it: int) -> str | None:
    """The 'work budget' reason once a stage has made ``limit`` model evaluations
    (:mod:`readysim_mj.work`) since ``w_start`` (never before its first linearisation), else
    None. Counted in evaluations, not seconds, so where it stops a stage never depends on the
    machine's load or the executor."""
    if limit is not None and it > 0 and work.now() - w_start >= limit:
        return (f"work budget: {limit:d} model evaluations (SOSettings.frame_work_limit) used "
                f"after {it} linearisations")
    return None


def _equilibrate_loop(dm: DeformableModel, q: np.ndarray, extra: np.ndarray, qs: np.ndarray,
                      x: np.ndarray, state: Any, residual: Any, static: _Static,
                      warm: bool, tensions: Any, stall: int | None = None) -> tuple:
    """Activations and secondary coordinates by alternation (see module docs, 'equilibrate'):
    the secondary coordinates always in the knee solver's equilibrium under the current
    tensions, the activations by the linearised QP (secondary rows coupled through the secant
    stiffness K, their step only predicted), until the activations settle, the primary
    residual is within residual_tol and the equilibrium within eq_tol_force / eq_tol_torque.
    Returns (qs, x, F, rp, rs, converged, reason, iterations, cost)."""
    som, st = dm.som, dm.som.settings
    nm, ns = len(som.muscle_names), len(dm.sec)
    nx = nm + len(som.reserves)
    sec, prim = dm.sec, dm.prim_rows
    rows = np.concatenate([prim, sec])
    scale = np.where(dm.rot, _LS, 1.0)
    rscale = np.where(dm.rot, 1.0 / _LS, 1.0)
    tol_s = np.where(dm.rot, st.eq_tol_torque, st.eq_tol_force)
    lo_x, hi_x = som.min_control.copy(), som.max_control.copy()
    w_start = work.now()
    limit = st.frame_work_limit
    eq_ok = False
    if warm or not COLD_QP_FIRST:
        S = state(qs)
        F = x[:nm] * S["mats"]["F1"] + S["mats"]["P"]
        eq = _settle(dm, q, extra, F, qs)
        qs = np.clip(np.asarray(eq.secondary, float), dm.lower, dm.upper)
        eq_ok = eq.converged
    it, cost, status = 0, float("nan"), ""
    best: tuple | None = None
    reason = f"no convergence in {st.max_outer} linearisations"
    converged = False
    relax, prev_step = 1.0, None
    trust = TRUST0 if ADAPT_TRUST_EQ else TRUST_MAX
    feasible, feas_best = 0, (np.inf, None)
    while it < st.max_outer:
        if (over := _over_budget(limit, w_start, it)) is not None:
            reason = over
            break
        it += 1
        S = state(qs)
        F, rp, rs = residual(S, x)
        worst = float(np.max(np.abs(rs) / tol_s))
        key = (worst > 1.0, float(np.max(np.abs(rp), initial=0.0)) + worst)
        if best is None or key < best[0]:
            best = (key, qs, x, F, rp, rs, cost)
        mats, D = S["mats"], S["D"]
        K = _fd_stiffness(dm, static, qs, extra, F, S["tau"] + D.T @ F,
                          (lambda qq, xx=x: tensions(qq, xx)) if K_AT_ACTIVATIONS else None)
        A, b = _qp_rows(S, K, rows, prim.shape[0], nm, nx, rscale)
        if CONDENSE:
            zs, qp_ok, status, s_, o_ = _qp_condensed(som, mats, A, b, x, prim.shape[0], lo_x, hi_x)
        else:
            zs, qp_ok, status, s_, o_ = _qp_step(som, mats, A, b, x, qs, lo_x, hi_x, dm.lower,
                                                 dm.upper, trust, scale)
        if zs is None:
            reason = f"QP failed ({status})"
            break
        xn, dq = zs[:nx], zs[nx:nx + ns]
        if CONDENSE:  # the prediction only seeds the knee solve: keep it inside the box
            dq = np.clip(dq * scale, -trust, trust) / scale
        da = float(np.max(np.abs(xn[:nm] - x[:nm]), initial=0.0))
        cost = float(np.sum(np.abs(s_ * xn + o_) ** st.exponent))
        ok_now = (eq_ok and worst <= 1.0
                  and float(np.max(np.abs(rp), initial=0.0)) <= st.residual_tol)
        if _log.isEnabledFor(logging.DEBUG):
            top = np.argsort(-np.abs(xn[:nm] - x[:nm]))[:3]
            _log.debug("equilibrate %d: secondary %.3g x tol, primary %.3g, knee %s, proposal "
                       "%.3g (%s), cost %.6g, relax %.3g, %d evaluations", it, worst,
                       float(np.max(np.abs(rp), initial=0.0)), eq_ok, da,
                       ", ".join(f"{som.muscle_names[j]} {x[j]:.3f}->{xn[j]:.3f}" for j in top),
                       cost, relax, work.now() - w_start)
        if ok_now and qp_ok and da < st.tol_activation:  # da: the QP's full proposal
            converged, reason = True, "converged"
            best = (key, qs, x, F, rp, rs, cost)
            break
        if ok_now:
            feasible += 1
            if feasible == 1 or da < feas_best[0]:
                feas_best = (da, (key, qs, x, F, rp, rs, cost))
            if feasible >= (FEASIBLE_STALL if stall is None else stall):
                best = feas_best[1]
                reason = (f"{FEASIBLE_PREFIX} (strict tolerances) at {feasible} linearisations, "
                          f"activations unsettled: QP proposal change {feas_best[0]:.3g} "
                          f">= tol_activation {st.tol_activation:g}")
                break
        step_x = xn - x
        if prev_step is not None and float(step_x[:nm] @ prev_step[:nm]) < 0.0:
            relax = max(RELAX_MIN, 0.5 * relax)  # the activations reverse: damp the update
        else:
            relax = min(1.0, 1.5 * relax)
        prev_step = relax * step_x
        x = np.clip(x + relax * step_x, lo_x, hi_x)
        dq = relax * dq
        Fn = x[:nm] * mats["F1"] + mats["P"]
        # far from the fixed point an approximate equilibrium serves: cap the knee solver
        kw = ({"max_iter": SETTLE_ITER_FAR, "max_restarts": 0} if da > SETTLE_FAR_DA
              else {"max_restarts": SETTLE_RESTARTS})
        eq = _settle(dm, q, extra, Fn, np.clip(qs + dq, dm.lower, dm.upper), **kw)
        if not eq.converged and da <= SETTLE_FAR_DA:  # try from the current point too
            eq2 = _settle(dm, q, extra, Fn, qs, **kw)
            if eq2.residual_norm < eq.residual_norm:
                eq = eq2
        eq, qn = _force_passes(dm, q, extra, x, eq, state, residual, tol_s, **kw)
        eq_ok = eq.converged
        # the trust region on the predicted secondary step follows how well K predicted it
        pred = float(np.max(np.abs(dq * scale)))
        miss = float(np.max(np.abs((qn - qs - dq) * scale)))
        if ADAPT_TRUST_EQ:  # measured: hurts on lenhart2015 (frames stall), off by default
            trust = (max(TRUST_MIN_EQ, 0.5 * trust) if miss > max(pred, 1e-5)
                     else min(TRUST_MAX, 1.5 * trust))
        qs = qn
    assert best is not None
    if not converged and feas_best[1] is not None and not reason.startswith(FEASIBLE_PREFIX):
        best = feas_best[1]
        reason = (f"{FEASIBLE_PREFIX} (strict tolerances), activations unsettled after "
                  f"{it} linearisations: QP proposal change {feas_best[0]:.3g} >= "
                  f"tol_activation {st.tol_activation:g}")
    _, qs, x, F, rp, rs, cost = best
    if not converged and reason.startswith(("no convergence", "work budget")):
        reason += (f" (equilibrate: secondary residual {np.max(np.abs(rs) / tol_s):.3g} x tol, "
                   f"primary {np.max(np.abs(rp), initial=0.0):.3g}, QP {status})")
    return qs, x, F, rp, rs, converged, reason, it, cost



class _OverBudget(Exception):
    """Raised inside the reduced solve when a stage's work budget is spent."""


class _Settled(Exception):
    """Raised by the reduced solve's callback at a feasible iterate where SLSQP's iterates
    have settled (see ``REDUCED_CALM``); carries the iterate."""

    def __init__(self, z: np.ndarray) -> None:
        super().__init__("settled")
        self.z = z


def _condense(A: np.ndarray, b: np.ndarray, nx: int, n_prim: int) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``_qp_rows`` with the secondary step eliminated through the secondary rows
    (K_ss dq = b_s - A_s,x z): the primary rows' linearisation in z = [a, x] alone,
    (A_p,x - M A_s,x) z = b_p - M b_s, M = A_p,dq K_ss^-1. Its matrix is d r_p / d z at a
    settled knee (the secondary coordinates following the tensions)."""
    ns = (A.shape[1] - nx) // 2
    Ap, As = A[:n_prim], A[n_prim:]
    M = _ls_solve(As[:, nx:nx + ns].T, Ap[:, nx:nx + ns].T).T
    return Ap[:, :nx] - M @ As[:, :nx], b[:n_prim] - M @ b[n_prim:]


def _reduced_loop(dm: DeformableModel, q: np.ndarray, extra: np.ndarray, qs: np.ndarray,
                  x: np.ndarray, state: Any, residual: Any, static: _Static, warm: bool,
                  tensions: Any) -> tuple:
    """Activations and reserves by SLSQP on the reduced problem (method 'reduced'): the
    secondary coordinates are a function of the activations, q_s(z), the knee solver's
    equilibrium under the tensions of z (re-settled under the tensions at the settled pose),
    so the unknowns are z = [a, x] alone: min sum |s z + o|^p subject to the primary residual
    r_p(z) = 0 and the bounds. The constraint Jacobian is d r_p / d z with the knee following
    (implicit function theorem through K, ``_condense``); SLSQP's quasi-Newton model of the
    Lagrangian carries the curvature a linearisation alone misses (the moment arms change as
    the knee deforms under the muscle forces). Converged when SLSQP meets its tolerance on the
    cost (``REDUCED_FTOL``) or its iterates settle (``REDUCED_CALM``), and the solution is a
    knee equilibrium (eq_tol_force / eq_tol_torque) with the primary residual within
    residual_tol.
    Returns (qs, x, F, rp, rs, converged, reason, iterations, cost)."""
    from scipy.optimize import minimize

    from readysim_mj.so.problem import _weights

    som, st = dm.som, dm.som.settings
    nm, nx = len(som.muscle_names), len(som.muscle_names) + len(som.reserves)
    sec, prim = dm.sec, dm.prim_rows
    rows = np.concatenate([prim, sec])
    rscale = np.where(dm.rot, 1.0 / _LS, 1.0)
    tol_s = np.where(dm.rot, st.eq_tol_torque, st.eq_tol_force)
    lo_x, hi_x = som.min_control.copy(), som.max_control.copy()
    w_start, limit, p = work.now(), st.frame_work_limit, st.exponent
    rtol = max(float(st.residual_tol), 1e-12)
    last = {"qs": np.asarray(qs, float).copy(), "n": 0}
    memo: dict[bytes, tuple] = {}

    def settled(z: np.ndarray, budget: bool = True) -> tuple:
        key = z.tobytes()
        if key not in memo:
            if budget and (over := _over_budget(limit, w_start, last["n"] + 1)) is not None:
                raise _OverBudget(over)
            eq, qn = _consistent_settle(dm, q, extra, z, last["qs"], state, residual, tol_s,
                                        max_restarts=SETTLE_RESTARTS)
            S = state(qn)
            F, rp, rs = residual(S, z)
            ok = bool(eq.converged) and float(np.max(np.abs(rs) / tol_s)) <= 1.0
            if ok:
                last["qs"] = qn
            if len(memo) > 16:
                memo.clear()
            memo[key] = (qn, ok, S, F, rp, rs)
        return memo[key]

    def linearised(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d r_p / d z, its right-hand side) at the settled knee of z."""
        qn, _, S, F, _, _ = settled(z)
        last["n"] += 1
        last["z"] = z.copy()  # SLSQP's current iterate
        K = _fd_stiffness(dm, static, qn, extra, F, S["tau"] + S["D"].T @ F,
                          (lambda qq, zz=z: tensions(qq, zz)) if K_AT_ACTIVATIONS else None)
        return _condense(*_qp_rows(S, K, rows, prim.shape[0], nm, nx, rscale), nx, prim.shape[0])

    def cost(z: np.ndarray) -> tuple[float, np.ndarray]:
        S = settled(z)[2]
        s_, o_ = _weights(som, S["mats"]["F1"], S["mats"]["P"])
        u = s_ * z + o_
        return float(np.sum(np.abs(u) ** p)), p * s_ * np.abs(u) ** (p - 1) * np.sign(u)

    def cons(z: np.ndarray) -> np.ndarray:
        return settled(z)[4] / rtol

    def cons_jac(z: np.ndarray) -> np.ndarray:
        return linearised(z)[0] / rtol

    hist: dict[str, Any] = {"z": None, "f": 0.0, "calm": 0}

    def settle_test(zk: np.ndarray) -> None:
        zk = np.clip(np.asarray(zk, float), lo_x, hi_x)
        f = cost(zk)[0]
        if hist["z"] is not None:
            da = float(np.max(np.abs(zk[:nm] - hist["z"][:nm]), initial=0.0))
            calm = da < st.tol_activation and abs(f - hist["f"]) <= st.tol_activation ** 2
            hist["calm"] = hist["calm"] + 1 if calm else 0
        hist["z"], hist["f"] = zk.copy(), f
        if hist["calm"] >= REDUCED_CALM:
            _, ok, _, _, rp, _ = settled(zk)
            if ok and float(np.max(np.abs(rp), initial=0.0)) <= st.residual_tol:
                raise _Settled(zk)

    z0 = np.clip(np.asarray(x, float), lo_x, hi_x)
    reason, converged = "", False
    best = z0
    try:
        if not warm and COLD_QP_FIRST:  # a cold frame: the first activations from one QP
            S0 = state(last["qs"])
            F0 = residual(S0, z0)[0]
            K0 = _fd_stiffness(dm, static, last["qs"], extra, F0, S0["tau"] + S0["D"].T @ F0)
            A0, b0 = _qp_rows(S0, K0, rows, prim.shape[0], nm, nx, rscale)
            zq = _qp_condensed(som, S0["mats"], A0, b0, z0, prim.shape[0], lo_x, hi_x)[0]
            if zq is not None:
                z0 = zq[:nx]
        best = z0
        res = minimize(cost, z0, jac=True, method="SLSQP", bounds=list(zip(lo_x, hi_x, strict=True)),
                       constraints=[{"type": "eq", "fun": cons, "jac": cons_jac}],
                       options={"maxiter": st.max_outer, "ftol": REDUCED_FTOL},
                       callback=settle_test)
        best = np.clip(res.x, lo_x, hi_x)
        qn, ok, S, F, rp, rs = settled(best)
        feasible = ok and float(np.max(np.abs(rp), initial=0.0)) <= st.residual_tol
        converged = bool(res.success) and feasible
        reason = ("converged" if converged else
                  f"SLSQP: {res.message}" + ("" if feasible else
                  f" (secondary residual {np.max(np.abs(rs) / tol_s):.3g} x tol, primary "
                  f"{np.max(np.abs(rp), initial=0.0):.3g}, knee solve "
                  f"{'converged' if ok else 'unconverged'})"))
        it = int(res.nit)
    except _Settled as e:
        best, converged, it = e.z, True, last["n"]
        reason = (f"converged (SLSQP iterates settled: {REDUCED_CALM} steps changing the "
                  f"activations by < tol_activation {st.tol_activation:g})")
    except _OverBudget as e:
        reason, it, best = str(e), last["n"], last.get("z", best)
    except (SolverError, ReadySimError, np.linalg.LinAlgError) as e:
        reason, it, best = f"{type(e).__name__}: {e}", last["n"], last.get("z", best)
    qn, ok, S, F, rp, rs = settled(best, budget=False)
    c = cost(best)[0]
    return qn, best, F, rp, rs, converged, reason, it, c


def _polished_loop(dm: DeformableModel, q: np.ndarray, extra: np.ndarray, qs: np.ndarray,
                   x: np.ndarray, state: Any, residual: Any, static: _Static, warm: bool,
                   tensions: Any) -> tuple:
    """Method 'polished': the 'equilibrate' alternation (its knee re-settles under the proposed
    tensions step over the slack region of a ligament, e.g. a patellar tendon that a
    quadriceps must first tighten, where the derivative alone sees no moment arm), then the
    'reduced' SLSQP from its result to the optimum's tolerance. The reduced solve's result is
    kept when it converged; else the alternation's.
    Returns (qs, x, F, rp, rs, converged, reason, iterations, cost)."""
    first = _equilibrate_loop(dm, q, extra, qs, x, state, residual, static, warm, tensions,
                              stall=POLISH_AFTER)
    if first[5]:
        return first
    second = _reduced_loop(dm, q, extra, first[0], first[1], state, residual, static, True,
                           tensions)
    if second[5]:
        return (*second[:6], f"{second[6]} (polished)", first[7] + second[7], second[8])
    return (*first[:6], f"{first[6]}; polish: {second[6]}", first[7] + second[7], first[8])


def _consistent_settle(dm: DeformableModel, q: np.ndarray, extra: np.ndarray, x: np.ndarray,
                       init: np.ndarray, state: Any, residual: Any, tol_s: np.ndarray,
                       **kw: Any) -> tuple[Any, np.ndarray]:
    """The knee solver's equilibrium under the tensions of activations x, re-settled under the
    tensions at the settled pose (the fibre lengths move with the secondary pose) up to
    ``FORCE_PASSES`` times until the two agree. Returns (Equilibrium, secondary coordinates)."""
    F, _, _ = residual(state(init), x)
    return _force_passes(dm, q, extra, x, _settle(dm, q, extra, F, init, **kw), state, residual,
                         tol_s, **kw)


def _force_passes(dm: DeformableModel, q: np.ndarray, extra: np.ndarray, x: np.ndarray, eq: Any,
                  state: Any, residual: Any, tol_s: np.ndarray,
                  **kw: Any) -> tuple[Any, np.ndarray]:
    """The tensions at fixed activations x depend on the secondary pose (fibre lengths):
    re-settle a converged knee solve ``eq`` under the tensions at its pose until the two agree,
    up to ``FORCE_PASSES`` times. Returns (Equilibrium, secondary coordinates)."""
    qn = np.clip(np.asarray(eq.secondary, float), dm.lower, dm.upper)
    for _ in range(FORCE_PASSES):
        if not eq.converged:
            break
        F2, _, rs2 = residual(state(qn), x)
        if float(np.max(np.abs(rs2) / tol_s)) <= 1.0:
            break
        eq = _settle(dm, q, extra, F2, qn, **kw)
        qn = np.clip(np.asarray(eq.secondary, float), dm.lower, dm.upper)
    return eq, qn


def _trust_loop(dm: DeformableModel, q: np.ndarray, extra: np.ndarray, qs: np.ndarray,
                x: np.ndarray, state: Any, residual: Any, static: _Static, warm: bool,
                tensions: Any) -> tuple:
    """Activations by a trust-region SQP in the reduced space of settled knees (method
    'trust'): every iterate's secondary coordinates are the knee solver's equilibrium under
    its tensions; each linearisation's QP (secondary rows coupled through K at fixed
    activations) proposes an activation step inside a box trust region; the trial is settled
    and accepted when the merit cost + MERIT_MU (sum |r_p| + sum |r_s| scaled) falls by at
    least a tenth of the QP's predicted fall; the region doubles after a good step that
    reached it and shrinks to a quarter of the step after a refused one. Converged when the
    iterate is in equilibrium (knee solve converged, eq_tol_force / eq_tol_torque), the
    primary residual within residual_tol and the QP's proposal, inside a region it does not
    reach, changes the activations by < tol_activation.
    Returns (qs, x, F, rp, rs, converged, reason, iterations, cost)."""
    from readysim_mj.so.problem import _weights

    som, st = dm.som, dm.som.settings
    nm, ns = len(som.muscle_names), len(dm.sec)
    nx = nm + len(som.reserves)
    prim = dm.prim_rows
    rows = np.concatenate([prim, dm.sec])
    scale = np.where(dm.rot, _LS, 1.0)
    rscale = np.where(dm.rot, 1.0 / _LS, 1.0)
    tol_s = np.where(dm.rot, st.eq_tol_torque, st.eq_tol_force)
    lo_x, hi_x = som.min_control.copy(), som.max_control.copy()
    p = st.exponent
    w_start, limit = work.now(), st.frame_work_limit

    def cost_of(S: Mapping[str, Any], xx: np.ndarray) -> float:
        s_, o_ = _weights(som, S["mats"]["F1"], S["mats"]["P"])
        return float(np.sum(np.abs(s_ * xx + o_) ** p))

    # the QP keeps the linearised primary residuals inside half their tolerance, not at zero
    # (an exact zero would chase the knee solve's tolerance with the activations); the
    # secondary rows stay equalities: the secondary step is the knee's predicted response,
    # not a free lever (a band would let it slide along the patella's soft modes)
    band = np.concatenate([np.full(prim.shape[0], BAND_FRACTION * st.residual_tol),
                           np.zeros(ns)])

    def merit(cost: float, rp: np.ndarray, rs: np.ndarray) -> float:
        """cost + MERIT_MU x the residuals' excess over the QP's bands (the l1 merit whose
        model the QP minimises; inside the bands the knee solve's own tolerance would make the
        merit noisy at the cost's scale)."""
        ex_p = np.maximum(np.abs(rp) - BAND_FRACTION * st.residual_tol, 0.0)
        ex_s = np.maximum(np.abs(rs) - tol_s, 0.0) * rscale
        return cost + MERIT_MU * float(np.sum(ex_p) + np.sum(ex_s))

    if not warm and COLD_QP_FIRST:  # the first activations from a QP at the start pose
        S = state(qs)
        F, _, _ = residual(S, x)
        K = _fd_stiffness(dm, static, qs, extra, F, S["tau"] + S["D"].T @ F)
        A, b = _qp_rows(S, K, rows, prim.shape[0], nm, nx, rscale)
        zs, _, _, _, _ = _qp_step(som, S["mats"], A, b, x, qs, lo_x, hi_x, dm.lower, dm.upper,
                                  TRUST_MAX, scale)
        if zs is not None:
            x = np.clip(zs[:nx], lo_x, hi_x)
            qs = np.clip(qs + zs[nx:nx + ns], dm.lower, dm.upper)
    tight = {"tol_force": SETTLE_TIGHT * st.eq_tol_force,
             "tol_torque": SETTLE_TIGHT * st.eq_tol_torque}
    eq, qs = _consistent_settle(dm, q, extra, x, qs, state, residual, tol_s,
                                max_restarts=SETTLE_RESTARTS, **tight)
    S = state(qs)
    F, rp, rs = residual(S, x)
    cost = cost_of(S, x)
    phi = merit(cost, rp, rs)
    delta = TRUST_A0 if warm else 1.0
    it, status, K = 0, "", None
    A = b = np.zeros(0)
    converged, reason = False, f"no convergence in {st.max_outer} linearisations"
    while it < st.max_outer:
        if (over := _over_budget(limit, w_start, it)) is not None:
            reason = over
            break
        it += 1
        if K is None:  # a refused step keeps the iterate and its linearisation
            K = _fd_stiffness(dm, static, qs, extra, F, S["tau"] + S["D"].T @ F,
                              (lambda qq, xx=x: tensions(qq, xx)) if K_AT_ACTIVATIONS else None)
            A, b = _qp_rows(S, K, rows, prim.shape[0], nm, nx, rscale)
            if eq.converged:  # a settled knee keeps its (in-tolerance) residual: no chase
                b[prim.shape[0]:] -= rs
        # the QP's full proposal (no activation trust region) decides convergence
        zs, qp_ok, status, _, _ = _qp_step(som, S["mats"], A, b, x, qs, lo_x, hi_x, dm.lower,
                                           dm.upper, TRUST_MAX, scale, band, STEP_WEIGHT_TRUST,
                                           SLACK_WEIGHT_TRUST)
        if zs is None:
            reason = f"QP failed ({status})"
            break
        da_full = float(np.max(np.abs(zs[:nm] - x[:nm]), initial=0.0))
        zs_full = zs
        ok_now = (eq.converged and bool(np.all(np.abs(rs) <= tol_s))
                  and float(np.max(np.abs(rp), initial=0.0)) <= st.residual_tol)
        if ok_now and qp_ok and da_full < st.tol_activation:
            converged, reason = True, "converged"
            break
        if da_full > delta:  # the step inside the trust region
            lo_t, hi_t = lo_x.copy(), hi_x.copy()
            lo_t[:nm] = np.maximum(lo_x[:nm], x[:nm] - delta)
            hi_t[:nm] = np.minimum(hi_x[:nm], x[:nm] + delta)
            zs, qp_ok, status, _, _ = _qp_step(som, S["mats"], A, b, x, qs, lo_t, hi_t,
                                               dm.lower, dm.upper, TRUST_MAX, scale, band,
                                               STEP_WEIGHT_TRUST, SLACK_WEIGHT_TRUST)
            if zs is None:
                reason = f"QP failed ({status})"
                break
        xn, dq = zs[:nx], zs[nx:nx + ns]
        da = float(np.max(np.abs(xn[:nm] - x[:nm]), initial=0.0))
        pred = phi - cost_of(S, xn)  # the QP meets its linearised rows: no residual left
        kw = ({"max_iter": SETTLE_ITER_FAR, "max_restarts": 0} if da > SETTLE_FAR_DA
              else {"max_restarts": SETTLE_RESTARTS})
        kw.update(tight)
        eq_t, qs_t = _consistent_settle(dm, q, extra, xn, np.clip(qs + dq, dm.lower, dm.upper),
                                        state, residual, tol_s, **kw)
        S_t = state(qs_t)
        F_t, rp_t, rs_t = residual(S_t, xn)
        cost_t = cost_of(S_t, xn)
        phi_t = merit(cost_t, rp_t, rs_t)
        rho = (phi - phi_t) / pred if pred > 0 else (1.0 if phi_t < phi else -1.0)
        if _log.isEnabledFor(logging.DEBUG):
            jp = int(np.argmax(np.abs(rp))) if rp.size else 0
            jm = int(np.argmax(np.abs(zs_full[:nm] - x[:nm]))) if nm else 0
            _log.debug("trust it %d: da_full %.3g (%s) da %.3g delta %.3g ok %s (knee %s, rs %.3g "
                       "x tol, rp %.3g at %s -> %.3g, predicted %.3g there) merit %.6g -> %.6g "
                       "pred %.3g rho %.3g", it,
                       da_full, som.muscle_names[jm] if nm else "", da, delta, ok_now,
                       eq.converged, float(np.max(np.abs(rs) / tol_s)),
                       float(np.max(np.abs(rp), initial=0.0)),
                       som.idm.coordinates[prim[jp]] if rp.size else "",
                       float(np.max(np.abs(rp_t), initial=0.0)),
                       float((A[:prim.shape[0]] @ zs - b[:prim.shape[0]])[int(np.argmax(
                           np.abs(rp_t)))]) if rp.size else 0.0, phi, phi_t, pred, rho)
            dz = zs[:nx] - x
            _log.debug("   step: muscles %.3g reserves %.3g dq %.3g slack %.3g; rp_t - rp %s",
                       float(np.max(np.abs(dz[:nm]), initial=0)),
                       float(np.max(np.abs(dz[nm:]), initial=0)),
                       float(np.max(np.abs(zs[nx:nx + ns] * scale))),
                       float(np.max(np.abs(zs[nx + ns:]))),
                       np.round((rp_t - rp)[np.argsort(-np.abs(rp_t - rp))[:3]], 4))
        if rho > 0.1:
            x, qs, eq, S, F, rp, rs, cost, phi = xn, qs_t, eq_t, S_t, F_t, rp_t, rs_t, cost_t, phi_t
            K = None
            if rho > 0.75 and da >= 0.5 * delta:
                delta = min(1.0, 2.0 * delta)
        else:
            delta = 0.25 * max(da, TRUST_A_MIN)
            if delta < TRUST_A_MIN:
                reason = (f"stalled: the activation trust region collapsed ({delta:.2g}) at "
                          f"activation proposal {da:.3g}")
                break
    if not converged and reason.startswith(("no convergence", "work budget", "stalled")):
        reason += (f" (trust: secondary residual {np.max(np.abs(rs) / tol_s):.3g} x tol, "
                   f"primary {np.max(np.abs(rp), initial=0.0):.3g}, knee solve "
                   f"{'converged' if eq.converged else 'unconverged'}, QP {status})")
    return qs, x, F, rp, rs, converged, reason, it, cost


def _frame_result(dm: DeformableModel, x: np.ndarray, F: np.ndarray, qs: np.ndarray,
                  report: Mapping[str, Any], rp: np.ndarray, rs: np.ndarray, converged: bool,
                  reason: str, it: int, wall: float, cpu: float, evaluations: int,
                  cost: float, objective: float | None = None) -> dict[str, np.ndarray]:
    """The frame's arrays; cost: the whole SO cost (pinned reserves included), objective: what
    the frame's optimisation minimised (without them; ``_result_rank`` compares it)."""
    som = dm.som
    nm, nc = len(som.muscle_names), som.idm.nc
    resid = np.zeros(nc)
    resid[dm.prim_rows] = rp
    resid[dm.sec] = rs
    lig = np.full(len(dm.ligament_names), np.nan)
    if tuple(report["ligament_names"]) == dm.ligament_names:
        lig = np.asarray(report["ligament_force"], float)

    def contact(names: str) -> tuple[float, float, float, np.ndarray, float]:
        """The pairs' summed load: |sum of forces|, medial, lateral, force-weighted CoP
        (in the first pair's reference frame, NaN when the pairs' frames differ), contacts."""
        cfs = [report["contacts"][n] for n in names.split(",") if n and n in report["contacts"]]
        if not cfs:
            return np.nan, np.nan, np.nan, np.full(3, np.nan), np.nan
        mag = float(np.linalg.norm(np.sum([np.asarray(c.total, float) for c in cfs], axis=0)))
        w = np.array([c.magnitude for c in cfs], float)
        cops = np.array([np.asarray(c.cop, float) for c in cfs])
        ok = np.isfinite(cops).all(axis=1) & (w > 0)
        same = len({c.body for c in cfs}) == 1
        cop = (w[ok] @ cops[ok]) / w[ok].sum() if ok.any() and same else np.full(3, np.nan)
        return (mag, float(sum(c.medial for c in cfs)), float(sum(c.lateral for c in cfs)), cop,
                float(sum(c.n_contacts for c in cfs)))

    tf, pf = contact(dm.tf_pair), contact(dm.pf_pair)
    a = x[:nm]
    return {
        "activation": a, "muscle_force": np.asarray(F, float), "reserve_control": x[nm:],
        "reserve_force": x[nm:] * np.array([r.optimal_force for r in som.reserves]),
        "torque_residual": resid, "cost": np.float64(cost),
        "objective": np.float64(cost if objective is None else objective),
        "converged": np.bool_(converged),
        "solve_s": np.float64(wall), "cpu_s": np.float64(cpu), "iterations": np.int64(it),
        "evaluations": np.int64(evaluations),
        "secondary": np.asarray(qs, float), "secondary_residual": np.asarray(rs, float),
        "ligament_force": lig,
        "tf_total_n": np.float64(tf[0]), "tf_medial_n": np.float64(tf[1]),
        "tf_lateral_n": np.float64(tf[2]), "tf_cop": tf[3], "tf_contacts": np.float64(tf[4]),
        "pf_total_n": np.float64(pf[0]), "pf_cop": pf[3], "pf_contacts": np.float64(pf[4]),
        "status": np.array(reason[:300]),
    }


# ------------------------------------------------------------------------------- frame task


def deformable_task(package_path: str | Path, reserves: Sequence[Any] | None, settings: Any,
                    muscle_overrides: Mapping[str, Mapping[str, float]] | None = None) -> Any:
    """The deformable SO as a :class:`readysim_mj.parallel.FrameTask`: frames {q, qdot, tau}.
    ``muscle_overrides``: {muscle: {metadata field: value}} the workers put over the package they
    load (an in-memory edit of its muscles, e.g. a strength factor); none: the arguments (and
    so the checkpoints' fingerprint) are those of a package used as it is on disk."""
    from readysim_mj.parallel import FrameTask

    args: tuple[Any, ...] = (str(package_path), None if reserves is None else tuple(reserves), settings)
    if muscle_overrides:
        args += ({m: dict(v) for m, v in sorted(muscle_overrides.items())},)
    return FrameTask("readysim_mj.so.deformable:deformable_frame",
                     "readysim_mj.so.deformable:deformable_init", args,
                     f"so-deformable-r{FRAME_REVISION}")


def deformable_init(package_path: str, reserves: Sequence[Any] | None, settings: Any,
                    muscle_overrides: Mapping[str, Mapping[str, float]] | None = None) -> tuple[Any, Any]:
    """Worker state: (DeformableModel, scratch MjData), the package loaded once per worker (its
    muscles' metadata updated by ``muscle_overrides``)."""
    from readysim_mj.mjcf.package import load_package

    pkg = load_package(package_path)
    if muscle_overrides:
        meta = copy.deepcopy(pkg.meta)
        for mu in meta.get("muscles", []):
            mu.update(muscle_overrides.get(mu["name"], {}))
        pkg = replace(pkg, meta=meta)
    dm = deformable_model(pkg, reserves, settings)
    return dm, mujoco.MjData(dm.som.idm.model)


def _muscle_overrides(pkg: Any) -> dict[str, dict[str, Any]]:
    """The muscle metadata of the in-memory ``pkg`` that differs from its package on disk
    (numbers only), so the workers, which load the package from disk, use the edited values;
    any other difference from the files is a ReadySimError (the workers would lose it)."""
    from readysim_mj.mjcf.package import read_meta

    disk = read_meta(pkg.path)
    # any other in-memory edit would be silently lost in the workers: refuse it
    other = sorted(k for k in set(pkg.meta) | set(disk)
                   if k != "muscles" and pkg.meta.get(k) != disk.get(k))
    on_disk = {m.get("name"): m for m in disk.get("muscles", [])}
    out: dict[str, dict[str, Any]] = {}
    for mu in pkg.meta.get("muscles", []):
        ref = on_disk.get(mu.get("name"), {})
        diff = {k: v for k, v in mu.items() if isinstance(v, int | float) and not isinstance(v, bool)
                and ref.get(k) != v}
        rest = sorted(k for k in set(mu) | set(ref) if k not in diff and mu.get(k) != ref.get(k))
        if rest:
            other.append(f"muscles[{mu.get('name')}].{rest[0]}")
        if diff:
            out[mu["name"]] = diff
    if other or len(on_disk) != len(pkg.meta.get("muscles", [])):
        what = other[0] if other else "the muscle list"
        raise ReadySimError(f"the package in memory differs from its files at {pkg.path} in "
                            f"{what!r}; the deformable SO's workers load the package from disk "
                            "and carry only numeric muscle fields (e.g. a strength factor): "
                            "save the edited package (readysim_mj.mjcf.package) and run on that")
    return out


def deformable_frame(state: tuple[Any, Any], frame: Mapping[str, np.ndarray],
                     warm: Mapping[str, np.ndarray] | None) -> dict[str, np.ndarray]:
    """One frame of the task, warm-started from its predecessor (its best iterate when it did
    not converge), or, without one, from the frame's own ``warm_*`` entries (secondary,
    activation, reserve_control, muscle_force: a backward pass's start)."""
    dm, data = state
    if warm is None and "warm_secondary" in frame:  # a backward pass's start (``_backward``)
        warm = {k[5:]: frame[k] for k in frame if k.startswith("warm_")}
    return solve_frame_deformable(dm, frame["q"], frame["qdot"], frame["tau"], warm, data)


_WARM_KEYS = ("secondary", "activation", "reserve_control", "muscle_force")


def _result_rank(r: Mapping[str, Any] | None) -> tuple[int, float]:
    """``_start_rank`` of a frame's result dict (None: a failed frame, last)."""
    if r is None:
        return (3, math.inf)
    cost = float(r["objective"] if "objective" in r else r["cost"])
    return _start_rank((None, None, None, None, None, bool(r["converged"]), str(r["status"]),
                        0, cost if math.isfinite(cost) else math.inf))


def _backward(frames: Sequence[Mapping[str, np.ndarray]], results: list[Any],
              solve: Any, tried: set[int] | None = None) -> tuple[list[Any], np.ndarray, np.ndarray]:
    """Backward passes over a finished run (``BACKWARD``): every unconverged frame (not a
    failed one) whose successor converged is solved again, warm-started from that successor;
    the better of the two results is kept (``_result_rank``: converged, then feasible, then
    the lower objective), and a frame that so became converged makes its predecessor a
    candidate of the next pass. Each frame is retried at most once. ``solve(list of frame
    dicts with warm_* entries, pass number)`` returns (their results, None for a failed one;
    which of them were computed in this call), so a pass runs on the run's executor. A
    replaced frame's solve_s/cpu_s are its retry's. Measured on lenhart2015 overground_17 (34
    stance frames): the chain's first frames (heel strike, cold) run out of their budget
    while the frame after them, warm, converges; frame 1.345 s warm from 1.365 s converged in
    29 s CPU. Returns the results, which frames a pass replaced, and which of those were
    computed in this call (not reloaded from a pass's checkpoints). ``tried``: frames not to
    retry (updated with the ones this call retries)."""
    results = list(results)
    replaced = np.zeros(len(results), bool)
    computed = np.zeros(len(results), bool)
    tried = set() if tried is None else tried
    k = 0
    while True:
        cand = [i for i in range(len(results) - 1)
                if i not in tried and results[i] is not None and not bool(results[i]["converged"])
                and results[i + 1] is not None and bool(results[i + 1]["converged"])]
        if not cand:
            return results, replaced, computed
        k += 1
        tried.update(cand)
        batch = [{**frames[i], **{f"warm_{n}": np.asarray(results[i + 1][n]) for n in _WARM_KEYS}}
                 for i in cand]
        got, fresh = solve(batch, k)
        for i, r, c in zip(cand, got, fresh, strict=True):
            if r is not None and _result_rank(r) < _result_rank(results[i]):
                r = dict(r)
                r["status"] = np.array(f"backward pass {k}, warm from the next frame: "
                                       f"{r['status']}"[:300])
                results[i] = r
                replaced[i] = True
                computed[i] = bool(c)


def _restart(frames: Sequence[Mapping[str, np.ndarray]], results: list[Any],
             solve: Any) -> tuple[list[Any], np.ndarray, np.ndarray]:
    """The restart pass over a finished run (``RESTART``): each maximal run of unconverged (or
    failed) frames a..b whose predecessor a-1 converged is solved again as one warm-started
    chain a-1..b whose first frame starts cold, so that the chain can leave the basin the run
    carried into those frames (a warm start keeps the predecessor's activations and secondary
    coordinates; a cold start takes the frame's own kinematics and a QP's activations). Every
    frame keeps the better of its two results (``_result_rank``); frame a-1's new result,
    better or not, starts a. Runs at the run's first frame have no converged predecessor and
    are left. ``solve(list of frame dicts, chain lengths)`` returns (their results, None for a
    failed one; which of them were computed in this call), the chains independent, so the pass
    runs on the run's executor. Returns the results, which frames it replaced, and which of
    those were computed in this call."""
    results = list(results)
    n = len(results)
    replaced = np.zeros(n, bool)
    computed = np.zeros(n, bool)
    ok = [r is not None and bool(r["converged"]) for r in results]
    runs = []
    i = 1
    while i < n:
        if ok[i] or not ok[i - 1]:
            i += 1
            continue
        j = i
        while j + 1 < n and not ok[j + 1]:
            j += 1
        runs.append((i - 1, j))
        i = j + 1
    if not runs:
        return results, replaced, computed
    idx = [k for a, b in runs for k in range(a, b + 1)]
    start = {k: a for a, b in runs for k in range(a, b + 1)}
    got, fresh = solve([dict(frames[k]) for k in idx], [b - a + 1 for a, b in runs])
    for k, r, c in zip(idx, got, fresh, strict=True):
        if r is not None and _result_rank(r) < _result_rank(results[k]):
            r = dict(r)
            lead = ("restart pass, the chain's cold start" if k == start[k] else
                    f"restart pass, {k - start[k]} frame(s) after the chain's cold start")
            r["status"] = np.array(f"{lead}: {r['status']}"[:300])
            results[k] = r
            replaced[k] = True
            computed[k] = bool(c)
    return results, replaced, computed


def _passes(frames: Sequence[Mapping[str, np.ndarray]], results: list[Any], back: Any,
            chains: Any) -> tuple[list[Any], np.ndarray, np.ndarray]:
    """The passes after the chained run: backward (``_backward`` with ``back``), then the
    restart pass (``_restart`` with ``chains``) and the backward passes again for what it
    converged. Returns the results, which frames the passes replaced, which of those were
    computed in this call."""
    results = list(results)
    replaced = np.zeros(len(results), bool)
    computed = np.zeros(len(results), bool)
    tried: set[int] = set()

    def merge(rep: np.ndarray, comp: np.ndarray) -> None:
        nonlocal replaced, computed
        replaced = replaced | rep
        computed = np.where(rep, comp, computed)

    if BACKWARD:
        results, rep, comp = _backward(frames, results, back, tried)
        merge(rep, comp)
    if RESTART:
        results, rep, comp = _restart(frames, results, chains)
        merge(rep, comp)
        if BACKWARD and rep.any():  # retried again only where the successor changed
            tried -= {i for i in range(len(results) - 1) if rep[i + 1]}
            results, rep, comp = _backward(frames, results, back, tried)
            merge(rep, comp)
    return results, replaced, computed


def deformable_frames(pkg: Any, kin: Any, id_result: Any, reserves: Sequence[Any] | None,
                      settings: Any, *, out_dir: str | Path | None = None, resume: bool = False,
                      progress: bool = False, chunk: int | None = None) -> tuple[Any, Any]:
    """Run every frame through ``run_frames`` (settings.executor/workers/chunk; ``chunk``
    given here wins), then the backward passes (``_backward``; their checkpoints in
    ``out_dir/backward_K_DIGEST``), and return (FrameRun, DeformableModel). A package
    without a path on disk runs serially in this process (a pool's workers load the package
    from its path)."""
    from readysim_mj.parallel import FrameRun, _digest, run_frames

    chunk = getattr(settings, "chunk", None) if chunk is None else chunk
    if chunk is not None and int(chunk) < 1:
        raise ReadySimError(f"chunk must be >= 1 frame, got {chunk}")
    if out_dir is not None and not resume:  # a former run's passes are not this one's
        for old in [*Path(out_dir).glob("backward_*"), *Path(out_dir).glob("restart_*")]:
            shutil.rmtree(old, ignore_errors=True)
    frames = [{"q": kin.q[i], "qdot": kin.qdot[i], "tau": id_result.generalized_forces[i]}
              for i in range(kin.n)]
    path = getattr(pkg, "path", None)
    if path is not None and (Path(path) / "readysim.json").is_file():
        task = deformable_task(path, reserves, settings, _muscle_overrides(pkg))
        run = run_frames(task, frames, executor=settings.executor, workers=settings.workers,
                         out_dir=out_dir, resume=resume, progress=progress, chunk=chunk)
        dm = deformable_model(pkg, reserves, settings)
        if BACKWARD or RESTART:
            def passed(batch: list[dict[str, np.ndarray]], name: str, lengths: list[int]) -> tuple[Any, Any]:
                # checkpointed beside the run in a folder named by the pass and its inputs, so
                # a resume reloads only the pass it would compute again
                sub = (None if out_dir is None else
                       Path(out_dir) / f"{name}_{_digest(batch, lengths)[:12]}")
                w = min(int(settings.workers or (os.cpu_count() or 1)), len(lengths))
                r = run_frames(task, batch, executor=settings.executor, workers=w,
                               out_dir=sub, resume=resume, progress=progress, chunk=lengths)
                return r.results, r.computed

            t0 = _time.perf_counter()
            # a backward pass: one chunk per frame (each carries its own start); the restart
            # pass: one chunk per chain
            res, rep, comp = _passes(
                frames, list(run.results),
                lambda batch, k: passed(batch, f"backward_{k}", [1] * len(batch)),
                lambda batch, lengths: passed(batch, "restart", list(lengths)))
            run = replace(run, results=tuple(res), wall_s=run.wall_s + _time.perf_counter() - t0,
                          computed=np.where(rep, comp, run.computed))
        return run, dm
    if settings.executor != "serial":
        raise ReadySimError("a package held only in memory runs serially; save it (a path with "
                            "readysim.json) to use executor " + repr(settings.executor))
    from readysim_mj.parallel import DEFAULT_CHUNK

    dm = deformable_model(pkg, reserves, settings)
    data = mujoco.MjData(dm.som.idm.model)
    ch = DEFAULT_CHUNK if chunk is None else int(chunk)
    t0 = _time.perf_counter()
    results: list[Any] = []
    for i, fr in enumerate(frames):
        warm = results[-1] if results and i % ch else None
        results.append(deformable_frame((dm, data), fr, warm))

    def chains(batch: list[dict[str, np.ndarray]], lengths: list[int]) -> tuple[list[Any], np.ndarray]:
        out: list[Any] = []
        pos = 0
        for length in lengths:
            prev = None
            for f in batch[pos:pos + length]:
                prev = deformable_frame((dm, data), f, prev)
                out.append(prev)
            pos += length
        return out, np.ones(len(batch), bool)

    results = _passes(frames, results, lambda batch, k: (
        [deformable_frame((dm, data), f, None) for f in batch], np.ones(len(batch), bool)), chains)[0]
    run = FrameRun(results=tuple(results), failed={}, computed=np.ones(len(frames), bool),
                   retried_chunks=(), executor="serial", chunk=ch, workers=1,
                   wall_s=_time.perf_counter() - t0)
    return run, dm
