"""Abaqus .inp reader and writer: keywords on small texts, geometry, errors, round trips."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from readysim_mj.errors import FormatError, MissingFileError, ModelError, UnitsError
from readysim_mj.io.abaqus_inp import (
    cartilage_layers,
    elset_ids,
    ligaments,
    node_coordinates,
    nset_ids,
    read_inp,
    surface_triangles,
    write_inp,
)


def _inp(tmp_path: Path, text: str, name: str = "model.inp") -> Path:
    p = tmp_path / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text.lstrip("\n"))
    return p


def _volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


PLATE = """
*HEADING
plate and spring
** a comment line
*Node, nset=All
1, 0., 0., 0.
2, 1., 0., 0.
3, 1., 1., 0.
4, 0., 1., 0.
5, 0.5, 0.5, 2.
6, 0.0, 0.0, 3.
*element, type=r3d4, elset=Plate
1, 1, 2, 3, 4
*Element, TYPE=SPRINGA, ELSET=Lig1
2, 4, 6
*Rigid Body, Ref Node=5, Elset=plate
*Spring, elset=LIG1, nonlinear

0., -1.
0., 0.
10., 0.5
40., 1.0
"""


# ---------------------------------------------------------------- keywords ----------


def test_keywords_case_comments_heading_and_nodes(tmp_path):
    m = read_inp(_inp(tmp_path, PLATE))
    assert m.heading == "plate and spring"
    assert m.units == "m"
    assert m.node_ids.tolist() == [1, 2, 3, 4, 5, 6]
    np.testing.assert_array_equal(m.nodes[4], [0.5, 0.5, 2.0])
    assert nset_ids(m, "all").tolist() == [1, 2, 3, 4, 5, 6]
    assert m.nsets["ALL"].name == "All"
    assert [e.type for e in m.elements] == ["R3D4", "SPRINGA"]
    assert m.elements[0].elset == "Plate" and m.elements[0].line == 11
    assert m.unsupported == ()
    assert m.files == (str((tmp_path / "model.inp").resolve()),)


def test_rigid_body_quad_split_and_spring_ligament(tmp_path):
    m = read_inp(_inp(tmp_path, PLATE))
    (b,) = m.rigid_bodies
    assert b.name == "Plate" and b.ref_node == 5
    np.testing.assert_array_equal(b.ref_point, [0.5, 0.5, 2.0])
    assert b.element_ids.tolist() == [1]
    assert b.node_ids.tolist() == [1, 2, 3, 4, 5]
    v, f = surface_triangles(m, "plate")
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]
    (lig,) = ligaments(m)
    assert lig.name == "Lig1" and lig.element_type == "SPRINGA"
    assert (lig.node_a, lig.node_b) == (4, 6)
    assert lig.body_a == "Plate" and lig.body_b is None
    np.testing.assert_array_equal(lig.points, [[0, 1, 0], [0, 0, 3]])
    np.testing.assert_array_equal(lig.table_displacement, [-1.0, 0.0, 0.5, 1.0])
    np.testing.assert_array_equal(lig.table_force, [0.0, 0.0, 10.0, 40.0])
    assert lig.stiffness is None


def test_element_continuation_lines_and_2d_nodes(tmp_path):
    nodes = "\n".join(
        f"{i + 1}, {x}, {y}, {z}"
        for i, (x, y, z) in enumerate(
            [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
        )
    )
    text = f"""
*NODE
{nodes}
9, 2.0, 3.0
10, 4.0, 5.0, 6.0,
*ELEMENT, TYPE=C3D8, ELSET=B
1, 1, 2, 3, 4,
5, 6, 7, 8
"""
    m = read_inp(_inp(tmp_path, text))
    np.testing.assert_array_equal(node_coordinates(m, [9, 10]), [[2, 3, 0], [4, 5, 6]])
    assert m.elements[0].nodes.tolist() == [[1, 2, 3, 4, 5, 6, 7, 8]]
    v, f = surface_triangles(m, "B")
    assert f.shape == (12, 3)
    assert _volume(v, f) == pytest.approx(1.0)


def test_sets_generate_and_references(tmp_path):
    text = """
*NODE
1, 0, 0, 0
2, 1, 0, 0
3, 1, 1, 0
4, 0, 1, 0
5, 2, 0, 0
6, 2, 1, 0
*ELEMENT, TYPE=S3, ELSET=ALLTRI
1, 1, 2, 3
2, 1, 3, 4
3, 2, 5, 6
4, 2, 6, 3
*NSET, NSET=ODD, GENERATE
1, 5, 2
*NSET, NSET=MORE
ODD, 2, 6
*ELSET, ELSET=FIRST, generate
1, 2
*ELSET, ELSET=LAST
4, FIRST
*NSET, NSET=FROMEL, ELSET=LAST
"""
    m = read_inp(_inp(tmp_path, text))
    assert nset_ids(m, "odd").tolist() == [1, 3, 5]
    assert nset_ids(m, "more").tolist() == [1, 2, 3, 5, 6]
    assert elset_ids(m, "first").tolist() == [1, 2]
    assert elset_ids(m, "LAST").tolist() == [1, 2, 4]
    assert nset_ids(m, "fromel").tolist() == [1, 2, 3, 4, 6]
    v, f = surface_triangles(m, "first")
    assert f.shape == (2, 3) and v.shape == (4, 3)
    with pytest.raises(ModelError):
        elset_ids(m, "nope")


def test_surfaces_element_faces_and_nodes(tmp_path):
    text = """
*NODE
1, 0, 0, 0
2, 1, 0, 0
3, 1, 1, 0
4, 0, 1, 0
5, 0, 0, 1
6, 1, 0, 1
7, 1, 1, 1
8, 0, 1, 1
11, 0, 0, 5
12, 1, 0, 5
13, 0, 1, 5
*ELEMENT, TYPE=C3D8R, ELSET=CUBE
1, 1, 2, 3, 4, 5, 6, 7, 8
*ELEMENT, TYPE=R3D3, ELSET=CAP
2, 11, 12, 13
*SURFACE, TYPE=ELEMENT, NAME=TOP
CUBE, S2
*SURFACE, NAME=BOTTOM
1, S1
*SURFACE, NAME=CAPNEG
CAP, SNEG
*SURFACE, NAME=ALLFREE
CUBE,
*SURFACE, TYPE=NODE, NAME=NODES
11
CUBE_NODES_DO_NOT_EXIST_YET_SO_USE_LABEL_ONLY_NOT
"""
    with pytest.raises(FormatError, match="node set"):
        read_inp(_inp(tmp_path, text))
    text = text.replace("CUBE_NODES_DO_NOT_EXIST_YET_SO_USE_LABEL_ONLY_NOT\n", "12, 0.5\n")
    m = read_inp(_inp(tmp_path, text))
    v, f = surface_triangles(m, "top")
    assert f.shape == (2, 3)
    np.testing.assert_allclose(v[:, 2], 1.0)
    n = np.cross(v[f[0, 1]] - v[f[0, 0]], v[f[0, 2]] - v[f[0, 0]])
    assert n[2] > 0  # outward (+z) on the top face
    v, f = surface_triangles(m, "BOTTOM")
    n = np.cross(v[f[0, 1]] - v[f[0, 0]], v[f[0, 2]] - v[f[0, 0]])
    np.testing.assert_allclose(v[:, 2], 0.0)
    assert n[2] < 0
    v, f = surface_triangles(m, "capneg")
    n = np.cross(v[f[0, 1]] - v[f[0, 0]], v[f[0, 2]] - v[f[0, 0]])
    assert n[2] < 0  # R3D3 11-12-13 points +z; SNEG flips it
    v, f = surface_triangles(m, "allfree")
    assert f.shape == (12, 3) and _volume(v, f) == pytest.approx(1.0)
    assert m.surfaces["NODES"].type == "NODE"
    assert m.surfaces["NODES"].node_ids.tolist() == [11, 12]
    with pytest.raises(ModelError, match="TYPE=NODE"):
        surface_triangles(m, "nodes")
    bad = text + "*SURFACE, NAME=WRONG\nCAP, S3\n"
    m = read_inp(_inp(tmp_path, bad))
    with pytest.raises(ModelError, match=r"model\.inp, line 28: .*solid face to R3D3"):
        surface_triangles(m, "wrong")


def test_outer_surface_of_2x2x1_c3d8_block(tmp_path):
    nx, ny, nz = 3, 3, 2  # nodes per direction: a 2 x 2 x 1 block of unit hexahedra

    def nid(i, j, k):
        return 1 + i + nx * (j + ny * k)

    lines = ["*NODE"]
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                lines.append(f"{nid(i, j, k)}, {i}.0, {j}.0, {k}.0")
    lines.append("*ELEMENT, TYPE=C3D8, ELSET=BLOCK")
    e = 1
    for j in range(2):
        for i in range(2):
            c = [nid(i, j, 0), nid(i + 1, j, 0), nid(i + 1, j + 1, 0), nid(i, j + 1, 0)]
            c += [nid(i, j, 1), nid(i + 1, j, 1), nid(i + 1, j + 1, 1), nid(i, j + 1, 1)]
            lines.append(f"{e}, " + ", ".join(map(str, c)))
            e += 1
    m = read_inp(_inp(tmp_path, "\n".join(lines) + "\n"))
    v, f = surface_triangles(m, "block")
    # 24 element faces, 4 interior faces shared by two elements -> 16 outer quads
    assert f.shape == (32, 3)
    assert v.shape == (18, 3)  # every node is on the surface
    assert _volume(v, f) == pytest.approx(4.0)  # outward orientation: V = 2 x 2 x 1
    # each boundary plane holds the right number of triangles
    centroid = v[f].mean(axis=1)
    assert np.sum(np.isclose(centroid[:, 2], 0.0)) == 8
    assert np.sum(np.isclose(centroid[:, 2], 1.0)) == 8
    assert np.sum(np.isclose(centroid[:, 0], 0.0)) == 4
    assert np.sum(np.isclose(centroid[:, 1], 2.0)) == 4


def test_outer_surface_of_wedges_and_tets(tmp_path):
    text = """
*NODE
1, 0, 0, 0
2, 1, 0, 0
3, 1, 1, 0
4, 0, 1, 0
5, 0, 0, 1
6, 1, 0, 1
7, 1, 1, 1
8, 0, 1, 1
*ELEMENT, TYPE=C3D6, ELSET=WEDGES
1, 1, 2, 3, 5, 6, 7
2, 1, 3, 4, 5, 7, 8
*ELEMENT, TYPE=C3D4, ELSET=TET
3, 1, 2, 4, 5
"""
    m = read_inp(_inp(tmp_path, text))
    v, f = surface_triangles(m, "wedges")
    # the two wedges make a unit cube: 2 + 2 cap triangles, 4 side quads -> 8, shared diagonal face gone
    assert f.shape == (12, 3)
    assert _volume(v, f) == pytest.approx(1.0)
    v, f = surface_triangles(m, "tet")
    assert f.shape == (4, 3)
    assert _volume(v, f) == pytest.approx(1.0 / 6.0)


def test_connector_ligament_material_sections_masses(tmp_path):
    text = """
*NODE
1, 0, 0, 0
2, 0, 0, 0.04
3, 0, 0, 0.1
4, 1, 0, 0
5, 0, 1, 0
*ELEMENT, TYPE=S3, ELSET=CART
1, 1, 4, 5
*ELEMENT, TYPE=CONN3D2, ELSET=ACL
2, 2, 3
*ELEMENT, TYPE=MASS, ELSET=M
3, 3
*ELEMENT, TYPE=ROTARYI, ELSET=J
4, 3
*NSET, NSET=TOPN
3
*RIGID BODY, REF NODE=3, PIN NSET=TOPN
*MASS, ELSET=M
2.5
*ROTARY INERTIA, ELSET=J
0.1, 0.2, 0.3
*CONNECTOR SECTION, ELSET=ACL, BEHAVIOR=ACLB
Axial
*CONNECTOR BEHAVIOR, NAME=AclB
*CONNECTOR ELASTICITY, NONLINEAR, COMPONENT=1
0.0, 0.0
100.0, 0.002
300.0, 0.004
*MATERIAL, NAME=Cartilage
*ELASTIC
5.0e6, 0.45
*DENSITY
1000.
*SHELL SECTION, ELSET=CART, MATERIAL=CARTILAGE
0.003, 5
*SOLID SECTION, ELSET=CART, MATERIAL=cartilage
"""
    m = read_inp(_inp(tmp_path, text))
    (lig,) = ligaments(m)
    assert lig.name == "ACL" and lig.element_type == "CONN3D2"
    np.testing.assert_array_equal(lig.table_displacement, [0.0, 0.002, 0.004])
    np.testing.assert_array_equal(lig.table_force, [0.0, 100.0, 300.0])
    assert lig.body_a is None and lig.body_b == "TOPN"
    mat = m.materials["CARTILAGE"]
    assert (mat.E, mat.nu, mat.density) == (5.0e6, 0.45, 1000.0)
    shell, solid = m.sections
    assert (shell.kind, shell.elset, shell.material, shell.thickness) == (
        "SHELL",
        "CART",
        "Cartilage",
        0.003,
    )
    assert solid.kind == "SOLID" and solid.thickness is None
    (b,) = m.rigid_bodies
    assert b.mass == 2.5
    np.testing.assert_array_equal(b.inertia, [0.1, 0.2, 0.3, 0, 0, 0])
    assert [x.kind for x in m.masses] == ["MASS", "ROTARY INERTIA"]


def test_linear_spring_and_spring2_dofs(tmp_path):
    text = """
*NODE
1, 0, 0, 0
2, 0, 0, 1
*ELEMENT, TYPE=SPRINGA, ELSET=S
1, 1, 2
*ELEMENT, TYPE=SPRING2, ELSET=S2
2, 1, 2
*SPRING, ELSET=S

2000.
*SPRING, ELSET=S2
1, 1
50.
"""
    m = read_inp(_inp(tmp_path, text), units="mm")
    (lig,) = ligaments(m)
    assert lig.stiffness == pytest.approx(2.0e6)  # N/mm -> N/m
    assert lig.table_force.size == 0
    assert m.springs[1].dofs == (1, 1)
    np.testing.assert_allclose(m.nodes[1], [0, 0, 1e-3])


def test_unsupported_keywords_are_listed(tmp_path):
    text = (
        PLATE
        + """
*BOUNDARY
5, 1, 6
*MATERIAL, NAME=X
*HYPERELASTIC, NEO HOOKE
1.0, 0.0
*ELASTIC
1.0e6, 0.3
*Step, name=Load
*Static
*End Step
"""
    )
    m = read_inp(_inp(tmp_path, text))
    kws = [(u.keyword, u.line) for u in m.unsupported]
    assert ("BOUNDARY", 23) in kws
    assert ("HYPERELASTIC", 26) in kws
    assert ("STEP", 30) in kws and ("STATIC", 31) in kws and ("END STEP", 32) in kws
    assert m.materials["X"].E == 1.0e6  # *ELASTIC after an unknown material option still counts


def test_include_relative_subfolder_and_data_only_include(tmp_path):
    _inp(tmp_path, "1, 0., 0., 0.\n2, 1., 0., 0.\n3, 0., 1., 0.\n", "mesh/nodes.inp")
    _inp(
        tmp_path,
        "*ELEMENT, TYPE=R3D3, ELSET=T\n1, 1, 2, 3\n*INCLUDE, INPUT=../more/rb.inp\n",
        "mesh/elems.inp",
    )
    _inp(tmp_path, "*NODE\n10, 0., 0., 1.\n*RIGID BODY, REF NODE=10, ELSET=T\n", "more/rb.inp")
    main = _inp(
        tmp_path,
        "*NODE\n*INCLUDE, INPUT=mesh/nodes.inp\n4, 5., 5., 5.\n*include, input=mesh/elems.inp\n",
    )
    m = read_inp(main)
    assert m.node_ids.tolist() == [1, 2, 3, 4, 10]
    assert m.rigid_bodies[0].ref_node == 10
    assert len(m.files) == 4
    # an error inside an included file names that file, its line and the include chain
    _inp(tmp_path, "*NODE\n10, 0., 0., 1.\n*RIGID BODY, REF NODE=10, ELSET=NOPE\n", "more/rb.inp")
    with pytest.raises(FormatError) as ei:
        read_inp(main)
    msg = str(ei.value)
    assert "rb.inp, line 3" in msg and "NOPE" in msg
    assert "included from" in msg and "elems.inp line 3" in msg and "model.inp line 4" in msg


def test_instances_translation_rotation_and_prefixed_names(tmp_path):
    text = """
*HEADING
parts
*PART, NAME=Bone
*NODE
1, 0., 0., 0.
2, 1., 0., 0.
3, 0., 1., 0.
4, 0., 0., 1.
*ELEMENT, TYPE=R3D3, ELSET=Skin
1, 1, 2, 3
*NSET, NSET=Ref
4
*RIGID BODY, REF NODE=Ref, ELSET=Skin
*END PART
*ASSEMBLY, NAME=A
*INSTANCE, NAME=Femur-1, PART=Bone
10., 0., 0.
*END INSTANCE
*INSTANCE, NAME=Tibia-1, PART=BONE
0., 0., 0.
0., 0., 0., 0., 0., 1., 90.
*END INSTANCE
*ELEMENT, TYPE=SPRINGA, ELSET=Lig
1, Femur-1.2, Tibia-1.2
*NSET, NSET=Ends
Femur-1.2, Tibia-1.2
*NSET, NSET=Tib, INSTANCE=Tibia-1
1, 2
*END ASSEMBLY
*SPRING, ELSET=Lig, NONLINEAR

0., 0.
5., 0.01
"""
    m = read_inp(_inp(tmp_path, text))
    assert [i.name for i in m.instances] == ["Femur-1", "Tibia-1"]
    fem, tib = m.instances
    assert (fem.node_offset, tib.node_offset) == (0, 4)
    np.testing.assert_allclose(node_coordinates(m, [1, 2]), [[10, 0, 0], [11, 0, 0]])
    np.testing.assert_allclose(
        node_coordinates(m, [5, 6, 7]), [[0, 0, 0], [0, 1, 0], [-1, 0, 0]], atol=1e-15
    )
    assert sorted(m.elsets) == ["FEMUR-1.SKIN", "LIG", "TIBIA-1.SKIN"]
    assert m.elsets["TIBIA-1.SKIN"].name == "Tibia-1.Skin"
    assert nset_ids(m, "Tibia-1.Ref").tolist() == [8]
    assert nset_ids(m, "ends").tolist() == [2, 6]
    assert nset_ids(m, "tib").tolist() == [5, 6]
    assert [b.name for b in m.rigid_bodies] == ["Femur-1.Skin", "Tibia-1.Skin"]
    assert [b.ref_node for b in m.rigid_bodies] == [4, 8]
    (lig,) = ligaments(m)
    assert (lig.body_a, lig.body_b) == ("Femur-1.Skin", "Tibia-1.Skin")
    np.testing.assert_allclose(lig.points, [[11, 0, 0], [0, 1, 0]], atol=1e-15)
    v, f = surface_triangles(m, "tibia-1.skin")
    np.testing.assert_allclose(v, [[0, 0, 0], [0, 1, 0], [-1, 0, 0]], atol=1e-15)


def test_units_mm(tmp_path):
    text = PLATE + "*MATERIAL, NAME=C\n*ELASTIC\n5.0, 0.45\n"
    m = read_inp(_inp(tmp_path, text), units="mm")
    assert m.units == "mm"
    np.testing.assert_allclose(m.nodes[4], [0.5e-3, 0.5e-3, 2e-3])
    (lig,) = ligaments(m)
    np.testing.assert_allclose(lig.table_displacement, [-1e-3, 0.0, 0.5e-3, 1e-3])
    np.testing.assert_array_equal(lig.table_force, [0.0, 0.0, 10.0, 40.0])  # N stays N
    assert m.materials["C"].E == pytest.approx(5.0e6)  # MPa -> Pa
    with pytest.raises(UnitsError):
        read_inp(_inp(tmp_path, text), units="inch")


# ---------------------------------------------------------------- bad input ----------

BAD = [
    ("unknown element", PLATE.replace("type=r3d4", "type=R3D9"), FormatError, 11, "R3D9"),
    (
        "node value count",
        PLATE.replace("3, 1., 1., 0.", "3, 1., 1., 0., 7., 8."),
        FormatError,
        7,
        "expected node label",
    ),
    ("bad number", PLATE.replace("3, 1., 1., 0.", "3, 1., abc, 0."), FormatError, 7, "'abc'"),
    ("undefined node", PLATE.replace("2, 4, 6", "2, 4, 66"), FormatError, 14, "node 66"),
    ("undefined element in set", PLATE + "*ELSET, ELSET=E\n1,\n7\n", FormatError, 24, "element 7"),
    ("undefined node in set", PLATE + "*NSET, NSET=N\n1, 2, 99\n", FormatError, 23, "node 99"),
    ("non-monotonic table", PLATE.replace("40., 1.0", "40., 0.4"), FormatError, 21, "increasing"),
    ("missing type", PLATE.replace("type=r3d4, ", ""), FormatError, 11, "TYPE="),
    (
        "element node count",
        PLATE.replace("1, 1, 2, 3, 4", "1, 1, 2, 3, 4, 5"),
        FormatError,
        12,
        "expected element label and 4",
    ),
    ("undefined rigid elset", PLATE.replace("Elset=plate", "Elset=bone"), FormatError, 15, "BONE"),
    ("data before keyword", "1, 0, 0, 0\n" + PLATE, FormatError, 1, "before any keyword"),
    (
        "duplicate node",
        PLATE.replace("6, 0.0, 0.0, 3.", "5, 0.0, 0.0, 3."),
        FormatError,
        10,
        "twice",
    ),
    (
        "springa dof line",
        PLATE.replace("nonlinear\n\n", "nonlinear\n1, 1\n"),
        FormatError,
        17,
        "blank",
    ),
    (
        "undefined instance",
        "*ASSEMBLY\n*INSTANCE, NAME=I, PART=P\n*END INSTANCE\n*END ASSEMBLY\n",
        FormatError,
        2,
        "part 'P'",
    ),
]


@pytest.mark.parametrize(("label", "text", "err", "line", "what"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_names_file_and_line(tmp_path, label, text, err, line, what):
    p = _inp(tmp_path, text, "bad.inp")
    with pytest.raises(err) as ei:
        read_inp(p)
    msg = str(ei.value)
    assert "bad.inp" in msg and f"line {line}" in msg, msg
    assert ei.value.line == line
    assert what in msg, msg


def test_mutated_files_raise_only_readysim_errors(tmp_path):
    """Random edits of a valid file either parse or raise a readysim_mj error, never another."""
    import random

    from readysim_mj.errors import ReadySimError

    rng = random.Random(7)
    base = (
        PLATE.lstrip("\n")
        + "*MATERIAL, NAME=M\n*ELASTIC\n1.0, 0.3\n*SHELL SECTION, ELSET=PLATE, MATERIAL=M\n0.1\n"
    )
    pieces = list("0123456789.,-*= \nabcS") + [
        "*NODE",
        "*ELEMENT, TYPE=S3",
        "**",
        "nan",
        "1e400",
        "REF NODE=",
    ]
    p = tmp_path / "mut.inp"
    outcomes = set()
    for _ in range(300):
        t = list(base)
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(t))
            r = rng.random()
            if r < 0.4:
                t[i] = rng.choice(pieces)
            elif r < 0.7:
                del t[i]
            else:
                t.insert(i, rng.choice(pieces))
        p.write_text("".join(t))
        try:
            m = read_inp(p)
            ligaments(m)
            cartilage_layers(m)
            outcomes.add("ok")
        except ReadySimError as e:
            assert e.path is not None
            outcomes.add(type(e).__name__)
    assert "ok" in outcomes and "FormatError" in outcomes


def test_missing_include_and_chain(tmp_path):
    _inp(tmp_path, "*NODE\n1, 0, 0, 0\n*INCLUDE, INPUT=gone.inp\n", "sub/inner.inp")
    p = _inp(tmp_path, "*HEADING\nx\n*INCLUDE, INPUT=sub/inner.inp\n", "outer.inp")
    with pytest.raises(MissingFileError) as ei:
        read_inp(p)
    msg = str(ei.value)
    assert "inner.inp, line 3" in msg and "gone.inp" in msg
    assert "included from" in msg and "outer.inp line 3" in msg


def test_include_cycle(tmp_path):
    _inp(tmp_path, "*NODE\n1, 0, 0, 0\n*INCLUDE, INPUT=a.inp\n", "b.inp")
    p = _inp(tmp_path, "*HEADING\nx\n*INCLUDE, INPUT=b.inp\n", "a.inp")
    with pytest.raises(FormatError) as ei:
        read_inp(p)
    msg = str(ei.value)
    assert "cycle" in msg and "b.inp, line 3" in msg and "a.inp line 3" in msg


def test_include_outside_folder_refused(tmp_path):
    outside = _inp(tmp_path, "*NODE\n1, 0, 0, 0\n", "elsewhere.inp")
    p = _inp(
        tmp_path, f"*INCLUDE, INPUT={outside}\n*INCLUDE, INPUT=../elsewhere.inp\n", "deep/main.inp"
    )
    with pytest.raises(MissingFileError, match=r"main\.inp, line 1: .*outside"):
        read_inp(p)
    p.write_text("*INCLUDE, INPUT=../elsewhere.inp\n")
    with pytest.raises(MissingFileError, match=r"main\.inp, line 1: .*outside"):
        read_inp(p)
    with pytest.raises(MissingFileError):
        read_inp(tmp_path / "nothing.inp")


# ---------------------------------------------------------------- writer ----------


def _law(length: np.ndarray, k: float, l0: float, et: float = 0.06) -> np.ndarray:
    """Blankevoort (1991): 0, k e^2/(2 e_t), k (e - e_t/2) for e = L/L0 - 1."""
    e = length / l0 - 1.0
    return np.where(e < 0, 0.0, np.where(e <= et, k * e**2 / (2 * et), k * (e - et / 2)))


def _tet(scale: float, shift: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * scale + shift
    return v, np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]])


@pytest.mark.parametrize("units", ["m", "mm"])
def test_write_read_round_trip_small(tmp_path, units):
    va, fa = _tet(0.05, 0.0)
    vb, fb = _tet(0.04, 0.1)
    vc, fc = _tet(0.01, 0.02)
    disp = np.linspace(-0.002, 0.01, 13)
    force = _law(0.03 + disp, 500.0, 0.03)
    bodies = [("Femur", va, fa, va.mean(0), 1.2), ("Tibia", vb, fb, vb.mean(0))]
    ligs = [("MCLd1", "Femur", [0.0, 0.0, 0.01], "Tibia", [0.1, 0.1, 0.12], disp, force)]
    carts = [("FemurCart", "Femur", vc, fc, 0.003, 5e6, 0.45)]
    p = write_inp(tmp_path / "knee.inp", bodies, ligs, carts, units=units)
    m = read_inp(p, units=units)
    tol = dict(rtol=1e-12, atol=1e-15) if units == "mm" else dict(rtol=0, atol=0)
    for name, v, f, ref, *mass in bodies:
        vv, ff = surface_triangles(m, name)
        np.testing.assert_allclose(vv, v, **tol)
        assert ff.tolist() == f.tolist()
        b = next(x for x in m.rigid_bodies if x.name == name)
        np.testing.assert_allclose(b.ref_point, ref, **tol)
        assert b.mass == (pytest.approx(mass[0], rel=1e-12) if mass else None)
    (lig,) = ligaments(m)
    assert (lig.name, lig.body_a, lig.body_b) == ("MCLd1", "Femur", "Tibia")
    np.testing.assert_allclose(lig.points, [[0.0, 0.0, 0.01], [0.1, 0.1, 0.12]], **tol)
    np.testing.assert_allclose(lig.table_displacement, disp, **tol)
    np.testing.assert_array_equal(lig.table_force, force)
    (c,) = cartilage_layers(m)
    assert (c.name, c.body) == ("FemurCart", "Femur")
    assert c.thickness == pytest.approx(0.003, rel=1e-12)
    assert c.E == pytest.approx(5e6, rel=1e-12) and c.nu == 0.45
    np.testing.assert_allclose(c.vertices, vc, **tol)
    assert c.faces.tolist() == fc.tolist()
    assert m.unsupported == ()


def test_writer_refuses_bad_input(tmp_path):
    v, f = _tet(1.0, 0.0)
    with pytest.raises(ModelError, match="Abaqus name"):
        write_inp(tmp_path / "x.inp", [("bad name", v, f, [0, 0, 0])])
    with pytest.raises(ModelError, match="clashes"):
        write_inp(tmp_path / "x.inp", [("A", v, f, [0, 0, 0]), ("a", v, f, [0, 0, 0])])
    with pytest.raises(ModelError, match="strictly increasing"):
        write_inp(
            tmp_path / "x.inp",
            [("A", v, f, [0, 0, 0])],
            [("L", "A", [0, 0, 0], None, [1, 1, 1], [0, 0], [0, 1])],
        )
    with pytest.raises(ModelError, match="not among the bodies"):
        write_inp(
            tmp_path / "x.inp",
            [("A", v, f, [0, 0, 0])],
            [("L", "B", [0, 0, 0], None, [1, 1, 1], [0, 1], [0, 1])],
        )
    with pytest.raises(ModelError, match="faces"):
        write_inp(tmp_path / "x.inp", [("A", v, f + 10, [0, 0, 0])])
    with pytest.raises(UnitsError):
        write_inp(tmp_path / "x.inp", [("A", v, f, [0, 0, 0])], units="cm")


# ---------------------------------------------------------------- speed ----------


@pytest.mark.slow
def test_parse_speed_200k_nodes(tmp_path):
    n = 200_000
    rng = np.random.default_rng(0)
    xyz = rng.random((n, 3))
    ne = n - 2
    conn = np.stack([np.arange(1, ne + 1), np.arange(2, ne + 2), np.arange(3, ne + 3)], axis=1)
    p = tmp_path / "big.inp"
    with p.open("w") as fh:
        fh.write("*NODE, NSET=ALL\n")
        np.savetxt(fh, np.column_stack([np.arange(1, n + 1), xyz]), fmt="%d, %.17g, %.17g, %.17g")
        fh.write("*ELEMENT, TYPE=S3, ELSET=SKIN\n")
        np.savetxt(fh, np.column_stack([np.arange(1, ne + 1), conn]), fmt="%d, %d, %d, %d")
    m = read_inp(p)
    np.testing.assert_array_equal(m.nodes, xyz)
    assert m.elements[0].nodes.shape == (ne, 3)


# ---------------------------------------------------------------- real data ----------

LIGS = ("MCLd1", "MCLs1", "ACLam1", "PCLal1", "LCL1", "PT1")


def _osim_ligaments(osim: Path, names: tuple[str, ...]) -> dict:
    from readysim_mj.io.xml import parse_xml

    root = parse_xml(osim)
    out = {}
    for el in root.iter("Blankevoort1991Ligament"):
        name = el.get("name")
        if name not in names:
            continue
        pts = el.findall(".//PathPoint")
        loc = [np.array([float(x) for x in p.find("location").text.split()]) for p in pts]
        frames = [p.find("socket_parent_frame").text.rsplit("/", 1)[-1] for p in pts]
        out[name] = dict(
            a=loc[0],
            b=loc[-1],
            frame_a=frames[0],
            frame_b=frames[-1],
            k=float(el.find("linear_stiffness").text),
            l0=float(el.find("slack_length").text),
        )
    return out


def _contact_props(osim: Path) -> dict:
    from readysim_mj.io.xml import parse_xml

    root = parse_xml(osim)
    return {
        el.get("name"): tuple(
            float(el.find(t).text) for t in ("thickness", "elastic_modulus", "poissons_ratio")
        )
        for el in root.iter("Smith2018ContactMesh")
    }


@pytest.mark.shared_data
def test_lenhart2015_knee_round_trip(shared_data, tmp_path):
    import trimesh

    base = shared_data / "lenhart2015"
    geo = base / "Geometry"
    osim = base / "lenhart2015.osim"
    props = _contact_props(osim)
    bodies, carts, meshes = [], [], {}
    owner = {"femur": "femur_distal_r", "tibia": "tibia_proximal_r", "patella": "patella_r"}
    for bone in ("femur", "tibia", "patella"):
        bm = trimesh.load_mesh(geo / f"lenhart2015-R-{bone}-bone.stl")
        cm = trimesh.load_mesh(geo / f"lenhart2015-R-{bone}-cartilage.stl")
        meshes[bone], meshes[bone + "_cart"] = bm, cm
        bodies.append(
            (
                owner[bone],
                np.asarray(bm.vertices),
                np.asarray(bm.faces),
                np.asarray(bm.vertices).mean(0),
            )
        )
        h, E, nu = props[f"{bone}_cartilage"]
        carts.append(
            (
                f"{bone}_cartilage",
                owner[bone],
                np.asarray(cm.vertices),
                np.asarray(cm.faces),
                h,
                E,
                nu,
            )
        )
    found = _osim_ligaments(osim, LIGS)
    assert set(found) == set(LIGS)
    ligs = []
    tables = {}
    for name, d in found.items():
        # Displacements from the spring's unloaded length; slack length L0 is the zero-force end.
        disp = np.linspace(-0.1, 0.3, 41) * d["l0"]
        force = _law(d["l0"] + disp, d["k"], d["l0"])
        tables[name] = (disp, force)
        ligs.append((name, d["frame_a"], d["a"], d["frame_b"], d["b"], disp, force))
    p = write_inp(tmp_path / "lenhart2015_knee.inp", bodies, ligs, carts)
    m = read_inp(p)
    assert m.unsupported == ()
    for bone in ("femur", "tibia", "patella"):
        for name, mesh in (
            (owner[bone], meshes[bone]),
            (f"{bone}_cartilage", meshes[bone + "_cart"]),
        ):
            v, f = surface_triangles(m, name)
            used = np.unique(mesh.faces)
            np.testing.assert_array_equal(v, np.asarray(mesh.vertices)[used])  # exact (17 digits)
            remap = np.searchsorted(used, mesh.faces)
            np.testing.assert_array_equal(f, remap)  # same triangles, same order and orientation
    got = {lg.name: lg for lg in ligaments(m)}
    assert set(got) == set(LIGS)
    for name, d in found.items():
        lg = got[name]
        assert (lg.body_a, lg.body_b) == (d["frame_a"], d["frame_b"])
        np.testing.assert_array_equal(lg.points, [d["a"], d["b"]])
        np.testing.assert_array_equal(lg.table_displacement, tables[name][0])
        np.testing.assert_array_equal(lg.table_force, tables[name][1])
        # the table follows the law: zero when slack, k (e - e_t/2) in the linear region
        assert lg.table_force[lg.table_displacement < 0].max() == 0.0
        e_end = lg.table_displacement[-1] / d["l0"]
        assert lg.table_force[-1] == pytest.approx(d["k"] * (e_end - 0.03), rel=1e-12)
    layers = {c.name: c for c in cartilage_layers(m)}
    for bone in ("femur", "tibia", "patella"):
        c = layers[f"{bone}_cartilage"]
        assert c.body == owner[bone]
        assert (c.thickness, c.E, c.nu) == props[f"{bone}_cartilage"]
    assert math.isclose(len(m.rigid_bodies), 3)
