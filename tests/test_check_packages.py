"""checks.packages: converted check packages are reused only while their fingerprint matches."""

from __future__ import annotations

import importlib
import json
import shutil
from pathlib import Path

import pytest

from readysim_mj.checks import packages
from readysim_mj.checks.packages import (
    FINGERPRINT_FILE,
    check_package,
    converted_package,
    fingerprint,
    package_state,
)
from readysim_mj.checks.registry import CheckContext
from readysim_mj.errors import DataMissingError
from readysim_mj.mjcf.build import ConvertOptions

build = importlib.import_module("readysim_mj.mjcf.build")  # the module (mjcf also exports a build())

MODEL = "opensim_gait10dof18musc/gait10dof18musc.osim"


@pytest.fixture(scope="module")
def made(shared_data, tmp_path_factory) -> Path:
    """One conversion of the small gait10dof18musc model, copied by each test."""
    out = tmp_path_factory.mktemp("made") / "g10"
    converted_package(shared_data / MODEL, out, ConvertOptions(visual_meshes=False))
    return out


@pytest.fixture
def pkg_dir(made, tmp_path) -> Path:
    dest = tmp_path / "work" / "g10"
    shutil.copytree(made, dest)
    return dest


def _no_convert(monkeypatch) -> None:
    def boom(*a, **k):
        raise AssertionError("converted although the package is current")

    monkeypatch.setattr(build, "convert_osim", boom)


def _count_convert(monkeypatch) -> list[Path]:
    calls: list[Path] = []
    real = build.convert_osim

    def counting(src, out, opts=None):
        calls.append(Path(out))
        return real(src, out, opts)

    monkeypatch.setattr(build, "convert_osim", counting)
    return calls


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and not p.name.endswith(".lock"))


def test_fresh_conversion_records_fingerprint(shared_data, made):
    fp = json.loads((made / FINGERPRINT_FILE).read_text())
    cur = fingerprint(shared_data / MODEL, ConvertOptions(visual_meshes=False))
    assert fp == cur
    assert fp["options"]["visual_meshes"] is False
    assert "cache_dir" not in fp["options"]
    assert {"package_format_version", "readysim_mj", "contact_version", "mujoco", "source_sha256"} <= set(fp)
    assert _leftovers(made.parent) == []


def test_current_package_is_reused(shared_data, pkg_dir, monkeypatch):
    _no_convert(monkeypatch)
    mtime = (pkg_dir / "model.xml").stat().st_mtime_ns
    # a different cache folder changes no result: still current
    pkg = converted_package(shared_data / MODEL, pkg_dir,
                            ConvertOptions(visual_meshes=False, cache_dir=pkg_dir.parent / "elsewhere"))
    assert pkg.path == pkg_dir
    assert pkg.model.nbody > 1
    assert (pkg_dir / "model.xml").stat().st_mtime_ns == mtime


@pytest.mark.parametrize("change", ["contact_version", "file", "options"])
def test_stale_package_is_reconverted(shared_data, pkg_dir, monkeypatch, change):
    opts = ConvertOptions(visual_meshes=False)
    if change == "contact_version":
        from readysim_mj.mjcf import contact

        monkeypatch.setattr(contact, "_VERSION", contact._VERSION + 1)
    elif change == "file":
        fp = json.loads((pkg_dir / FINGERPRINT_FILE).read_text())
        fp["package_format_version"] = 0
        (pkg_dir / FINGERPRINT_FILE).write_text(json.dumps(fp))
    else:
        opts = ConvertOptions(visual_meshes=False, muscles=False)
    before = (pkg_dir / FINGERPRINT_FILE).read_text()
    assert package_state(pkg_dir, fingerprint(shared_data / MODEL, opts)) == "stale"
    calls = _count_convert(monkeypatch)
    pkg = converted_package(shared_data / MODEL, pkg_dir, opts)
    assert len(calls) == 1 and calls[0] != pkg_dir  # converted elsewhere, then swapped in
    assert pkg.path == pkg_dir
    after = json.loads((pkg_dir / FINGERPRINT_FILE).read_text())
    assert after == fingerprint(shared_data / MODEL, opts) and json.dumps(after) != before
    if change == "options":
        assert pkg.model.nu < converted_package(shared_data / MODEL, pkg_dir.parent / "m",
                                                ConvertOptions(visual_meshes=False)).model.nu
    assert _leftovers(pkg_dir.parent) == []
    # and now it is current: no further conversion
    _no_convert(monkeypatch)
    converted_package(shared_data / MODEL, pkg_dir, opts)


def test_legacy_package_with_matching_meta_is_adopted(shared_data, pkg_dir, monkeypatch):
    (pkg_dir / FINGERPRINT_FILE).unlink()
    opts = ConvertOptions(visual_meshes=False)
    cur = fingerprint(shared_data / MODEL, opts)
    assert package_state(pkg_dir, cur) == "legacy"
    _no_convert(monkeypatch)
    mtime = (pkg_dir / "model.xml").stat().st_mtime_ns
    converted_package(shared_data / MODEL, pkg_dir, opts)
    assert (pkg_dir / "model.xml").stat().st_mtime_ns == mtime
    adopted = json.loads((pkg_dir / FINGERPRINT_FILE).read_text())
    assert adopted.pop("adopted") is True and adopted == cur
    assert package_state(pkg_dir, cur) == "current"


def test_legacy_package_with_other_versions_is_reconverted(shared_data, pkg_dir, monkeypatch):
    (pkg_dir / FINGERPRINT_FILE).unlink()
    meta_path = pkg_dir / "readysim.json"
    meta = json.loads(meta_path.read_text())
    meta["mujoco"] = "0.0.1"
    meta_path.write_text(json.dumps(meta))
    opts = ConvertOptions(visual_meshes=False)
    assert package_state(pkg_dir, fingerprint(shared_data / MODEL, opts)) == "stale"
    calls = _count_convert(monkeypatch)
    pkg = converted_package(shared_data / MODEL, pkg_dir, opts)
    assert len(calls) == 1
    assert pkg.meta["mujoco"] != "0.0.1"
    assert "adopted" not in json.loads((pkg_dir / FINGERPRINT_FILE).read_text())


def test_failed_reconversion_keeps_the_old_package(shared_data, pkg_dir, monkeypatch):
    from readysim_mj.errors import ModelError
    from readysim_mj.mjcf import contact

    monkeypatch.setattr(contact, "_VERSION", contact._VERSION + 1)
    before = {p.name: p.read_bytes() for p in pkg_dir.iterdir() if p.is_file()}

    def fails(src, out, opts=None):
        Path(out).mkdir(parents=True)
        (Path(out) / "model.xml").write_text("half")
        raise ModelError("conversion failed half way")

    monkeypatch.setattr(build, "convert_osim", fails)
    with pytest.raises(ModelError, match="half way"):
        converted_package(shared_data / MODEL, pkg_dir, ConvertOptions(visual_meshes=False))
    assert {p.name: p.read_bytes() for p in pkg_dir.iterdir() if p.is_file()} == before
    assert _leftovers(pkg_dir.parent) == []


def test_absent_package_and_missing_source(tmp_path):
    assert package_state(tmp_path / "none", {}) == "absent"
    with pytest.raises(DataMissingError, match="nope.osim"):
        check_package(CheckContext(tmp_path), tmp_path / "nope.osim", tmp_path / "out")


def test_check_modules_use_the_shared_helper(tmp_path, monkeypatch):
    """Every check that caches a conversion goes through check_package, into its work folder."""
    from readysim_mj.checks import (
        gap_checks,
        ik_fluoro_checks,
        knee_checks,
        so_checks,
        strength_checks,
    )

    data = tmp_path / "data"
    for rel in ("lenhart2015/lenhart2015.osim", "grand_challenge_DM/DM.osim"):
        (data / rel).parent.mkdir(parents=True, exist_ok=True)
        (data / rel).write_text("<OpenSimDocument/>")
    seen: list[tuple[Path, Path]] = []

    def fake(ctx, src, out, **kw):
        seen.append((Path(src), Path(out)))
        return "pkg"

    monkeypatch.setattr(packages, "check_package", fake)
    ctx = CheckContext(data, {"work_dir": str(tmp_path / "w"), "model": "lenhart2015"})
    assert knee_checks._package(ctx, "lenhart2015") == "pkg"
    assert ik_fluoro_checks._package(ctx, "DM") == "pkg"
    assert gap_checks._real_package(ctx, "dm_package", "DM", "/unused") == "pkg"
    assert strength_checks._package(ctx) == ("pkg", "lenhart2015")
    assert so_checks._converted(ctx, "lenhart2015", "lenhart2015") == "pkg"
    w = tmp_path / "w"
    assert seen == [
        (data / "lenhart2015/lenhart2015.osim", w / "lenhart2015"),
        (data / "grand_challenge_DM/DM.osim", w / "DM"),
        (data / "grand_challenge_DM/DM.osim", w / "DM"),
        (data / "lenhart2015/lenhart2015.osim", w / "lenhart2015"),
        (data / "lenhart2015/lenhart2015.osim", w / "lenhart2015"),
    ]


def test_concurrent_callers_convert_once(shared_data, tmp_path, monkeypatch):
    import threading

    calls = _count_convert(monkeypatch)
    out = tmp_path / "g10"
    got: list = []
    threads = [threading.Thread(target=lambda: got.append(
        converted_package(shared_data / MODEL, out, ConvertOptions(visual_meshes=False)).path))
        for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == [out, out]
    assert len(calls) == 1
    assert _leftovers(tmp_path) == []


def test_legacy_rule_checks_contact_cache_keys(shared_data, pkg_dir, tmp_path, monkeypatch):
    """Without a fingerprint, each contact mesh's recorded cache_key must be what the current
    contact code computes for that mesh: an older contact algorithm version makes it stale."""
    from readysim_mj.io.mesh import read_mesh
    from readysim_mj.mjcf import contact
    from tests.test_viz import _cube_stl

    stl = tmp_path / "cube.stl"
    stl.write_bytes(_cube_stl())
    data = read_mesh(stl)
    key = contact.build_contact_geometry(data.vertices, data.faces, "cube", patch_size=0.004).key
    (pkg_dir / FINGERPRINT_FILE).unlink()
    meta_path = pkg_dir / "readysim.json"
    meta = json.loads(meta_path.read_text())
    meta["contact"] = {"meshes": [{"name": "cube", "mesh_file": str(stl), "scale_factors": [1, 1, 1],
                                   "cache_key": key}], "pairs": []}
    meta_path.write_text(json.dumps(meta))
    cur = fingerprint(shared_data / MODEL, ConvertOptions(visual_meshes=False))
    assert package_state(pkg_dir, cur) == "legacy"
    monkeypatch.setattr(contact, "_VERSION", contact._VERSION - 1)  # the key now differs
    assert package_state(pkg_dir, {**cur, "contact_version": contact._VERSION}) == "stale"
    monkeypatch.undo()
    meta["contact"]["meshes"][0]["mesh_file"] = str(tmp_path / "gone.stl")
    meta_path.write_text(json.dumps(meta))
    assert package_state(pkg_dir, cur) == "stale"
