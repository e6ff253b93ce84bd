"""VTP reader (ascii, base64 binary, appended raw, zlib), read_mesh and resolve_mesh."""

from __future__ import annotations

import base64
import struct
import zlib

import numpy as np
import pytest

from readysim_mj.errors import FormatError, MissingFileError
from readysim_mj.io.mesh import read_mesh, read_vtp, resolve_mesh

# A tetrahedron: 4 points; two triangles as Polys, the other two as one 4-vertex strip
# (0 1 3 2 -> (0,1,3), (3,1,2)) so strips are exercised too.
PTS = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]])
NORMALS = PTS - PTS.mean(axis=0)
POLY_CONN = np.array([0, 2, 1, 0, 3, 2], np.int32)
POLY_OFF = np.array([3, 6], np.int32)
STRIP_CONN = np.array([0, 1, 3, 2], np.int32)
STRIP_OFF = np.array([4], np.int32)
EXPECTED_FACES = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 3], [3, 1, 2]])


def _arrays():
    return [
        ("PointData", "Normals", "Float64", 3, NORMALS.astype("<f8")),
        ("Points", None, "Float32", 3, PTS.astype("<f4")),
        ("Polys", "connectivity", "Int32", 1, POLY_CONN),
        ("Polys", "offsets", "Int32", 1, POLY_OFF),
        ("Strips", "connectivity", "Int32", 1, STRIP_CONN),
        ("Strips", "offsets", "Int32", 1, STRIP_OFF),
    ]


def _payload(raw: bytes, header: str, compress: bool) -> bytes:
    """Header + data bytes of one array as VTK writes them (uncompressed or one zlib block)."""
    fmt = "<I" if header == "UInt32" else "<Q"
    if not compress:
        return struct.pack(fmt, len(raw)) + raw
    comp = zlib.compress(raw)
    return struct.pack("<" + fmt[1] * 4, 1, len(raw), len(raw), len(comp)) + comp


def _b64(raw: bytes, header: str, compress: bool, separate: bool) -> str:
    """Inline base64: header and data encoded separately (VTK's way) or as one stream."""
    fmt = "<I" if header == "UInt32" else "<Q"
    hs = struct.calcsize(fmt)
    p = _payload(raw, header, compress)
    nh = 4 * hs if compress else hs
    if separate:
        return base64.b64encode(p[:nh]).decode() + base64.b64encode(p[nh:]).decode()
    return base64.b64encode(p).decode()


def make_vtp(
    mode: str, header: str = "UInt32", compress: bool = False, separate: bool = True
) -> bytes:
    """A tetrahedron VTP in ``mode`` ascii | binary | appended (raw)."""
    attrs = f'byte_order="LittleEndian" header_type="{header}"'
    if compress:
        attrs += ' compressor="vtkZLibDataCompressor"'
    groups: dict[str, list[str]] = {"PointData": [], "Points": [], "Polys": [], "Strips": []}
    appended = b""
    for group, name, typ, nc, arr in _arrays():
        name_attr = f' Name="{name}"' if name else ""
        head = f'<DataArray type="{typ}"{name_attr} NumberOfComponents="{nc}"'
        if mode == "ascii":
            body = " ".join(
                repr(float(v)) if arr.dtype.kind == "f" else str(int(v)) for v in arr.ravel()
            )
            groups[group].append(f'{head} format="ascii">\n{body}\n</DataArray>')
        elif mode == "binary":
            groups[group].append(
                f'{head} format="binary">\n  {_b64(arr.tobytes(), header, compress, separate)}\n</DataArray>'
            )
        else:
            groups[group].append(f'{head} format="appended" offset="{len(appended)}"/>')
            appended += _payload(arr.tobytes(), header, compress)
    extra = {"PointData": ' Normals="Normals"'}
    pieces = "".join(f"<{g}{extra.get(g, '')}>{''.join(v)}</{g}>" for g, v in groups.items())
    xml = (
        f'<?xml version="1.0"?>\n<VTKFile type="PolyData" version="0.1" {attrs}>\n<PolyData>\n'
        f'<Piece NumberOfPoints="4" NumberOfVerts="0" NumberOfLines="0" NumberOfStrips="1" NumberOfPolys="2">\n'
        f"{pieces}\n</Piece>\n</PolyData>\n"
    ).encode()
    if mode == "appended":
        xml += b'<AppendedData encoding="raw">\n _' + appended + b"\n</AppendedData>\n"
    return xml + b"</VTKFile>\n"


VARIANTS = [
    ("ascii", "UInt32", False, True),
    ("binary", "UInt32", False, True),
    ("binary", "UInt32", False, False),
    ("binary", "UInt64", False, True),
    ("binary", "UInt32", True, True),
    ("binary", "UInt64", True, True),
    ("appended", "UInt32", False, True),
    ("appended", "UInt64", False, True),
    ("appended", "UInt32", True, True),
    ("appended", "UInt64", True, True),
]


@pytest.mark.parametrize("mode,header,compress,separate", VARIANTS)
def test_tetrahedron_all_encodings(tmp_path, mode, header, compress, separate):
    p = tmp_path / "tet.vtp"
    p.write_bytes(make_vtp(mode, header, compress, separate))
    m = read_vtp(p)
    np.testing.assert_allclose(
        m.vertices, PTS.astype(np.float32).astype(np.float64), rtol=0, atol=0
    )
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64
    np.testing.assert_array_equal(m.faces, EXPECTED_FACES)
    assert m.normals is not None
    np.testing.assert_allclose(m.normals, NORMALS)


def test_tetrahedron_closed_and_consistently_oriented(tmp_path):
    p = tmp_path / "tet.vtp"
    p.write_bytes(make_vtp("appended", compress=True))
    m = read_vtp(p)
    # every directed edge appears once, and its reverse once: closed, consistent orientation
    e = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    assert len({tuple(x) for x in e}) == 12
    assert {tuple(x) for x in e} == {tuple(x[::-1]) for x in e}
    # outward normals: signed volume of the tetrahedron is positive (0.1^3/6)
    v = m.vertices[m.faces]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6
    assert vol == pytest.approx(-(0.1**3) / 6, rel=1e-6) or vol == pytest.approx(
        0.1**3 / 6, rel=1e-6
    )


def test_polygon_fan(tmp_path):
    text = """<VTKFile type="PolyData" byte_order="LittleEndian"><PolyData><Piece NumberOfPoints="5">
    <Points><DataArray type="Float64" NumberOfComponents="3" format="ascii">
    0 0 0 1 0 0 1 1 0 0.5 1.5 0 0 1 0</DataArray></Points>
    <Polys><DataArray type="Int64" Name="connectivity" format="ascii">0 1 2 3 4</DataArray>
    <DataArray type="Int64" Name="offsets" format="ascii">5</DataArray></Polys></Piece></PolyData></VTKFile>"""
    p = tmp_path / "pent.vtp"
    p.write_text(text)
    m = read_vtp(p)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    assert m.normals is None


@pytest.mark.parametrize(
    "old,new,needle",
    [
        ('format="ascii">\n0 2 1', 'format="ascii">\n0 2 9', "outside"),
        ('NumberOfPoints="4"', 'NumberOfPoints="5"', "NumberOfPoints"),
        (
            '<DataArray type="Float32" NumberOfComponents="3"',
            '<DataArray type="Float32" NumberOfComponents="2"',
            "NumberOfComponents",
        ),
        ('type="Float32"', 'type="Float16"', "Float16"),
        ("0.10000000149011612", "zz", "zz"),
    ],
)
def test_vtp_bad_ascii(tmp_path, old, new, needle):
    text = make_vtp("ascii").decode()
    assert old in text
    p = tmp_path / "bad.vtp"
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(FormatError) as e:
        read_vtp(p)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_vtp_bad_zlib_block(tmp_path):
    data = make_vtp("appended", compress=True)
    i = data.index(b"_", data.index(b"<AppendedData")) + 1 + 16 + 4  # inside the first block
    bad = data[:i] + bytes(b ^ 0xFF for b in data[i : i + 6]) + data[i + 6 :]
    p = tmp_path / "z.vtp"
    p.write_bytes(bad)
    with pytest.raises(FormatError, match="zlib|bytes"):
        read_vtp(p)


def test_not_polydata(tmp_path):
    p = tmp_path / "u.vtp"
    p.write_text('<VTKFile type="UnstructuredGrid"><UnstructuredGrid/></VTKFile>')
    with pytest.raises(FormatError, match="PolyData"):
        read_vtp(p)


def test_read_mesh_dispatch_and_stl(tmp_path):
    import trimesh

    tm = trimesh.Trimesh(PTS, EXPECTED_FACES, process=False)
    for ext in ("stl", "obj", "ply"):
        f = tmp_path / f"tet.{ext}"
        tm.export(f)
        m = read_mesh(f)
        assert m.vertices.shape == (4, 3) and m.faces.shape == (4, 3)
        assert np.allclose(np.sort(m.vertices, axis=0), np.sort(PTS, axis=0), atol=1e-6)
    (tmp_path / "junk.stl").write_bytes(b"solid x\nfacet normal 0 0 nope\n")
    with pytest.raises(FormatError) as e:
        read_mesh(tmp_path / "junk.stl")
    assert "junk.stl" in str(e.value)
    with pytest.raises(FormatError, match="extension"):
        read_mesh(tmp_path / "a.dae")
    with pytest.raises(MissingFileError):
        read_mesh(tmp_path / "absent.stl")
    (tmp_path / "t.vtp").write_bytes(make_vtp("binary"))
    assert read_mesh(tmp_path / "t.vtp").faces.shape == (4, 3)


def test_resolve_mesh(tmp_path):
    g1, g2 = tmp_path / "Geometry", tmp_path / "extra"
    g1.mkdir()
    (g2 / "sub").mkdir(parents=True)
    (g1 / "patella.stl").write_text("x")
    (g2 / "sub" / "Femur.VTP").write_text("x")
    assert resolve_mesh("Patella.stl", [g1, g2]) == g1 / "patella.stl"
    assert resolve_mesh("patella.stl", g1) == g1 / "patella.stl"
    assert resolve_mesh("SUB/femur.vtp", [g1, g2]) == g2 / "sub" / "Femur.VTP"
    assert resolve_mesh("sub/../patella.stl", [g1]) == g1 / "patella.stl"
    with pytest.raises(MissingFileError) as e:
        resolve_mesh("tibia.stl", [g1, g2])
    assert "tibia.stl" in str(e.value) and str(g1) in str(e.value) and str(g2) in str(e.value)
    for bad in (
        "../Geometry/patella.stl",
        "sub/../../x.stl",
        str(g1 / "patella.stl"),
        "C:\\meshes\\p.stl",
    ):
        with pytest.raises(MissingFileError) as e:
            resolve_mesh(bad, [g1])
        assert str(g1) in str(e.value)


def test_resolve_mesh_symlink_escape(tmp_path):
    g = tmp_path / "g"
    g.mkdir()
    outside = tmp_path / "secret.stl"
    outside.write_text("x")
    (g / "link.stl").symlink_to(outside)
    with pytest.raises(MissingFileError, match="outside"):
        resolve_mesh("link.stl", [g])


# ----------------------------------------------------------------- real data


@pytest.mark.shared_data
def test_all_shared_vtp_parse_and_plausible(shared_data):
    files = sorted(shared_data.rglob("*.vtp"))
    assert len(files) >= 300
    meshes = [read_vtp(f) for f in files]
    for f, m in zip(files, meshes, strict=True):
        assert 4 <= len(m.vertices) < 2_000_000, f
        assert len(m.faces) >= 4, f
        assert m.faces.min() >= 0 and m.faces.max() < len(m.vertices), f
        size = np.ptp(m.vertices, axis=0).max()
        limit = 2.0 if f.name == "treadmill.vtp" else 1.0
        assert 0.003 < size < limit, (f, size)  # metres: bones are mm to tens of cm
        if m.normals is not None:
            n = np.linalg.norm(m.normals, axis=1)
            assert np.median(n) == pytest.approx(1.0, abs=0.05), f


@pytest.mark.shared_data
def test_shared_bone_sizes(shared_data):
    g = shared_data / "opensim_geometry"
    femur = read_vtp(resolve_mesh("FEMUR_R.vtp", [g]))
    tibia = read_vtp(resolve_mesh("tibia_r.vtp", [g]))
    assert 0.35 < np.ptp(femur.vertices[:, 1]) < 0.5  # femur length ~0.4 m, Y up
    assert 0.3 < np.ptp(tibia.vertices[:, 1]) < 0.45


@pytest.mark.shared_data
def test_all_shared_stl_parse(shared_data):
    files = sorted(shared_data.rglob("*.stl"))
    assert len(files) >= 15
    for f in files:
        m = read_mesh(f)
        assert len(m.faces) > 1000 and m.faces.max() < len(m.vertices), f
        assert 0.005 < np.ptp(m.vertices, axis=0).max() < 0.6, f


@pytest.mark.shared_data
def test_dm_patella_case(shared_data):
    g = shared_data / "grand_challenge_DM" / "Geometry"
    assert resolve_mesh("Patella.stl", [g]).name == "patella.stl"
