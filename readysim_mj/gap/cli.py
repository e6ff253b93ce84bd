"""CLI verbs ``readysim-mj gap twin`` and ``readysim-mj gap diagnose`` (arguments in readysim_mj.cli).

``gap twin --effect NAME=MAGNITUDE [...] --seed S -o DIR`` writes the twin's "measured" data
(:mod:`readysim_mj.gap.store`) to DIR, and with ``--diagnose`` also diagnoses it into
DIR/diagnosis. ``gap diagnose DIR -o REPORT`` diagnoses any saved twin with the baseline
model named in it (or ``--package``) and, when the twin carries its truth, scores the
diagnosis against it (``twin_score.json``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["cli_gap_twin", "cli_gap_diagnose"]


def _pkg(name: str | None):
    from readysim_mj.mjcf.default_model import load_default
    from readysim_mj.mjcf.package import load_package

    return load_default() if name in (None, "", "default") else load_package(Path(name))


def cli_gap_twin(args: argparse.Namespace) -> int:
    """Build a withheld-effect twin and write it (optionally diagnose it too)."""
    from readysim_mj.gap.store import save_twin
    from readysim_mj.gap.twins import NoiseSpec, make_twin, parse_effect_spec

    pkg = _pkg(args.package)
    specs = list(args.effect or [])
    effects = parse_effect_spec(specs)
    noise = NoiseSpec(marker_mm=args.marker_mm, kin_deg=args.kin_deg, kin_mm=args.kin_mm,
                      force_pct=args.force_pct)
    twin = make_twin(pkg, effects, noise=noise, seed=args.seed,
                     frames_per_cycle=int(getattr(args, "frames_per_cycle", 40)),
                     truth_contact=str(getattr(args, "truth_contact", "ef")))
    pkg_name = "default" if args.package in (None, "", "default") else str(Path(args.package).resolve())
    out = save_twin(twin, Path(args.out), package=pkg_name, specs=specs)
    print(f"twin with {', '.join(effects) or 'nothing'} withheld (seed {args.seed}, "
          f"{twin.measurement.n} frames) written to {out}")
    if getattr(args, "diagnose", False):
        ns = argparse.Namespace(twin=str(out), package=None, effects=None, workers=1,
                                out=str(out / "diagnosis"))
        return cli_gap_diagnose(ns)
    return 0


def cli_gap_diagnose(args: argparse.Namespace) -> int:
    """Diagnose a saved twin with the baseline model; write the report (and the twin score)."""
    from readysim_mj.gap.attribution import diagnose
    from readysim_mj.gap.report import _jsonable, summary_sentences, write_report
    from readysim_mj.gap.store import load_twin
    from readysim_mj.gap.twins import score_twin

    pkg = _pkg(args.package) if args.package else None
    twin = load_twin(Path(args.twin), package=pkg)
    names = [s.strip() for s in args.effects.split(",") if s.strip()] if args.effects else None
    diag = diagnose(twin.inputs, twin.measurement, twin.train, twin.test, names,
                    workers=int(getattr(args, "workers", 1) or 1))
    paths = write_report(diag, twin.measurement, Path(args.out))
    print("diagnosis with the baseline model:")
    for line in summary_sentences(diag):
        print("  " + line)
    # a null twin is scored too (false positive or not)
    score = score_twin(twin, diag)
    p = Path(args.out) / "twin_score.json"
    p.write_text(json.dumps(_jsonable(score), indent=2))
    paths["score"] = p
    print(f"against the withheld truth ({'+'.join(sorted(twin.truth)) or 'nothing'}): "
          f"top {score['top']}, shrink {score['shrink']:.2f}"
          + (f", parameter error {score['param_rel_err']:.3f}" if "param_rel_err" in score else ""))
    for p in paths.values():
        print(f"wrote {p}")
    return 0
