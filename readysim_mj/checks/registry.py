"""Registry, runner and reporting of named validation and benchmark checks."""

from __future__ import annotations

import importlib
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from readysim_mj.errors import DataMissingError, ReadySimError

KINDS = ("validate", "bench")
OPS: dict[str, Callable[[float, float], bool]] = {
    "<=": lambda a, b: a <= b,
    "<": lambda a, b: a < b,
    ">=": lambda a, b: a >= b,
    ">": lambda a, b: a > b,
    "==": lambda a, b: a == b,
}

# Modules that define checks; imported lazily so `readysim-mj --version` stays fast.
CHECK_MODULES = [
    "readysim_mj.checks.io_checks",
    "readysim_mj.checks.convert_checks",
    "readysim_mj.checks.ik_checks",
    "readysim_mj.checks.inp_checks",
    "readysim_mj.checks.scale_checks",
    "readysim_mj.checks.default_checks",
    "readysim_mj.checks.viz_checks",
    "readysim_mj.checks.so_checks",
    "readysim_mj.checks.parallel_checks",
    "readysim_mj.checks.knee_contact_checks",
    "readysim_mj.checks.knee_checks",
    "readysim_mj.checks.ik_fluoro_checks",
    "readysim_mj.checks.reference_checks",
    "readysim_mj.checks.muscle_checks",
    "readysim_mj.checks.gap_checks",
    "readysim_mj.checks.strength_checks",
    "readysim_mj.checks.chapter3_checks",
    "readysim_mj.checks.so_etibia_checks",
    "readysim_mj.checks.demo_checks",
]


@dataclass
class CheckContext:
    """What a check may use: the data folder (or None) and free-form options."""

    data_dir: Path | None
    options: dict[str, Any] = field(default_factory=dict)
    quick: bool = False  # reduced version (fewer poses/frames/trials), as the tests run

    @property
    def cache_dir(self) -> Path:
        """Where checks keep conversion caches (convex pieces, path fits): --option cache_dir=DIR."""
        import tempfile

        return Path(self.options.get("cache_dir") or Path(tempfile.gettempdir()) / "readysim-mj-cache")

    def require_data(self) -> Path:
        if self.data_dir is None or not self.data_dir.is_dir():
            raise DataMissingError(
                "this check needs the shared data folder (../shared/data beside the "
                "repository); pass --data DIR to point at it"
            )
        return self.data_dir


@dataclass
class CheckResult:
    metrics: dict[str, Any]
    thresholds: dict[str, tuple[str, float]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    tables: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    def judge(self) -> dict[str, bool]:
        out = {}
        for name, (op, value) in self.thresholds.items():
            got = self.metrics.get(name)
            if isinstance(got, bool) or isinstance(value, bool):
                out[name] = got is not None and OPS[op](got, value)
            elif isinstance(got, int | float) and math.isfinite(got):
                out[name] = OPS[op](float(got), float(value))
            else:
                out[name] = False
        return out

    @property
    def passed(self) -> bool:
        return all(self.judge().values())


_REGISTRY: dict[tuple[str, str], tuple[Callable[[CheckContext], CheckResult], str]] = {}


def register(kind: str, name: str, help: str = "") -> Callable:
    """Decorator: register ``fn(ctx) -> CheckResult`` as check ``kind name``."""
    if kind not in KINDS:
        raise ValueError(f"unknown check kind {kind!r}")

    def deco(fn: Callable[[CheckContext], CheckResult]) -> Callable[[CheckContext], CheckResult]:
        doc_lines = (fn.__doc__ or "").strip().splitlines()
        _REGISTRY[(kind, name)] = (fn, help or (doc_lines[0] if doc_lines else ""))
        return fn

    return deco


def _load_all() -> None:
    for mod in CHECK_MODULES:
        importlib.import_module(mod)


def available_checks(kind: str) -> dict[str, str]:
    _load_all()
    return {n: h for (k, n), (_, h) in sorted(_REGISTRY.items()) if k == kind}


def find_data_dir(explicit: str | Path | None = None) -> Path | None:
    """The shared data folder: --data, $READYSIM_DATA, or ../shared/data beside the repository."""
    if explicit is not None:
        return Path(explicit).resolve()
    env = os.environ.get("READYSIM_DATA")
    if env:
        return Path(env).resolve()
    here = Path(__file__).resolve()
    for parent in here.parents:
        cand = parent.parent / "shared" / "data"
        if (parent / "pyproject.toml").exists() and cand.is_dir():
            return cand
    cand = Path.cwd().resolve().parent / "shared" / "data"
    return cand if cand.is_dir() else None


def environment() -> dict[str, Any]:
    env: dict[str, Any] = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    for mod in ("numpy", "scipy", "mujoco", "trimesh", "mink", "opensim"):
        try:
            m = importlib.import_module(mod)
            env[mod] = getattr(m, "__version__", "present")
        except Exception:  # noqa: BLE001 - optional packages may be absent or broken
            env[mod] = None
    from readysim_mj import __version__

    env["readysim_mj"] = __version__
    return env


def _jsonable(x: Any) -> Any:
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def run_check(kind: str, name: str, ctx: CheckContext) -> dict[str, Any]:
    """Run one check and return its JSON document (raises ReadySimError on failure to run)."""
    _load_all()
    key = (kind, name)
    if key not in _REGISTRY:
        known = ", ".join(sorted(n for k, n in _REGISTRY if k == kind)) or "none"
        raise ReadySimError(f"unknown {kind} check {name!r}; known: {known}")
    fn, _ = _REGISTRY[key]
    t0 = time.perf_counter()
    result = fn(ctx)
    wall = time.perf_counter() - t0
    verdicts = result.judge()
    return _jsonable(
        {
            "name": name,
            "kind": kind,
            "metrics": result.metrics,
            "thresholds": {k: {"op": op, "value": v} for k, (op, v) in result.thresholds.items()},
            "threshold_passed": verdicts,
            "passed": all(verdicts.values()),
            "quick": ctx.quick,
            "wall_s": wall,
            "notes": result.notes,
            "tables": result.tables,
            "environment": environment(),
        }
    )


def format_report(doc: dict[str, Any]) -> str:
    """A plain-text table of a check's metrics, thresholds and verdicts."""
    lines = [f"{doc['kind']} {doc['name']}" + (" (quick)" if doc.get("quick") else "")]
    rows = []
    for k, v in doc["metrics"].items():
        if isinstance(v, float):
            vs = f"{v:.6g}"
        elif isinstance(v, list | dict):
            vs = json.dumps(v)[:60]
        else:
            vs = str(v)
        th = doc["thresholds"].get(k)
        ts = f"{th['op']} {th['value']}" if th else ""
        ok = doc["threshold_passed"].get(k)
        vd = "" if ok is None else ("ok" if ok else "FAIL")
        rows.append((k, vs, ts, vd))
    w0 = max([len(r[0]) for r in rows] + [6])
    w1 = max([len(r[1]) for r in rows] + [5])
    w2 = max([len(r[2]) for r in rows] + [9])
    lines.append(f"  {'metric':<{w0}}  {'value':>{w1}}  {'threshold':<{w2}}  verdict")
    for r in rows:
        lines.append(f"  {r[0]:<{w0}}  {r[1]:>{w1}}  {r[2]:<{w2}}  {r[3]}")
    for title, table in doc.get("tables", {}).items():
        if not table:
            continue
        lines.append(f"  -- {title}")
        cols = list(table[0].keys())
        lines.append("  " + " | ".join(cols))
        for row in table[:200]:
            cells = []
            for c in cols:
                v = row.get(c)
                cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
            lines.append("  " + " | ".join(cells))
    for n in doc.get("notes", []):
        lines.append(f"  note: {n}")
    lines.append(f"  passed: {doc['passed']}  ({doc['wall_s']:.2f} s)")
    return "\n".join(lines)
