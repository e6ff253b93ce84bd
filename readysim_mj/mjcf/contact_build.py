"""Contact meshes of an OpenSim-JAM model as MuJoCo collision geometry and pairs.

Each ``Smith2018ContactMesh`` named by a ``Smith2018ArticularContactForce`` becomes
thin convex prisms over small patches of its articular sheet
(:mod:`readysim_mj.mjcf.contact`); each contact force becomes the MuJoCo pairs
between its two meshes' pieces, so only those cartilage pairs collide. The
meshes' elastic-foundation properties (thickness or back mesh, E, nu) and each mesh's
triangle -> piece map (``face_piece``), piece components and hull sags go to the package metadata
for the knee's contact calibration, which sets solref/solimp per MJCF pair from the two
patches' areas and layer thicknesses; until then the pairs carry a stiff placeholder
stated in the report.
"""

from __future__ import annotations

import numpy as np

from readysim_mj.errors import MissingFileError, ModelError
from readysim_mj.io.osim import euler_xyz_to_matrix
from readysim_mj.mjcf.transforms import compose, mat2quat

# Placeholder soft contact until `knee calibrate` fits the elastic foundation:
# timeconst 5 ms, damping ratio 1; impedance ramps 0.95 -> 0.99 over 1 mm.
DEFAULT_SOLREF = (0.005, 1.0)
DEFAULT_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
# Patch sizes of the target (femur) and casting (tibia, patella) meshes. 3 mm casting patches
# on 4 mm femoral ones cut the per-contact depth error at fixed poses by ~20 %, but calibrated
# on lenhart2015 they fit the elastic foundation worse (TF CoP 4.2 vs 2.5 mm, PF force 0.29 vs
# 0.24) with 1.8x the pairs, so both stay at 4 mm.
TARGET_PATCH_SIZE = 0.004
CASTING_PATCH_SIZE = 0.004


def _mesh_pose(conv, mesh) -> tuple[np.ndarray, np.ndarray]:
    frame = conv.frame_pose(mesh.frame)
    local = (euler_xyz_to_matrix(mesh.orientation), np.asarray(mesh.location, float))
    return compose(frame, local)


def add_contacts(conv) -> None:
    from readysim_mj.io.mesh import read_mesh, resolve_mesh
    from readysim_mj.mjcf.build import geometry_dirs
    from readysim_mj.mjcf.contact import (
        add_contact_geometry,
        add_contact_pair,
        build_contact_geometry,
    )

    osim = conv.osim
    meshes = {m.name: m for m in osim.contact_meshes}
    used = []
    casting = {f.casting_mesh.split("/")[-1] for f in osim.contact_forces}
    for f in osim.contact_forces:
        for ref in (f.target_mesh, f.casting_mesh):
            key = ref.split("/")[-1]
            if key not in meshes:
                raise ModelError(f"contact force {f.name!r} names mesh {ref!r}, which the model lacks", osim.path,
                                 line=f.line)
            if key not in used:
                used.append(key)
    dirs = geometry_dirs(conv)
    geoms: dict[str, list[str]] = {}
    mesh_meta = []
    for key in used:
        m = meshes[key]
        try:
            path = resolve_mesh(m.mesh_file, dirs)
        except MissingFileError as e:
            raise MissingFileError(f"contact mesh {m.name!r}: {e.message}", osim.path, line=m.line) from None
        data = read_mesh(path)
        verts = data.vertices * np.asarray(m.scale_factors, float)
        size = CASTING_PATCH_SIZE if key in casting else TARGET_PATCH_SIZE
        geo = build_contact_geometry(verts, data.faces, m.name, cache_dir=conv.options.cache_dir,
                                     patch_size=size)
        r, t = _mesh_pose(conv, m)
        geoms[key] = add_contact_geometry(conv.spec, conv.body(m.body), geo, pos=t, quat=mat2quat(r))
        conv.note(
            m.name,
            "approximation",
            f"articular sheet as {len(geo.pieces)} convex prisms ({geo.method}, {geo.params}); "
            "depth tracks the true overlap to ~0.1-0.3 mm on lenhart2015's cartilage; the "
            "triangle -> piece map goes to the metadata for the per-pair calibration",
            None,
            None,
        )
        back = None
        if m.mesh_back_file:
            try:
                back = str(resolve_mesh(m.mesh_back_file, dirs))
            except MissingFileError:
                conv.note(m.name, "skipped", f"back mesh {m.mesh_back_file!r} not found: uniform thickness only")
        mesh_meta.append(
            {
                "name": m.name,
                "body": m.body,
                "mesh_file": str(path),
                "mesh_back_file": back,
                "pose_in_body": {"R": r.tolist(), "t": t.tolist()},
                "scale_factors": np.asarray(m.scale_factors, float).tolist(),
                "thickness": m.thickness,
                "use_variable_thickness": m.use_variable_thickness,
                "min_thickness": m.min_thickness,
                "max_thickness": m.max_thickness,
                "elastic_modulus": m.elastic_modulus,
                "poissons_ratio": m.poissons_ratio,
                "geoms": geoms[key],
                "pieces": len(geo.pieces),
                "piece_component": geo.piece_patch.tolist(),
                "face_piece": geo.face_piece.tolist(),
                "piece_sag": None if geo.piece_sag is None else np.asarray(geo.piece_sag).tolist(),
                "cache_key": geo.key,
            }
        )
    pairs = []
    for f in osim.contact_forces:
        a, b = f.target_mesh.split("/")[-1], f.casting_mesh.split("/")[-1]
        names = add_contact_pair(conv.spec, geoms[a], geoms[b], name=f.name, solref=DEFAULT_SOLREF,
                                 solimp=DEFAULT_SOLIMP)
        pairs.append(
            {
                "name": f.name,
                "target": a,
                "casting": b,
                "n_pairs": len(names),
                "solref": list(DEFAULT_SOLREF),
                "solimp": list(DEFAULT_SOLIMP),
                "calibrated": False,
                "elastic_foundation_formulation": f.elastic_foundation_formulation,
                "min_proximity": f.min_proximity,
                "max_proximity": f.max_proximity,
            }
        )
    conv.meta["contact"] = {"meshes": mesh_meta, "pairs": pairs}
