"""Table-level runs: diagnoses whose model runs were made beforehand (one per model choice).

Where a stage is too slow to rerun inside a fit (a knee settled frame by frame, a 6-DOF IK
per knee mode, an SO of a whole trial), each candidate model choice is run once and the
diagnosis works on the resulting channel tables. :class:`TableInputs` holds the baseline
prediction (channel groups, (n, C) each), per-frame covariates and the effects switched on so
far; :func:`table_runner` (the ``runner`` of :func:`readysim_mj.gap.attribution.diagnose`)
returns the prediction with them applied, in order. Effect builders:

- :func:`switch_effect`: a model choice without parameters; its precomputed prediction enters
  as the change from the baseline (so two switches add their changes);
- :func:`offset_effect`: a constant per column (e.g. a registration of two frames);
- :func:`covariate_effect`: per column, p_c x(frame) for a covariate x (e.g. a soft-tissue
  artefact growing with knee flexion);
- :func:`gain_effect`: per column, multiplied by (1 + g_c) (e.g. a force scale);
- :func:`linear_effect`: D(frame) p added, D (n, C, k) a design of the k parameters (e.g. a
  compressive force per condyle that also adds to the total).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from readysim_mj.errors import ModelError
from readysim_mj.gap.channels import ChannelSet
from readysim_mj.gap.effects import Effect, Param

__all__ = ["TableInputs", "TableOutput", "table_runner", "switch_effect", "offset_effect",
           "covariate_effect", "gain_effect", "linear_effect"]

Edit = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]


@dataclass(frozen=True, eq=False)
class TableInputs:
    """base: baseline prediction {group: ChannelSet (noise NaN)}; covariates: {name: (n,)};
    edits: functions {group: values} -> {group: values} applied in order."""

    base: Mapping[str, ChannelSet]
    covariates: Mapping[str, np.ndarray] = field(default_factory=dict)
    edits: tuple[Edit, ...] = ()

    def with_edit(self, edit: Edit) -> TableInputs:
        return dataclasses.replace(self, edits=(*self.edits, edit))


@dataclass(frozen=True, eq=False)
class TableOutput:
    channels: dict[str, ChannelSet]


def table_runner(inp: TableInputs, start: Any = None, reuse: Any = None) -> TableOutput:
    """The prediction of ``inp``: the baseline with its edits applied."""
    vals = {g: cs.values.copy() for g, cs in inp.base.items()}
    for e in inp.edits:
        vals = e(vals)
    return TableOutput({g: dataclasses.replace(cs, values=vals[g]) for g, cs in inp.base.items()})


def _cols(base: Mapping[str, ChannelSet], group: str, columns: Sequence[str] | None) -> list[int]:
    if group not in base:
        raise ModelError(f"no channel group {group!r} in the baseline (has {', '.join(base)})")
    cs = base[group]
    cols = list(cs.columns) if columns is None else list(columns)
    missing = [c for c in cols if c not in cs.columns]
    if missing:
        raise ModelError(f"group {group!r} has no columns {missing}")
    return [cs.columns.index(c) for c in cols]


def _effect(name: str, family: str, description: str, params: tuple[Param, ...],
            channels: tuple[str, ...], apply: Callable) -> Effect:
    off = np.array([p.off for p in params])
    return Effect(name, family, description, params, channels, "table", apply,
                  lambda m: off + float(m) if len(off) else off)


def switch_effect(name: str, family: str, description: str, base: Mapping[str, ChannelSet],
                  values: Mapping[str, np.ndarray]) -> Effect:
    """A parameter-free model choice whose prediction is ``values`` {group: (n, C)} (NaN kept
    as the baseline's value)."""
    delta = {}
    for g, v in values.items():
        b = base[g].values
        v = np.asarray(v, float)
        if v.shape != b.shape:
            raise ModelError(f"effect {name!r}: group {g!r} values {v.shape}, expected {b.shape}")
        delta[g] = np.where(np.isfinite(v) & np.isfinite(b), v - b, 0.0)

    def edit(vals: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {g: (v + delta[g] if g in delta else v) for g, v in vals.items()}

    chans = tuple(f"{g}:*" for g in values)
    return _effect(name, family, description, (), chans, lambda inp, p: inp.with_edit(edit))


def offset_effect(name: str, family: str, description: str, base: Mapping[str, ChannelSet],
                  group: str, bounds: Sequence[float], columns: Sequence[str] | None = None,
                  unit: str = "-") -> Effect:
    """A constant added per column; ``bounds[j]`` the half-range of column j's offset."""
    idx = _cols(base, group, columns)
    names = [base[group].columns[i] for i in idx]
    params = tuple(Param(f"{c}", -float(b), float(b), 0.0, unit) for c, b in zip(names, bounds, strict=True))

    def apply(inp: TableInputs, p: np.ndarray) -> TableInputs:
        p = np.asarray(p, float)

        def edit(vals):
            v = vals[group].copy()
            v[:, idx] += p[None, :]
            return {**vals, group: v}
        return inp.with_edit(edit)

    return _effect(name, family, description, params, tuple(f"{group}:{c}" for c in names), apply)


def covariate_effect(name: str, family: str, description: str, base: Mapping[str, ChannelSet],
                     group: str, covariate: str, bounds: Sequence[float],
                     columns: Sequence[str] | None = None, unit: str = "-") -> Effect:
    """p_c * covariate(frame) added per column (the covariate from TableInputs.covariates)."""
    idx = _cols(base, group, columns)
    names = [base[group].columns[i] for i in idx]
    params = tuple(Param(f"{c}", -float(b), float(b), 0.0, unit) for c, b in zip(names, bounds, strict=True))

    def apply(inp: TableInputs, p: np.ndarray) -> TableInputs:
        if covariate not in inp.covariates:
            raise ModelError(f"effect {name!r} needs the covariate {covariate!r}")
        x = np.asarray(inp.covariates[covariate], float)
        p = np.asarray(p, float)

        def edit(vals):
            v = vals[group].copy()
            v[:, idx] += x[:, None] * p[None, :]
            return {**vals, group: v}
        return inp.with_edit(edit)

    return _effect(name, family, description, params, tuple(f"{group}:{c}" for c in names), apply)


def gain_effect(name: str, family: str, description: str, base: Mapping[str, ChannelSet],
                group: str, bounds: tuple[float, float], columns: Sequence[str] | None = None,
                shared: bool = True) -> Effect:
    """Columns multiplied by (1 + g): one g for all (``shared``) or one per column."""
    idx = _cols(base, group, columns)
    names = [base[group].columns[i] for i in idx]
    lo, hi = bounds
    params = ((Param("scale", lo, hi, 0.0),) if shared else
              tuple(Param(c, lo, hi, 0.0) for c in names))

    def apply(inp: TableInputs, p: np.ndarray) -> TableInputs:
        g = np.full(len(idx), float(p[0])) if shared else np.asarray(p, float)

        def edit(vals):
            v = vals[group].copy()
            v[:, idx] *= 1.0 + g[None, :]
            return {**vals, group: v}
        return inp.with_edit(edit)

    return _effect(name, family, description, params, tuple(f"{group}:{c}" for c in names), apply)


def linear_effect(name: str, family: str, description: str, base: Mapping[str, ChannelSet],
                  group: str, design: np.ndarray, params: tuple[Param, ...],
                  channels: tuple[str, ...] | None = None) -> Effect:
    """values[group] += design @ p, ``design`` (n, C, k) over the group's C columns."""
    d = np.asarray(design, float)
    cs = base[group]
    if d.shape != (cs.values.shape[0], len(cs.columns), len(params)):
        raise ModelError(f"effect {name!r}: design {d.shape}, expected "
                         f"({cs.values.shape[0]}, {len(cs.columns)}, {len(params)})")

    def apply(inp: TableInputs, p: np.ndarray) -> TableInputs:
        p = np.asarray(p, float)

        def edit(vals):
            return {**vals, group: vals[group] + d @ p}
        return inp.with_edit(edit)

    return _effect(name, family, description, params, channels or tuple(cs.ids()), apply)
