"""`validate demo`: `make demo` from a clean copy of the repository in a fresh virtual environment.

Full mode: the repository is cloned (``git clone`` of the repository this package is installed
from, at its HEAD commit: uncommitted changes are not in it) or, with ``--option source=PATH``,
the working tree at PATH is copied (without ``.git``, ``.venv``, caches and earlier demo
output); then ``make demo`` runs there: it creates ``.venv``, installs the package and runs
``readysim-mj demo``. ``demo_wall_s`` is the wall time of the whole ``make demo`` (venv and
install included); ``demo_cpu_s`` the CPU time of its processes. The demo's
``readysim_demo/demo_summary.json`` gives ``marker_rmse_mm`` and ``so_converged_fraction``.

Quick mode: the demo runs in this process (no clone, no venv) into a temporary folder.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from readysim_mj.checks.registry import CheckContext, CheckResult, register
from readysim_mj.errors import ReadySimError

DEMO_DIR = "readysim_demo"
SUMMARY = "demo_summary.json"
COPY_IGNORE = (".git", ".venv", "__pycache__", ".pytest_cache", ".ruff_cache", DEMO_DIR, "*.egg-info",
               "build", "dist", ".hypothesis")
MAKE_TIMEOUT_S = 900


def repository_root() -> Path:
    """The folder holding this package's ``pyproject.toml`` (the repository)."""
    root = Path(__file__).resolve().parents[2]
    if not (root / "pyproject.toml").is_file():
        raise ReadySimError("cannot find the repository of readysim_mj (no pyproject.toml above the package)",
                            root)
    return root


def _base_python() -> str:
    """A Python interpreter outside any virtual environment (the venv's base), for `make`."""
    for cand in (Path(sys.base_prefix) / "bin" / "python3", Path(sys.base_prefix) / "bin" / "python"):
        if cand.is_file():
            return str(cand)
    return shutil.which("python3") or sys.executable


def prepare_tree(dest: Path, source: Path | None) -> str:
    """Put the repository in ``dest``: a copy of the working tree ``source``, or a clone of the
    repository at HEAD. Returns a description."""
    if source is not None:
        if not (source / "Makefile").is_file():
            raise ReadySimError("source= names no repository working tree (no Makefile there)", source)
        shutil.copytree(source, dest, ignore=shutil.ignore_patterns(*COPY_IGNORE), symlinks=True)
        return f"copy of the working tree {source}"
    root = repository_root()
    try:
        out = subprocess.run(["git", "clone", "--quiet", "--no-hardlinks", str(root), str(dest)],
                             capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise ReadySimError(f"git clone failed: {e}", root) from None
    if out.returncode != 0:
        raise ReadySimError(f"git clone failed: {out.stderr.strip()[-500:]}", root)
    head = subprocess.run(["git", "-C", str(dest), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    return f"clone of {root} at HEAD {head} (uncommitted changes are not in it)"


def run_make_demo(tree: Path, timeout_s: float = MAKE_TIMEOUT_S) -> tuple[int, float, float, str]:
    """``make demo`` in ``tree`` with a clean environment: (return code, wall s, CPU s of the
    child processes, last 3000 characters of its output)."""
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    venv_bin = str(Path(sys.prefix) / "bin")
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if p != venv_bin)
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    try:
        out = subprocess.run(["make", "demo", f"PYTHON={_base_python()}"], cwd=tree, env=env, capture_output=True,
                             text=True, timeout=timeout_s)
        rc, text = out.returncode, out.stdout + out.stderr
    except subprocess.TimeoutExpired as e:
        rc, text = 124, f"make demo ran past {timeout_s:g} s: {e}"
    except OSError as e:
        raise ReadySimError(f"cannot run make: {e}", tree) from None
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    return rc, wall, cpu, text[-3000:]


def _metrics_from_summary(summary: dict[str, Any]) -> dict[str, Any]:
    figs = [Path(f) for f in summary.get("figures", [])]
    rep = summary.get("report")
    rrd = summary.get("recording")
    return {
        "marker_rmse_mm": summary.get("marker_rmse_mm"),
        "so_converged_fraction": summary.get("so_converged_fraction"),
        "ik_converged_fraction": summary.get("ik_converged_fraction"),
        "frames": summary.get("frames"),
        "angle_rmse_max_deg": max(summary.get("angle_rmse_deg", {}).values(), default=float("nan")),
        "scale_factor_max_err": max((abs(v - summary.get("subject_scale", 1.0))
                                     for v in summary.get("scale_factors", {}).values()), default=float("nan")),
        "report_written": bool(rep) and Path(rep).is_file(),
        "recording_written": bool(rrd) and Path(rrd).is_file(),
        "figures": sum(1 for f in figs if f.is_file()),
        "demo_run_wall_s": summary.get("wall_s"),
        "demo_run_cpu_s": summary.get("cpu_s"),
        "peak_contact_bw": summary.get("peak_contact_bw"),
        "peak_reserve": summary.get("peak_reserve"),
    }


@register("validate", "demo", "make demo from a clean clone in a fresh venv: wall time, marker RMSE, SO convergence")
def validate_demo(ctx: CheckContext) -> CheckResult:
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="readysim-demo-") as td:
        tmp = Path(td)
        if ctx.quick:
            from readysim_mj.demo import run_demo

            c0 = time.process_time()
            t0 = time.perf_counter()
            rc = run_demo(tmp / DEMO_DIR, quiet=True)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            tail = ""
            notes.append("quick: the demo ran in this process (no clone, no fresh venv); demo_wall_s is its wall time")
        else:
            src = ctx.options.get("source")
            how = prepare_tree(tmp / "repo", Path(src).expanduser().resolve() if src else None)
            notes.append(f"tree: {how}")
            rc, wall, cpu, tail = run_make_demo(tmp / "repo")
            notes.append("demo_wall_s: the whole `make demo` (venv creation, pip install, the demo); "
                         "demo_cpu_s: CPU time of its processes (user + system)")
        summary_path = (tmp / DEMO_DIR if ctx.quick else tmp / "repo" / DEMO_DIR) / SUMMARY
        summary: dict[str, Any] = {}
        if summary_path.is_file():
            summary = json.loads(summary_path.read_text(encoding="utf-8"))
        else:
            notes.append(f"no {SUMMARY} written; output tail: {tail[-1500:]}")
        metrics: dict[str, Any] = {"demo_rc": rc, "demo_wall_s": wall, "demo_cpu_s": cpu}
        metrics.update(_metrics_from_summary(summary))
    if rc != 0 and tail:
        notes.append("make demo output tail: " + tail[-1500:])
    thresholds: dict[str, tuple[str, float]] = {
        "demo_rc": ("==", 0),
        "demo_wall_s": ("<", 300.0),
        "marker_rmse_mm": ("<", 10.0),
        "so_converged_fraction": ("==", 1.0),
        "ik_converged_fraction": ("==", 1.0),
        "report_written": ("==", True),
        "recording_written": ("==", True),
        "figures": (">=", 5),
    }
    return CheckResult(metrics=metrics, thresholds=thresholds, notes=notes)
