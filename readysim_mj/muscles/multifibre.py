"""Multi-fibre muscles: one muscle split into parallel units (chapter 3's vasti, Table 3.1).

The dissertation represents vastus medialis by 3 units (VMi, VMm, VMs) and vastus lateralis by
2 (VLi, VLs) "to better represent force generation over the entire excursion of the joint"
(3.3.3, after Klein Horsman et al. 2007), with their own optimal fibre length and force
(Table 3.1, L290-303). The text gives no unit attachments, so here every unit keeps the
parent's path (same sites and wrap objects); what the split changes is the force-length
relation: unit u gets

- F0_u = F0 * F_u / sum(F)          (Table 3.1's forces as fractions of the parent's),
- l_opt_u = l_opt * l_u / mean_F(l) (Table 3.1's optimal fibre lengths relative to their
  force-weighted mean),
- l_ts_u such that l_opt_u cos(pennation) + l_ts_u = l_opt cos(pennation) + l_ts (every unit
  reaches its optimal fibre length at the parent's optimal musculotendon length),

so the units sum to the parent's F0 at the parent's optimal length while units with longer
fibres keep producing force further out (a wider active range). The MuJoCo muscle actuator of
the parent is copied per unit with its force scaled by the same fraction (refit with
``readysim-mj muscles fit`` afterwards). Unit names: ``<prefix>_<unit>_<side>`` (e.g.
``vasmed_i_r``), which the dynamometer protocol groups with the parent's group.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from readysim_mj.errors import ModelError

__all__ = ["FibreUnit", "table31_units", "split_muscles", "vasti_multifibre"]

_TABLE31 = {"vasmed": ("vastus_medialis", ("i", "m", "s")), "vaslat": ("vastus_lateralis", ("i", "s"))}


@dataclass(frozen=True)
class FibreUnit:
    """One unit of a split muscle: suffix (its name part), force_fraction of the parent's F0,
    lopt_ratio: its optimal fibre length over the parent's; source: where the numbers come from."""

    suffix: str
    force_fraction: float
    lopt_ratio: float
    source: str = ""


def table31_units(prefix: str, model: str = "S1") -> tuple[FibreUnit, ...]:
    """The units of ``prefix`` ("vasmed" or "vaslat") from Table 3.1 (records
    ``ch3.table3_1.<model>.<muscle>_<unit>.F0`` / ``.Lopt``)."""
    from readysim_mj.reference import get

    if prefix not in _TABLE31:
        raise ModelError(f"Table 3.1 splits only {sorted(_TABLE31)}, found {prefix!r}")
    if model not in ("S1", "S2"):
        raise ModelError(f"model must be 'S1' or 'S2', found {model!r}")
    muscle, units = _TABLE31[prefix]
    f = np.array([float(get(f"ch3.table3_1.{model}.{muscle}_{u}.F0").value) for u in units])
    lo = np.array([float(get(f"ch3.table3_1.{model}.{muscle}_{u}.Lopt").value) for u in units])
    mean_l = float(f @ lo / f.sum())
    r = get(f"ch3.table3_1.{model}.{muscle}_{units[0]}.F0")
    src = f"{r.source} (L{r.line}), model {model}"
    return tuple(FibreUnit(u, float(fi / f.sum()), float(li / mean_l), src) for u, fi, li in zip(units, f, lo, strict=True))


def _unit_name(parent: str, suffix: str) -> str:
    m = re.match(r"^(?P<base>.+?)_(?P<side>[rl])$", parent)
    return f"{m.group('base')}_{suffix}_{m.group('side')}" if m else f"{parent}_{suffix}"


def _copy_path(src, dst) -> None:
    for w in src.path:
        t = w.type
        if t == mujoco.mjtWrap.mjWRAP_SITE:
            dst.wrap_site(w.target.name)
        elif t in (mujoco.mjtWrap.mjWRAP_SPHERE, mujoco.mjtWrap.mjWRAP_CYLINDER):
            dst.wrap_geom(w.target.name, w.sidesite.name if w.sidesite is not None else "")
        elif t == mujoco.mjtWrap.mjWRAP_PULLEY:
            dst.wrap_pulley(w.divisor)
        elif t == mujoco.mjtWrap.mjWRAP_JOINT:
            dst.wrap_joint(w.target.name, w.coef)
        else:
            raise ModelError(f"tendon {src.name!r}: path element of type {t} cannot be copied")


def split_muscles(pkg, splits: Mapping[str, Sequence[FibreUnit]]):
    """A new ModelPackage (in memory, ``path=None``) with each muscle of ``splits`` replaced by
    its units (see the module docstring); the original package is unchanged."""
    from readysim_mj.mjcf.package import ModelPackage

    spec = pkg.spec.copy()
    meta = copy.deepcopy(pkg.meta)
    entries = {m["name"]: m for m in meta.get("muscles", [])}
    new_entries = []
    replaced = {}
    for name, units in splits.items():
        if name not in entries:
            raise ModelError(f"cannot split {name!r}: the package has no such muscle", pkg.path)
        units = tuple(units)
        if len(units) < 2:
            raise ModelError(f"splitting {name!r} needs at least two units, found {len(units)}")
        frac = np.array([u.force_fraction for u in units], float)
        if np.any(frac <= 0) or abs(frac.sum() - 1.0) > 1e-6 or any(u.lopt_ratio <= 0 for u in units):
            raise ModelError(f"units of {name!r}: force fractions must be positive and sum to 1 and "
                             f"lopt ratios positive, found {[(u.force_fraction, u.lopt_ratio) for u in units]}")
        e = entries[name]
        ten = spec.tendon(e.get("tendon", name))
        act = spec.actuator(e.get("actuator", name)) if e.get("actuator") else None
        if ten is None:
            raise ModelError(f"muscle {name!r}: no tendon {e.get('tendon', name)!r} in the model", pkg.path)
        pen = float(e.get("pennation_angle_at_optimal", 0.0))
        lopt, lts = float(e["optimal_fiber_length"]), float(e["tendon_slack_length"])
        lmt_opt = lopt * np.cos(pen) + lts
        units_meta = []
        for u in units:
            un = _unit_name(name, u.suffix)
            t = spec.add_tendon(name=un)
            _copy_path(ten, t)
            t.rgba, t.width = ten.rgba, ten.width
            if act is not None:
                a = spec.add_actuator(name=un, target=un)
                a.trntype = mujoco.mjtTrn.mjTRN_TENDON
                for attr in ("dyntype", "gaintype", "biastype", "dynprm", "gainprm", "biasprm", "lengthrange",
                             "ctrlrange", "ctrllimited", "actlimited", "actrange", "forcerange", "forcelimited",
                             "gear"):
                    setattr(a, attr, copy.copy(getattr(act, attr)))
                for prm in (a.gainprm, a.biasprm):
                    if a.gaintype == mujoco.mjtGain.mjGAIN_MUSCLE and prm[2] > 0:
                        prm[2] *= u.force_fraction  # the muscle's force; negative = a scale, kept
            lo = lopt * u.lopt_ratio
            ue = {**copy.deepcopy(e), "name": un, "tendon": un, "actuator": un if act is not None else None,
                  "max_isometric_force": float(e["max_isometric_force"]) * u.force_fraction,
                  "optimal_fiber_length": lo, "tendon_slack_length": float(lmt_opt - lo * np.cos(pen)),
                  "multifibre": {"parent": name, "unit": u.suffix, "force_fraction": u.force_fraction,
                                 "lopt_ratio": u.lopt_ratio, "source": u.source}}
            if ue["tendon_slack_length"] <= 0:
                raise ModelError(f"unit {un!r}: its tendon slack length would be {ue['tendon_slack_length']:.4f} m "
                                 "(<= 0); expected a shorter lopt ratio")
            units_meta.append(ue)
        if act is not None:
            spec.delete(act)
        spec.delete(ten)
        replaced[name] = units_meta
    for m in meta.get("muscles", []):
        new_entries.extend(replaced.get(m["name"], [m]))
    meta["muscles"] = new_entries
    meta.setdefault("report", []).append({"item": "multifibre", "detail": {
        n: [u["name"] for u in us] for n, us in replaced.items()},
        "note": "units share the parent's path (the dissertation gives no unit attachments)"})
    try:
        model = spec.compile()
    except Exception as err:  # mujoco raises ValueError with its message
        raise ModelError(f"the split model does not compile: {err}", pkg.path) from None
    return ModelPackage(path=None, model=model, spec=spec, meta=meta)


def vasti_multifibre(pkg, side: str = "r", model: str = "S1"):
    """vastus medialis as 3 and vastus lateralis as 2 units (Table 3.1 of ``model``)."""
    splits = {f"vasmed_{side}": table31_units("vasmed", model), f"vaslat_{side}": table31_units("vaslat", model)}
    names = {m["name"] for m in pkg.meta.get("muscles", [])}
    missing = [n for n in splits if n not in names]
    if missing:
        raise ModelError(f"the package has no {missing} (lenhart2015/gait2392-style names expected)", pkg.path)
    return split_muscles(pkg, splits)
