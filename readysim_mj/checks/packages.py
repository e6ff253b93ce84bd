"""Converted packages that checks keep between runs, reconverted when what made them changed.

A check converts a model once into a work folder (e.g. ``/tmp/readysim_knee_checks/lenhart2015``)
and reuses it. :func:`converted_package` reuses the folder only while its *fingerprint* matches
the current one, else it converts again. The fingerprint (``FINGERPRINT_FILE`` in the package
folder, JSON) records:

- ``package_format_version``: :data:`readysim_mj.mjcf.package.PACKAGE_VERSION`;
- ``readysim_mj``: :data:`readysim_mj.__version__`;
- ``contact_version``: the contact-geometry algorithm version (``readysim_mj.mjcf.contact._VERSION``);
- ``mujoco``: the MuJoCo version that compiled it;
- ``source_sha256``: SHA-256 of the ``.osim`` file;
- ``options``: every :class:`~readysim_mj.mjcf.build.ConvertOptions` field except ``cache_dir``
  (a cache location changes no result), paths as strings, plus the SHA-256 of ``marker_set``.

A package without a fingerprint (made before this module) counts as current when its
``readysim.json`` agrees on all it records: ``format`` and ``format_version``, the ``mujoco``
version, ``provenance.converter`` (``readysim_mj.mjcf.build``), ``provenance.source_sha256``,
and, per contact mesh, ``cache_key``, which must equal the key the current contact code
computes for that mesh (the key hashes mesh, method, parameters and contact ``_VERSION``, so
a package from older contact code is stale). ``readysim_mj.__version__`` and the convert
options are not in the old metadata and cannot be checked.
Such a package is then *adopted*: the current fingerprint is written beside its files with
``"adopted": true`` (its options and readysim_mj version were assumed, not checked), so a later
version change does reconvert it. Packages from before contact ``_VERSION`` 3 (no
``piece_sag`` in their contact metadata) fail the cache-key test and are reconverted.

Reconversion is atomic: the new package is built in a temporary sibling folder, its fingerprint
written into it, and only then swapped in for the old one (renames on the same file system);
a failed conversion leaves the old package as it was. Concurrent callers on one folder are
serialised by an advisory lock file (POSIX ``flock``; no lock where that is unavailable).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from readysim_mj.errors import DataMissingError, ReadySimError

FINGERPRINT_FILE = "converted_by.json"
_IGNORED_OPTIONS = ("cache_dir",)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _plain(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def fingerprint(osim_path: str | Path, options: Any = None) -> dict[str, Any]:
    """What a conversion of ``osim_path`` with ``options`` (ConvertOptions, default: defaults)
    would be made of; see the module docstring for the fields."""
    import mujoco

    import readysim_mj
    from readysim_mj.mjcf import contact
    from readysim_mj.mjcf.build import ConvertOptions
    from readysim_mj.mjcf.package import PACKAGE_VERSION

    osim_path = Path(osim_path)
    if not osim_path.is_file():
        raise DataMissingError("the model to convert is missing", osim_path)
    opts = options if options is not None else ConvertOptions()
    fields = {f.name: _plain(getattr(opts, f.name)) for f in dataclasses.fields(opts)
              if f.name not in _IGNORED_OPTIONS}
    marker_set = getattr(opts, "marker_set", None)
    if marker_set is not None and Path(marker_set).is_file():
        fields["marker_set_sha256"] = _sha256(Path(marker_set))
    return {
        "package_format_version": PACKAGE_VERSION,
        "readysim_mj": readysim_mj.__version__,
        "contact_version": contact._VERSION,
        "mujoco": mujoco.__version__,
        "source_sha256": _sha256(osim_path),
        "options": fields,
    }


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def _same(recorded: dict[str, Any], current: dict[str, Any]) -> bool:
    return {k: v for k, v in recorded.items() if k != "adopted"} == current


def _contact_keys_current(meta: dict[str, Any]) -> bool:
    """Does every contact mesh's recorded ``cache_key`` equal the key the current contact code
    gives its mesh? The key hashes the mesh, method, parameters and the contact algorithm
    version, so a package built by older contact code fails here."""
    from readysim_mj.io.mesh import read_mesh
    from readysim_mj.mjcf import contact
    from readysim_mj.mjcf.contact_build import CASTING_PATCH_SIZE, TARGET_PATCH_SIZE

    contact_meta = meta.get("contact") or {}
    meshes = contact_meta.get("meshes") if isinstance(contact_meta, dict) else None
    for m in meshes or []:
        try:
            data = read_mesh(m["mesh_file"])
            v, f = contact._check_mesh(data.vertices * _np_array(m["scale_factors"]), data.faces, m["name"])
            keys = {contact._key(v, f, "patches", {**contact._DEFAULTS["patches"], "patch_size": size})
                    for size in (CASTING_PATCH_SIZE, TARGET_PATCH_SIZE)}
        except (ReadySimError, KeyError, TypeError, ValueError, OSError):
            return False
        if m.get("cache_key") not in keys:
            return False
    return True


def _np_array(x: Any):
    import numpy as np

    return np.asarray(x, float)


def _legacy_current(out_dir: Path, current: dict[str, Any]) -> bool:
    """A package without a fingerprint: do the versions its readysim.json records match (format,
    format_version, mujoco, converter, source SHA-256, and each contact mesh's cache key)?"""
    from readysim_mj.mjcf.package import META_FILE, PACKAGE_FORMAT

    meta = _read_json(out_dir / META_FILE)
    if meta is None:
        return False
    prov = meta.get("provenance") if isinstance(meta.get("provenance"), dict) else {}
    return (meta.get("format") == PACKAGE_FORMAT
            and meta.get("format_version") == current["package_format_version"]
            and meta.get("mujoco") == current["mujoco"]
            and prov.get("converter") == "readysim_mj.mjcf.build"
            and prov.get("source_sha256") == current["source_sha256"]
            and _contact_keys_current(meta))


def package_state(out_dir: str | Path, current: dict[str, Any]) -> str:
    """``"current"`` (fingerprint matches), ``"legacy"`` (no fingerprint, readysim.json versions
    match), ``"stale"`` (fingerprint differs, or no fingerprint and the versions differ) or
    ``"absent"`` (no package there)."""
    from readysim_mj.mjcf.package import META_FILE, MODEL_FILE

    out_dir = Path(out_dir)
    if not ((out_dir / META_FILE).is_file() and (out_dir / MODEL_FILE).is_file()):
        return "absent"
    fp_path = out_dir / FINGERPRINT_FILE
    if fp_path.exists():
        recorded = _read_json(fp_path)
        return "current" if recorded is not None and _same(recorded, current) else "stale"
    return "legacy" if _legacy_current(out_dir, current) else "stale"


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(json.dumps(data, indent=1, sort_keys=True) + "\n")
        os.chmod(tmp, 0o644)  # as readysim.json (mkstemp makes 0600)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``.<name>.lock`` beside ``out_dir``."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    lock = out_dir.parent / f".{out_dir.name}.lock"
    try:
        fh = open(lock, "a")  # closed by the with below
    except OSError:  # a read-only work folder: nothing will be written there anyway
        yield
        return
    with fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _swap_in(new: Path, out_dir: Path) -> None:
    """Replace ``out_dir`` by the complete folder ``new`` (same file system): the old folder is
    moved aside first and deleted only once the new one is in place."""
    old = None
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old.{uuid.uuid4().hex[:8]}")
        out_dir.rename(old)
    try:
        new.rename(out_dir)
    except BaseException:
        if old is not None and not out_dir.exists():
            old.rename(out_dir)  # put the previous package back
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def converted_package(osim_path: str | Path, out_dir: str | Path, options: Any = None):
    """The package converted from ``osim_path`` with ``options`` (ConvertOptions) at ``out_dir``:
    loaded as it is when its fingerprint is current (or it is a matching legacy package, then
    adopted), else converted again atomically. Returns the loaded ModelPackage."""
    from readysim_mj.mjcf.build import convert_osim
    from readysim_mj.mjcf.package import load_package

    osim_path, out_dir = Path(osim_path), Path(out_dir)
    current = fingerprint(osim_path, options)
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ReadySimError(f"cannot create the work folder ({e.strerror})", out_dir.parent) from None
    with _locked(out_dir):
        state = package_state(out_dir, current)
        if state == "current":
            return load_package(out_dir)
        if state == "legacy":
            with contextlib.suppress(OSError):  # a read-only folder: reuse without adopting
                _write_json_atomic(out_dir / FINGERPRINT_FILE, {**current, "adopted": True})
            return load_package(out_dir)
        try:
            work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.convert.", dir=out_dir.parent))
        except OSError as e:
            raise ReadySimError(f"cannot convert into the work folder ({e.strerror}); the package "
                                f"there is {state}", out_dir) from None
        try:
            convert_osim(osim_path, work / "pkg", options)
            _write_json_atomic(work / "pkg" / FINGERPRINT_FILE, current)
            _swap_in(work / "pkg", out_dir)
        except OSError as e:
            raise ReadySimError(f"cannot replace the {state} package ({e.strerror or e})", out_dir) from None
        finally:
            shutil.rmtree(work, ignore_errors=True)
        return load_package(out_dir)


def check_package(ctx: Any, osim_path: str | Path, out_dir: str | Path, **options: Any):
    """:func:`converted_package` as the checks use it: ``ConvertOptions(cache_dir=ctx.cache_dir,
    visual_meshes=False, **options)``; a missing ``osim_path`` raises DataMissingError."""
    from readysim_mj.mjcf.build import ConvertOptions

    osim_path = Path(osim_path)
    if not osim_path.is_file():
        raise DataMissingError("this check needs the model file", osim_path)
    opts = ConvertOptions(**{"cache_dir": ctx.cache_dir, "visual_meshes": False, **options})
    return converted_package(osim_path, out_dir, opts)
