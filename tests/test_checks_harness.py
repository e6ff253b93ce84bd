"""The validation/benchmark harness: thresholds, JSON document, CLI exit codes."""

from __future__ import annotations

import json
import math

import pytest

from readysim_mj.checks import CheckContext, CheckResult, register, run_check
from readysim_mj.checks.registry import format_report
from readysim_mj.cli import main
from readysim_mj.errors import DataMissingError, ReadySimError


@register("validate", "_unit_pass")
def _unit_pass(ctx: CheckContext) -> CheckResult:
    """A check for the harness tests."""
    return CheckResult(metrics={"err": 0.5, "n": 3, "ok": True}, thresholds={"err": ("<=", 1.0), "n": ("==", 3), "ok": ("==", True)})


@register("validate", "_unit_fail")
def _unit_fail(ctx: CheckContext) -> CheckResult:
    return CheckResult(metrics={"err": 2.0, "nan": math.nan}, thresholds={"err": ("<=", 1.0), "nan": ("<=", 1.0), "absent": (">=", 0)})


@register("bench", "_unit_needs_data")
def _unit_needs_data(ctx: CheckContext) -> CheckResult:
    ctx.require_data()
    return CheckResult(metrics={})


def test_thresholds_judged():
    doc = run_check("validate", "_unit_pass", CheckContext(data_dir=None))
    assert doc["passed"] is True
    assert set(doc) >= {"name", "metrics", "thresholds", "passed", "environment"}
    assert doc["thresholds"]["err"] == {"op": "<=", "value": 1.0}
    assert doc["environment"]["python"]


def test_failing_nan_and_missing_metrics_fail():
    doc = run_check("validate", "_unit_fail", CheckContext(data_dir=None))
    assert doc["passed"] is False
    assert doc["threshold_passed"] == {"err": False, "nan": False, "absent": False}
    assert doc["metrics"]["nan"] is None  # NaN is written as JSON null, not an invalid token
    assert "FAIL" in format_report(doc)


def test_unknown_check_is_clear():
    with pytest.raises(ReadySimError, match="unknown validate check 'nope'"):
        run_check("validate", "nope", CheckContext(data_dir=None))


def test_missing_data_is_clear(tmp_path):
    with pytest.raises(DataMissingError, match="--data"):
        run_check("bench", "_unit_needs_data", CheckContext(data_dir=tmp_path / "absent"))


def test_cli_json_and_exit_codes(tmp_path, capsys):
    out = tmp_path / "r" / "pass.json"
    assert main(["validate", "_unit_pass", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["name"] == "_unit_pass" and doc["passed"] is True
    assert main(["validate", "_unit_fail"]) == 1
    assert main(["bench", "_unit_needs_data", "--data", str(tmp_path / "absent")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "--data" in err and "Traceback" not in err


def test_cli_version_and_list(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert "readysim-mj 0." in capsys.readouterr().out
    assert main(["validate", "list"]) == 0
    assert "io" in capsys.readouterr().out.split()


def test_cli_inspect_missing_file(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "nope.trc")]) == 2
    err = capsys.readouterr().err
    assert "nope.trc" in err and "not found" in err


def test_cli_demo_runs(tmp_path, capsys):
    import json

    assert main(["demo", "-o", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "demo" / "demo_summary.json").read_text())
    assert s["marker_rmse_mm"] < 10.0 and s["so_converged_fraction"] == 1.0
    assert s["report"] in out and s["recording"] in out
    assert (tmp_path / "demo" / "run" / "report.md").is_file()
