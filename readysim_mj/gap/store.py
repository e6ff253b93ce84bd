"""On-disk measurements and twins (NPZ + JSON, no pickle).

A measurement folder holds ``measurement.json`` (format tag, channel groups with their columns
and units, label names) and ``measurement.npz`` (``time`` (n,) s; per group ``G__values``
(n, C) and ``G__noise`` (C,) in SI units; per label ``label__NAME`` (n,), strings or numbers).
A twin folder is a measurement folder plus ``loads.npz`` (the measured force plates: an
ExternalLoadSet's arrays, N, m, N m, ground or body frames named in ``twin.json``) and
``twin.json`` (package, marker names, train/test rule, seed, noise, and the withheld effects
with their true parameters, which a diagnosis does not read: only scoring does). Any folder
written this way, by a twin or by a user's own measurement, can be diagnosed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from readysim_mj.errors import FormatError, MissingFileError
from readysim_mj.gap.channels import ChannelSet, Measurement

__all__ = ["FORMAT", "save_measurement", "load_measurement", "save_twin", "load_twin"]

FORMAT = "readysim-gap-measurement-1"
TWIN_FORMAT = "readysim-gap-twin-1"


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise MissingFileError("file not found", path)
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"not valid JSON ({exc})", path) from None
    if not isinstance(doc, dict):
        raise FormatError("expected a JSON object at the top level", path)
    return doc


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise MissingFileError("file not found", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise FormatError(f"not a readable NPZ archive without pickled objects ({exc})", path) from None


def save_measurement(meas: Measurement, folder: str | Path) -> Path:
    """Write ``meas`` to ``folder`` (created); returns the folder."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"time": np.asarray(meas.time, float)}
    groups = {}
    for g, cs in meas.channels.items():
        arrays[f"{g}__values"] = np.asarray(cs.values, float)
        arrays[f"{g}__noise"] = np.asarray(cs.noise, float)
        groups[g] = {"columns": list(cs.columns), "units": list(cs.units)}
    for k, v in meas.labels.items():
        a = np.asarray(v)
        arrays[f"label__{k}"] = a.astype(str) if a.dtype.kind in "OU" else a
    np.savez_compressed(out / "measurement.npz", **arrays)
    (out / "measurement.json").write_text(json.dumps(
        {"format": FORMAT, "frames": meas.n, "groups": groups, "labels": list(meas.labels)}, indent=2))
    return out


def load_measurement(folder: str | Path) -> Measurement:
    """Read a folder written by :func:`save_measurement` (FormatError on any inconsistency)."""
    d = Path(folder)
    doc = _read_json(d / "measurement.json")
    if doc.get("format") != FORMAT:
        raise FormatError(f"format {doc.get('format')!r}, expected {FORMAT!r}", d / "measurement.json")
    z = _read_npz(d / "measurement.npz")
    npz = d / "measurement.npz"
    if "time" not in z or z["time"].ndim != 1:
        raise FormatError("no 1-D array 'time'", npz)
    t = z["time"].astype(float)
    n = t.shape[0]
    groups = doc.get("groups")
    if not isinstance(groups, dict):
        raise FormatError("'groups' must be an object {group: {columns, units}}", d / "measurement.json")
    ch = {}
    for g, spec in groups.items():
        try:
            cols, units = tuple(spec["columns"]), tuple(spec["units"])
            vals, noise = z[f"{g}__values"].astype(float), z[f"{g}__noise"].astype(float)
        except (KeyError, TypeError):
            raise FormatError(f"group {g!r}: expected columns/units in the JSON and arrays "
                              f"{g}__values, {g}__noise in the NPZ", npz) from None
        if vals.shape != (n, len(cols)) or noise.shape != (len(cols),) or len(units) != len(cols):
            raise FormatError(f"group {g!r}: values {vals.shape}, noise {noise.shape}, {len(cols)} "
                              f"columns, {len(units)} units; expected ({n}, C), (C,), C, C", npz)
        ch[g] = ChannelSet(g, cols, units, vals, noise)
    labels = {}
    for k in doc.get("labels", []):
        if f"label__{k}" not in z or z[f"label__{k}"].shape != (n,):
            raise FormatError(f"label {k!r}: expected an array label__{k} of {n} frames", npz)
        labels[k] = z[f"label__{k}"]
    return Measurement(time=t, channels=ch, labels=labels)


def _save_loads(loads: Any, path: Path) -> dict[str, Any]:
    np.savez_compressed(path, time=np.asarray(loads.time, float), force=loads.force, point=loads.point,
                        torque=loads.torque)
    return {"names": list(loads.names), "bodies": list(loads.bodies),
            "force_frame": list(loads.force_frame), "point_frame": list(loads.point_frame),
            "has_point": [bool(x) for x in loads.has_point]}


def _load_loads(spec: dict[str, Any], path: Path) -> Any:
    from readysim_mj.so.inputs import ExternalLoadSet

    z = _read_npz(path)
    try:
        k = len(spec["names"])
        out = ExternalLoadSet(time=z["time"], names=tuple(spec["names"]), bodies=tuple(spec["bodies"]),
                              force_frame=tuple(spec["force_frame"]),
                              point_frame=tuple(spec["point_frame"]), force=z["force"],
                              point=z["point"], torque=z["torque"],
                              has_point=tuple(bool(x) for x in spec["has_point"]))
    except (KeyError, TypeError):
        raise FormatError("loads: expected names/bodies/force_frame/point_frame/has_point in "
                          "twin.json and time/force/point/torque in the NPZ", path) from None
    n = out.time.shape[0]
    for nm in ("force", "point", "torque"):
        if getattr(out, nm).shape != (n, k, 3):
            raise FormatError(f"loads {nm}: shape {getattr(out, nm).shape}, expected ({n}, {k}, 3)", path)
    return out


def save_twin(twin: Any, folder: str | Path, package: str = "default",
              specs: list[str] | None = None) -> Path:
    """Write a :class:`readysim_mj.gap.twins.Twin` (its measurement, plates and truth)."""
    from dataclasses import asdict

    out = save_measurement(twin.measurement, folder)
    loads = _save_loads(twin.inputs.loads, out / "loads.npz")
    doc = {"format": TWIN_FORMAT, "package": str(package), "marker_names": list(twin.inputs.marker_names),
           "split_label": "split", "train": "train", "test": "test", "seed": int(twin.seed),
           "noise": asdict(twin.noise), "effect_specs": list(specs or []),
           "truth": {k: np.asarray(v, float).tolist() for k, v in twin.truth.items()}, "loads": loads,
           "truth_meta": getattr(twin, "meta", {}) or {}}
    (out / "twin.json").write_text(json.dumps(doc, indent=2))
    return out


def _package(name: str, base: Path):
    from readysim_mj.mjcf.default_model import load_default
    from readysim_mj.mjcf.package import load_package

    if name in ("", "default"):
        return load_default()
    p = Path(name)
    p = p if p.is_absolute() else (base / p)
    if not (p / "readysim.json").is_file():
        raise MissingFileError("twin's model package not found (expected a package folder)", p)
    return load_package(p)


def load_twin(folder: str | Path, package: Any = None) -> Any:
    """Read a twin folder back as a Twin whose inputs are the baseline model on the saved
    markers and plates (``package``: a ModelPackage overriding the one named in twin.json)."""
    from readysim_mj.gap.pipeline import make_inputs
    from readysim_mj.gap.twins import NoiseSpec, Twin

    d = Path(folder)
    doc = _read_json(d / "twin.json")
    if doc.get("format") != TWIN_FORMAT:
        raise FormatError(f"format {doc.get('format')!r}, expected {TWIN_FORMAT!r}", d / "twin.json")
    meas = load_measurement(d)
    if "marker" not in meas.channels:
        raise FormatError("a twin's measurement needs a 'marker' channel group", d / "measurement.json")
    names = tuple(doc.get("marker_names", []))
    mk = meas.channels["marker"]
    want = tuple(f"{n}.{a}" for n in names for a in "xyz")
    if mk.columns != want:
        raise FormatError("marker columns do not match marker_names (NAME.x, NAME.y, NAME.z each)",
                          d / "measurement.json")
    loads = _load_loads(doc.get("loads", {}), d / "loads.npz")
    pkg = package if package is not None else _package(str(doc.get("package", "default")), d)
    xyz = mk.values.reshape(meas.n, len(names), 3)
    inputs = make_inputs(pkg, meas.time, xyz, loads, names)
    lab = meas.labels.get(doc.get("split_label", "split"))
    if lab is None:
        raise FormatError("no split label (train/test) in the measurement", d / "measurement.npz")
    try:
        noise = NoiseSpec(**doc.get("noise", {}))
    except TypeError:
        raise FormatError("noise: expected marker_mm, kin_deg, kin_mm, force_pct", d / "twin.json") from None
    truth = {k: np.asarray(v, float) for k, v in doc.get("truth", {}).items()}
    return Twin(measurement=meas, inputs=inputs, truth=truth, train=lab == doc.get("train", "train"),
                test=lab == doc.get("test", "test"), seed=int(doc.get("seed", 0)), noise=noise,
                meta=doc.get("truth_meta", {}) if isinstance(doc.get("truth_meta"), dict) else {})
