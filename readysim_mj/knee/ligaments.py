"""Ligament bundles as MuJoCo spatial tendons with the Blankevoort (1991) force law.

Law (tension F in N, positive pulls; e = L/L0 - 1, L0 = slack length, e_t = transition
strain, k = linear stiffness in N per unit strain)::

    F = 0                     e < 0
    F = k e^2 / (2 e_t)       0 <= e <= e_t
    F = k (e - e_t / 2)       e > e_t

MuJoCo 4.0 evaluates it in C, with no Python callback, as the sum of two spatial
tendons on the same path. Established from the 4.0.1 documentation
(``tendon/spatial/stiffness``, "Polynomial forces") and by experiment (see the tests):
a tendon with ``stiffness = [a, b, c]`` and ``springlength = [lo, hi]`` has the
signed deviation ``x = L - hi`` for ``L > hi``, ``x = L - lo`` for ``L < lo`` and
no spring force for ``lo <= L <= hi``; the scalar force it applies along the tendon is
``-(a x + b x^2 + c x^3)``, and the x^2 term is NOT anti-symmetrised (below ``lo``
it also pulls), so a lower edge of 0 is needed to make the tendon slack in
compression (a spatial tendon length is never negative). ``qfrc_spring = J^T frc``.

The pair (L1 = L0 (1 + e_t), b = k / (2 e_t L0^2))::

    tendon ``name``        stiffness [0,  b, 0], springlength [0, L0]
    tendon ``name__lin``   stiffness [0, -b, 0], springlength [0, L1]

gives tension b (L-L0)^2 = k e^2/(2 e_t) on [L0, L1] and
b [(L-L0)^2 - (L-L1)^2] = b (L1-L0)(2L-L0-L1) = k (e - e_t/2) above L1: the law,
exactly (the two polynomials are the only ones with zero linear term below L1 and a
cancelled quadratic above it). The second tendon has a negative coefficient, which the
compiler accepts; its own force is "repulsive", only the sum is physical.

Caveat for dynamics: the ``discrete`` integrator's implicit stiffness clamps each
tendon's derivative at 0 (``efm_tk``), so above L1 it uses 2 b (L - L0) instead of the
true k / L0 (measured). Quasi-static equilibria (mj_inverse, zero velocity) are exact.

Damping (OpenSim 4.6 ``Blankevoort1991Ligament``): F_damp = c de/dt * step(e) only when
e > 0 and de/dt > 0, with step the quintic smooth step 10u^3 - 15u^4 + 6u^5 of
u = clip(e / 0.01, 0, 1) and c in N s (per unit strain rate); the total is clipped at 0.
MuJoCo tendon damping ``-(a v + b v|v| + c v^3)`` acts at every length and in both
directions, so it can only approximate it: ``add_blankevoort_ligament(damping=c)`` sets
a = c / L0 on the first tendon (F = c de/dt, also when slack or shortening).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from readysim_mj.errors import ModelError

DEFAULT_TRANSITION_STRAIN = 0.06
LINEAR_SUFFIX = "__lin"
DAMPING_STEP_STRAIN = 0.01  # strain over which OpenSim phases damping in (SimTK Step 0..0.01)

_WRAP_GEOM_TYPES = (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CYLINDER)


@dataclass(frozen=True)
class GeomWrap:
    """A wrapping obstacle in a tendon path: a sphere or cylinder geom, optional side site."""

    geom: str
    sidesite: str = ""


@dataclass(frozen=True)
class BlankevoortParams:
    """Blankevoort parameters of one ligament, as recovered from a compiled model.

    slack_length: L0 [m]; linear_stiffness: k [N per unit strain];
    transition_strain: e_t [-]; damping: c [N s] (0 when the tendon has none).
    """

    name: str
    slack_length: float
    linear_stiffness: float
    transition_strain: float
    damping: float = 0.0


# ----------------------------------------------------------------------------- formula


def ligament_strain(length: ArrayLike, slack_length: ArrayLike) -> np.ndarray:
    """Engineering strain e = L / L0 - 1 (vectorised, broadcasting)."""
    length_a = np.asarray(length, dtype=float)
    l0 = np.asarray(slack_length, dtype=float)
    if np.any(~(l0 > 0)) or not np.all(np.isfinite(l0)):
        raise ModelError(f"slack length must be positive and finite, found {l0!r}")
    return length_a / l0 - 1.0


def _smooth_step(u: np.ndarray) -> np.ndarray:
    """Quintic smooth step 10u^3 - 15u^4 + 6u^5 of u clipped to [0, 1] (SimTK stepUp)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (6.0 * u - 15.0))


def blankevoort_force(
    length: ArrayLike,
    slack_length: ArrayLike,
    k: ArrayLike,
    e_t: ArrayLike = DEFAULT_TRANSITION_STRAIN,
    velocity: ArrayLike | None = None,
    damping: ArrayLike = 0.0,
) -> np.ndarray:
    """Blankevoort 1991 ligament tension [N] (numpy reference, vectorised).

    Spring: 0 (e < 0), k e^2/(2 e_t) (0 <= e <= e_t), k (e - e_t/2) (e > e_t).
    With ``velocity`` (dL/dt, m/s) and ``damping`` c [N s], adds OpenSim's
    c de/dt step(e / 0.01) for e > 0 and de/dt > 0, and clips the total at 0.
    """
    e = ligament_strain(length, slack_length)
    k_a = np.asarray(k, dtype=float)
    et = np.asarray(e_t, dtype=float)
    if np.any(k_a < 0) or not np.all(np.isfinite(k_a)):
        raise ModelError(f"linear stiffness must be >= 0 and finite, found {k_a!r}")
    if np.any(~(et > 0)) or not np.all(np.isfinite(et)):
        raise ModelError(f"transition strain must be positive and finite, found {et!r}")
    toe = k_a * e * e / (2.0 * et)
    lin = k_a * (e - 0.5 * et)
    force = np.where(e < 0.0, 0.0, np.where(e <= et, toe, lin))
    if velocity is None:
        return np.asarray(force, dtype=float)
    c = np.asarray(damping, dtype=float)
    if np.any(c < 0) or not np.all(np.isfinite(c)):
        raise ModelError(f"damping coefficient must be >= 0 and finite, found {c!r}")
    rate = np.asarray(velocity, dtype=float) / np.asarray(slack_length, dtype=float)
    damp = np.where((e > 0.0) & (rate > 0.0), c * rate * _smooth_step(e / DAMPING_STEP_STRAIN), 0.0)
    return np.maximum(force + damp, 0.0)


def pair_coefficients(
    slack_length: float, linear_stiffness: float, transition_strain: float
) -> tuple[float, float]:
    """(b, L1): quadratic coefficient k / (2 e_t L0^2) [N/m^2] and L1 = L0 (1 + e_t) [m]."""
    l0, k, et = _check_params(slack_length, linear_stiffness, transition_strain)
    return k / (2.0 * et * l0 * l0), l0 * (1.0 + et)


def _check_params(l0: float, k: float, et: float, name: str = "") -> tuple[float, float, float]:
    where = f"ligament {name!r}: " if name else ""
    try:
        l0, k, et = float(l0), float(k), float(et)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{where}parameters must be numbers, found {exc}") from None
    if not (math.isfinite(l0) and l0 > 0):
        raise ModelError(f"{where}slack_length must be positive and finite, found {l0}")
    if not (math.isfinite(k) and k >= 0):
        raise ModelError(f"{where}linear_stiffness must be >= 0 and finite, found {k}")
    if not (math.isfinite(et) and et > 0):
        raise ModelError(f"{where}transition_strain must be positive and finite, found {et}")
    return l0, k, et


# ----------------------------------------------------------------------------- building


def _add_path(tendon: mujoco.MjsTendon, path: Sequence[str | GeomWrap]) -> None:
    for item in path:
        if isinstance(item, GeomWrap):
            tendon.wrap_geom(item.geom, item.sidesite)
        else:
            tendon.wrap_site(item)


def _check_path(spec: mujoco.MjSpec, name: str, path: Sequence[str | GeomWrap]) -> None:
    where = f"ligament {name!r}"
    items = list(path)
    n_sites = sum(not isinstance(p, GeomWrap) for p in items)
    if n_sites < 2:
        raise ModelError(f"{where}: path needs at least 2 sites, found {n_sites}")
    if isinstance(items[0], GeomWrap) or isinstance(items[-1], GeomWrap):
        raise ModelError(f"{where}: path must start and end with a site, found {items!r}")
    for i, item in enumerate(items):
        if isinstance(item, GeomWrap):
            if isinstance(items[i + 1], GeomWrap):
                raise ModelError(
                    f"{where}: wrap geoms {item.geom!r} and {items[i + 1].geom!r} are adjacent; "
                    "expected a site between them"
                )
            geom = spec.geom(item.geom)
            if geom is None:
                raise ModelError(f"{where}: wrap geom {item.geom!r} not found in the spec")
            if geom.type not in _WRAP_GEOM_TYPES:
                raise ModelError(
                    f"{where}: wrap geom {item.geom!r} is {geom.type.name}, "
                    "expected a sphere or a cylinder"
                )
            if item.sidesite and spec.site(item.sidesite) is None:
                raise ModelError(f"{where}: side site {item.sidesite!r} not found in the spec")
        elif not isinstance(item, str):
            raise ModelError(f"{where}: path entry {item!r} is neither a site name nor GeomWrap")
        elif spec.site(item) is None:
            raise ModelError(f"{where}: site {item!r} not found in the spec")


def add_blankevoort_ligament(
    spec: mujoco.MjSpec,
    name: str,
    sites: Sequence[str | GeomWrap],
    slack_length: float,
    linear_stiffness: float,
    transition_strain: float = DEFAULT_TRANSITION_STRAIN,
    *,
    damping: float = 0.0,
    width: float | None = None,
    rgba: Sequence[float] | None = None,
) -> list[str]:
    """Add one ligament bundle as the tendon pair ``name`` and ``name + LINEAR_SUFFIX``.

    ``sites`` is the spatial path in order: site names, with ``GeomWrap`` entries
    between two sites for wrapping obstacles. ``damping`` c [N s] sets MuJoCo tendon
    damping c / L0 on the first tendon (an approximation, see the module docstring).
    Returns the names of the created tendons.
    """
    l0, k, et = _check_params(slack_length, linear_stiffness, transition_strain, name)
    if not isinstance(name, str) or not name:
        raise ModelError(f"ligament name must be a non-empty string, found {name!r}")
    c = float(damping)
    if not (math.isfinite(c) and c >= 0):
        raise ModelError(f"ligament {name!r}: damping must be >= 0 and finite, found {c}")
    names = [name, name + LINEAR_SUFFIX]
    for tname in names:
        if spec.tendon(tname) is not None:
            raise ModelError(f"ligament {name!r}: a tendon named {tname!r} already exists")
    _check_path(spec, name, sites)
    b, l1 = pair_coefficients(l0, k, et)
    for tname, coef, upper, damp in ((names[0], b, l0, c / l0), (names[1], -b, l1, 0.0)):
        tendon = spec.add_tendon(name=tname)
        _add_path(tendon, sites)
        tendon.stiffness = [0.0, coef, 0.0]
        tendon.springlength = [0.0, upper]
        tendon.damping = [damp, 0.0, 0.0]
        tendon.springyield = 0.0
        if width is not None:
            tendon.width = float(width)
        if rgba is not None:
            tendon.rgba = [float(v) for v in rgba]
    return names


def set_slack_length(spec: mujoco.MjSpec, ligament: dict, slack_length: float) -> None:
    """Give one bundle the slack length ``slack_length`` [m], its linear stiffness and
    transition strain kept: its metadata entry ``ligament`` (edited in place) and its tendon
    pair in ``spec`` (the pair's coefficient and upper edge, :func:`pair_coefficients`, and the
    first tendon's damping c / L0). A tendon the spec lacks is skipped."""
    l_old = float(ligament["slack_length"])
    l0, k, et = _check_params(slack_length, ligament["linear_stiffness"],
                              ligament["transition_strain"], str(ligament.get("name", "")))
    b, l1 = pair_coefficients(l0, k, et)
    tendons = ligament.get("tendons") or [ligament["name"]]
    for i, (tname, coef, upper) in enumerate(zip(tendons, (b, -b), (l0, l1), strict=False)):
        t = spec.tendon(tname)
        if t is None:
            continue
        t.stiffness = [0.0, coef, 0.0]
        t.springlength = [0.0, upper]
        if i == 0 and t.damping[0] != 0.0:
            t.damping = [float(t.damping[0]) * l_old / l0, 0.0, 0.0]
    ligament["slack_length"] = l0


# ----------------------------------------------------------------------------- reading


def _tendon_ids(model: mujoco.MjModel, names: Sequence[str] | np.ndarray) -> np.ndarray:
    if isinstance(names, np.ndarray) and np.issubdtype(names.dtype, np.integer):
        ids_a = names.reshape(-1)
        if np.any((ids_a < 0) | (ids_a >= model.ntendon)):
            raise ModelError(f"tendon ids must be in [0, {model.ntendon}), found {ids_a!r}")
        return ids_a
    if isinstance(names, str):
        raise ModelError(f"expected a list of names, found the string {names!r}")
    ids = []
    for n in names:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, n)
        if i < 0:
            raise ModelError(f"tendon {n!r} not found in the model")
        ids.append(i)
    return np.asarray(ids, dtype=int)


def _spring_bounds(model: mujoco.MjModel, data: mujoco.MjData, ids: np.ndarray) -> np.ndarray:
    """Deadband [lo, hi] per tendon, from mjData.plastic when the spring is plastic."""
    bounds = np.array(model.tendon_lengthspring[ids], dtype=float)
    adr = model.tendon_plasticadr[ids]
    for row in np.flatnonzero(adr >= 0):
        bounds[row] = data.plastic[adr[row] : adr[row] + 2]
    return bounds


def tendon_spring_forces(
    model: mujoco.MjModel, data: mujoco.MjData, names: Sequence[str] | np.ndarray
) -> np.ndarray:
    """Tension [N] of each named tendon's spring: +(a x + b x^2 + c x^3), as MuJoCo applies it.

    Uses the compiled coefficients (tendon_stiffness, tendon_stiffnesspoly), the deadband
    and data.ten_length (needs mj_fwd_position / mj_forward first); 0 if springs are disabled.
    """
    ids = _tendon_ids(model, names)
    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_SPRING:
        return np.zeros(len(ids))
    length = np.asarray(data.ten_length[ids], dtype=float)
    lo, hi = _spring_bounds(model, data, ids).T
    x = np.where(length > hi, length - hi, np.where(length < lo, length - lo, 0.0))
    a = model.tendon_stiffness[ids]
    b, c = model.tendon_stiffnesspoly[ids].T
    return x * (a + x * (b + x * c))


def tendon_damper_forces(
    model: mujoco.MjModel, data: mujoco.MjData, names: Sequence[str] | np.ndarray
) -> np.ndarray:
    """Tension [N] of each named tendon's damper: +(a v + b v|v| + c v^3), v = ten_velocity."""
    ids = _tendon_ids(model, names)
    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_DAMPER:
        return np.zeros(len(ids))
    v = np.asarray(data.ten_velocity[ids], dtype=float)
    a = model.tendon_damping[ids]
    b, c = model.tendon_dampingpoly[ids].T
    return v * (a + b * np.abs(v) + c * v * v)


def ligament_tendon_ids(model: mujoco.MjModel, names: Sequence[str]) -> np.ndarray:
    """Tendon ids (n, 2) of each ligament's pair; pass them instead of names in hot loops."""
    if isinstance(names, str):
        raise ModelError(f"expected a list of ligament names, found the string {names!r}")
    pairs = []
    for n in names:
        pairs += [n, n + LINEAR_SUFFIX]
    return _tendon_ids(model, pairs).reshape(-1, 2)


def _pair_ids(model: mujoco.MjModel, names: Sequence[str] | np.ndarray) -> np.ndarray:
    if isinstance(names, np.ndarray) and np.issubdtype(names.dtype, np.integer):
        if names.ndim != 2 or names.shape[1] != 2:
            raise ModelError(f"ligament tendon ids must have shape (n, 2), found {names.shape}")
        return _tendon_ids(model, names)
    return ligament_tendon_ids(model, names).reshape(-1)


def ligament_forces(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    names: Sequence[str] | np.ndarray,
    *,
    include_damping: bool = False,
) -> np.ndarray:
    """Tension [N] MuJoCo applies for each ligament (sum over its tendon pair).

    ``names``: ligament names, or the (n, 2) ids from ``ligament_tendon_ids`` (faster).
    The generalized force is qfrc_spring = -J^T F (J = tendon Jacobian, ``tendon_jacobian``).
    With ``include_damping`` the tendon damper force (qfrc_damper part) is added.
    """
    ids = _pair_ids(model, names)
    f = tendon_spring_forces(model, data, ids)
    if include_damping:
        f = f + tendon_damper_forces(model, data, ids)
    return f.reshape(-1, 2).sum(axis=1)


def ligament_lengths(
    model: mujoco.MjModel, data: mujoco.MjData, names: Sequence[str] | np.ndarray
) -> np.ndarray:
    """Path length [m] of each ligament (its first tendon; both share the path)."""
    return np.asarray(data.ten_length[_pair_ids(model, names).reshape(-1, 2)[:, 0]], dtype=float)


def tendon_jacobian(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Dense tendon Jacobian dL/dqvel, shape (ntendon, nv), from the sparse data.ten_J."""
    dense = np.zeros((model.ntendon, model.nv))
    if model.ntendon and model.nv:
        mujoco.mju_sparse2dense(
            dense, data.ten_J, model.ten_J_rownnz, model.ten_J_rowadr, model.ten_J_colind
        )
    return dense


def ligament_params(model: mujoco.MjModel, name: str) -> BlankevoortParams:
    """Recover (L0, k, e_t, c) of a ligament from the compiled tendon pair.

    L0 = hi_1, e_t = hi_2 / L0 - 1, k = 2 b e_t L0^2, c = damping_1 L0; raises
    ModelError when the pair is not of the form ``add_blankevoort_ligament`` builds.
    """
    i, j = _tendon_ids(model, [name, name + LINEAR_SUFFIX])
    l0 = float(model.tendon_lengthspring[i, 1])
    l1 = float(model.tendon_lengthspring[j, 1])
    b1, c1 = model.tendon_stiffnesspoly[i]
    b2, c2 = model.tendon_stiffnesspoly[j]
    if (
        l0 <= 0
        or l1 <= l0
        or model.tendon_lengthspring[i, 0] != 0
        or model.tendon_lengthspring[j, 0] != 0
        or model.tendon_stiffness[i] != 0
        or model.tendon_stiffness[j] != 0
        or c1 != 0
        or c2 != 0
        or b1 != -b2
        or b1 < 0
    ):
        raise ModelError(f"tendons {name!r}/{name + LINEAR_SUFFIX!r} are not a Blankevoort pair")
    et = l1 / l0 - 1.0
    return BlankevoortParams(
        name=name,
        slack_length=l0,
        linear_stiffness=float(2.0 * b1 * et * l0 * l0),
        transition_strain=et,
        damping=float(model.tendon_damping[i] * l0),
    )


def slack_variant(pkg, names: Sequence[str], factor: float, out_dir) -> object:
    """The package ``pkg`` (a ModelPackage loaded from its folder) with the slack lengths of
    the ligament bundles ``names`` times ``factor`` (< 1 tightens them), saved at ``out_dir``
    and loaded from there, so that worker processes, which load packages from disk, see it.

    The metadata records the change (``ligament_slack``: factor, bundles, and a digest of the
    source package's files); a package already at ``out_dir`` with the same record is loaded,
    not rebuilt. Raises ModelError for an unknown bundle or a factor that is not positive."""
    import copy
    import hashlib
    from pathlib import Path

    from readysim_mj.mjcf.package import (
        MESH_DIR,
        META_FILE,
        MODEL_FILE,
        load_package,
        read_meta,
        write_package,
    )

    f = float(factor)
    if not (math.isfinite(f) and f > 0):
        raise ModelError(f"ligament slack factor must be a positive number, found {factor!r}")
    if pkg.path is None:
        raise ModelError("slack_variant needs a package loaded from a folder (pkg.path is None)")
    src = Path(pkg.path)
    known = {lg["name"] for lg in pkg.meta.get("ligaments", [])}
    chosen = sorted(set(names))
    unknown = [n for n in chosen if n not in known]
    if unknown or not chosen:
        raise ModelError(f"ligament slack variant of {src}: unknown bundles {unknown or 'none given'}; "
                         f"the package has {len(known)} bundles")
    digest = hashlib.sha256()
    for part in (MODEL_FILE, META_FILE):
        digest.update((src / part).read_bytes())
    record = {"factor": f, "ligaments": chosen, "source": str(src), "source_digest": digest.hexdigest()[:24]}
    out = Path(out_dir)
    if (out / META_FILE).is_file() and read_meta(out).get("ligament_slack") == record:
        return load_package(out)
    spec = mujoco.MjSpec.from_file(str(src / MODEL_FILE))
    meta = copy.deepcopy(read_meta(src))
    for lg in meta.get("ligaments", []):
        if lg["name"] in chosen:
            set_slack_length(spec, lg, float(lg["slack_length"]) * f)
    meta["ligament_slack"] = record
    mesh_root = src / MESH_DIR
    meshes = {str(p.relative_to(mesh_root)): p.read_bytes() for p in sorted(mesh_root.rglob("*")) if p.is_file()}
    write_package(spec, meta, out, meshes)
    return load_package(out)
