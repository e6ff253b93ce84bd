"""Elastic-foundation contact and the soft-contact calibration (knee/contact_ef, knee/calibrate)."""

from __future__ import annotations

import numpy as np
import pytest

from readysim_mj.errors import FormatError, ModelError
from readysim_mj.knee import calibrate as cal
from readysim_mj.knee import contact_ef as ef

E, NU = 5e6, 0.45
K = E * (1 - NU) / ((1 + NU) * (1 - 2 * NU))


def _grid_sheet(half: float, n: int, z: float = 0.0):
    """A flat square sheet in z = const, normals +z, n x n vertices."""
    x = np.linspace(-half, half, n)
    xx, yy = np.meshgrid(x, x)
    v = np.column_stack([xx.ravel(), yy.ravel(), np.full(n * n, z)])
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            f += [[a, b, d], [a, d, c]]
    return v, np.array(f)


def _sphere(radius: float, sub: int = 5):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


def _sphere_on_plate(delta: float, radius: float = 0.02, h: float = 0.004, formulation="nonlinear"):
    # casting: a fine flat sheet (normals +z) at z = 0; target: a sphere whose bottom dips delta below
    vc, fc = _grid_sheet(0.007, 101)
    vs, fs = _sphere(radius)
    cast = ef.make_ef_mesh(vc, fc, "plate", thickness=h, elastic_modulus=E, poissons_ratio=NU)
    tgt = ef.make_ef_mesh(vs, fs, "ball", thickness=h, elastic_modulus=E, poissons_ratio=NU)
    T = np.eye(4)  # target <- casting: plate at the sphere's bottom, raised by delta
    T[2, 3] = -radius + delta
    return ef.ef_contact(tgt, cast, T, formulation, max_proximity=0.01), cast


def _analytic_force(delta, radius, h_total, formulation):
    """Integral of the pressure law over the overlap of a sphere and a plane (depth d(r))."""
    r = np.linspace(0, np.sqrt(2 * radius * delta), 4001)
    d = delta - (radius - np.sqrt(radius**2 - r**2))
    d = np.maximum(d, 0)
    p = K * d / h_total if formulation == "linear" else -K * np.log1p(-d / h_total)
    return np.trapezoid(2 * np.pi * r * p, r)


@pytest.mark.parametrize("formulation", ["linear", "nonlinear"])
def test_sphere_on_plate_matches_the_pressure_integral(formulation):
    delta, radius, h = 0.0008, 0.02, 0.004
    res, _ = _sphere_on_plate(delta, radius, h, formulation)
    want = _analytic_force(delta, radius, 2 * h, formulation)  # two equal layers in series
    assert res.force[2] < 0  # pushes the plate away from the sphere (-z)
    assert abs(-res.force[2] - want) / want < 0.02
    assert np.hypot(*res.force[:2]) < 0.01 * want
    assert abs(res.area - np.pi * 2 * radius * delta) / (np.pi * 2 * radius * delta) < 0.05
    np.testing.assert_allclose(res.cop[:2], 0.0, atol=2e-4)
    assert res.depth.max() == pytest.approx(delta, abs=2e-5)


def test_no_overlap_no_force():
    res, _ = _sphere_on_plate(-0.0005)
    assert np.all(res.force == 0) and res.area == 0 and np.all(np.isnan(res.cop))


def test_two_layer_split_equal_pressure():
    d = np.array([0.0005, 0.001, 0.002])
    hc, ht, kc, kt = 0.002, 0.003, 2e6, 5e6
    p = ef.two_layer_pressure(d, hc, ht, kc, kt, "nonlinear")
    dc = hc * (1 - np.exp(-p / kc))  # invert each layer's law
    dt = ht * (1 - np.exp(-p / kt))
    np.testing.assert_allclose(dc + dt, d, rtol=1e-9)
    lin = ef.two_layer_pressure(d, hc, ht, kc, kt, "linear")
    np.testing.assert_allclose(lin, d / (hc / kc + ht / kt))
    # equal moduli: the lumped h = hc + ht law
    np.testing.assert_allclose(ef.two_layer_pressure(d, hc, ht, kc, kc, "nonlinear"),
                               -kc * np.log1p(-d / (hc + ht)))


def test_variable_thickness_from_back_mesh():
    v, f = _grid_sheet(0.005, 11, z=0.0)
    bv, bf = _grid_sheet(0.01, 5, z=-0.003)
    m = ef.make_ef_mesh(v, f, "s", back=(bv, bf), min_thickness=0.001, max_thickness=0.01)
    np.testing.assert_allclose(m.thickness, 0.003, atol=1e-12)
    m2 = ef.make_ef_mesh(v, f, "s", back=(bv, bf), min_thickness=0.001, max_thickness=0.002)
    np.testing.assert_allclose(m2.thickness, 0.002)
    m3 = ef.make_ef_mesh(v, f, "s", back=(bv, bf), min_thickness=0.001, max_thickness=0.002,
                         above_max="min")
    np.testing.assert_allclose(m3.thickness, 0.001)
    far = ef.make_ef_mesh(v, f, "s", back=(bv + [0.5, 0, 0], bf), min_thickness=0.0015)
    np.testing.assert_allclose(far.thickness, 0.0015)  # a miss gives min_thickness


def test_bad_input_raises_readysim_errors():
    with pytest.raises(FormatError):
        ef.make_ef_mesh(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(FormatError):
        ef.make_ef_mesh(np.zeros((3, 3)), [[0, 1, 5]])
    with pytest.raises(ModelError):
        ef.make_ef_mesh(np.eye(3), [[0, 1, 2]], poissons_ratio=0.5)
    with pytest.raises(ModelError):
        ef.pressure_law(0.001, 0.002, K, "cubic")
    m = ef.make_ef_mesh(np.eye(3), [[0, 1, 2]])
    with pytest.raises(ModelError):
        ef.ef_contact(m, m, np.eye(3))


def test_impedance_matches_mujoco_and_force_law():
    """d(r) and f(delta) against MuJoCo's own efc rows (a box pressed on a plane, mj_inverse)."""
    import mujoco

    solimp = (0.3, 0.95, 0.002, 0.4, 2.5)
    stiff = 4.0e4
    xml = f"""<mujoco><option><flag multiccd="disable"/></option><worldbody>
      <geom name="floor" type="plane" size="1 1 0.1" contype="0" conaffinity="0"/>
      <body name="b"><freejoint/><geom name="box" type="sphere" size="0.05" mass="2"
        contype="0" conaffinity="0"/></body></worldbody>
      <contact><pair geom1="floor" geom2="box" condim="1" solref="{-stiff} {-2 * np.sqrt(stiff)}"
        solimp="{' '.join(map(str, solimp))}"/></contact></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    for pen in (0.0003, 0.001, 0.0018, 0.003):
        d.qpos[:] = [0, 0, 0.05 - pen, 1, 0, 0, 0]
        d.qvel[:] = 0
        d.qacc[:] = 0
        mujoco.mj_inverse(m, d)
        assert d.ncon == 1
        ahat = m.body_invweight0[0, 0] + m.body_invweight0[1, 0]
        want = cal.contact_force_law(np.array([pen]), stiff, solimp, ahat)[0]
        assert d.efc_force[0] == pytest.approx(want, rel=1e-6)


def _synthetic_samples(law, seed=0):
    """Samples whose forces follow a per-pair law exactly: contacts of random depth, patch
    stiffness and thickness, in two casting components."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(14):
        k = 5 + i * 3
        delta = rng.uniform(-0.0005, 0.002 + 0.0001 * i, k)
        w = rng.uniform(0.7, 1.0, k)
        ah = np.full(k, 1.2)
        unit = rng.uniform(2e4, 6e4, k)  # min(A_i, A_j) K / h, N/m
        h = rng.uniform(0.002, 0.006, k)
        comp = rng.integers(0, 2, k)
        smp = cal.Sample(0.0, 0.0, np.zeros(1), 1.0, np.zeros(3), np.zeros(3), np.zeros(2), np.nan,
                         delta, w, np.zeros((k, 3)), comp, ah, np.zeros((k, 3)), unit, h)
        fc = cal.predicted_component_forces([smp], law, 2)[0]
        out.append(cal.Sample(0.0, 0.0, np.zeros(1), float(fc.sum()), np.zeros(3), np.zeros(3), fc,
                              float(fc[0] / fc.sum()), delta, w, np.zeros((k, 3)), comp, ah,
                              np.zeros((k, 3)), unit, h))
    return out


def test_per_pair_law_scales_with_patch_stiffness_and_thickness():
    """S_ij = scale unit_ij ahat, width = width_per_h h_ij: doubling the patch stiffness doubles
    the force; the same delta / h gives the same force per unit stiffness."""
    law = cal.PairLaw((0.8,), 0.2, 0.9, 0.5, 0.5, 2.0, 0.0)

    def one(delta, unit, h):
        smp = cal.Sample(0.0, 0.0, np.zeros(1), 1.0, np.zeros(3), np.zeros(3), np.zeros(1), np.nan,
                         np.array([delta]), np.array([1.0]), np.zeros((1, 3)), np.zeros(1, int),
                         np.array([1.7]), np.zeros((1, 3)), np.array([unit]), np.array([h]))
        return float(cal.predicted_forces([smp], law)[0])

    assert one(0.001, 2e4, 0.004) == pytest.approx(2 * one(0.001, 1e4, 0.004), rel=1e-12)
    # same strain delta / h: force per unit stiffness grows with delta (f ~ unit delta g(delta/h))
    assert one(0.002, 1e4, 0.008) == pytest.approx(2 * one(0.001, 1e4, 0.004), rel=1e-12)
    # against MuJoCo's law with the per-pair solimp
    want = cal.contact_force_law(np.array([0.001]), 0.8 * 1e4 * 1.7, law.solimp(0.004), 1.7)[0]
    assert one(0.001, 1e4, 0.004) == pytest.approx(want, rel=1e-12)


def test_piece_table_areas_and_thickness():
    v, f = _grid_sheet(0.005, 11)
    m = ef.make_ef_mesh(v, f, "s", thickness=0.003, elastic_modulus=E, poissons_ratio=NU)
    fp = (m.centres[:, 0] > 0).astype(int)  # two pieces: x < 0 and x > 0
    t = cal.piece_table(m, 2, fp)
    np.testing.assert_allclose(t.area.sum(), m.areas.sum())
    np.testing.assert_allclose(t.area, m.areas.sum() / 2, rtol=0.15)
    np.testing.assert_allclose(t.thickness, 0.003)
    assert t.modulus == pytest.approx(K)
    # no map: the sheet's mean area per piece
    u = cal.piece_table(m, 4, None)
    np.testing.assert_allclose(u.area, m.areas.sum() / 4)


def test_fit_recovers_a_known_law():
    true = cal.PairLaw((0.6, 0.9), 0.2, 0.9, 0.4, 0.5, 2.0, 0.0002)
    samples = _synthetic_samples(true)
    law, rel = cal.fit_pair(samples, polish=False, medial=0, ncomp=2, n_starts=2, per_component=False)
    assert np.max(np.abs(rel)) < 0.01
    fc = cal.predicted_component_forces(samples, law, 2)
    share = fc[:, 0] / fc.sum(axis=1)
    np.testing.assert_allclose(share, [s.ef_medial_share for s in samples], atol=0.01)
    assert law.scale[1] / law.scale[0] == pytest.approx(1.5, rel=0.05)


@pytest.mark.slow
def test_lenhart2015_calibration_quick(shared_data, tmp_path):
    """Convert (contact only), calibrate at two flexions, and check MuJoCo = the fitted law."""
    from readysim_mj.mjcf.build import ConvertOptions, convert_osim
    from readysim_mj.mjcf.package import load_package

    pkg = tmp_path / "pkg"
    convert_osim(shared_data / "lenhart2015" / "lenhart2015.osim", pkg,
                 ConvertOptions(muscles=False, ligaments=False, visual_meshes=False,
                                cache_dir=tmp_path / "cache"))
    res = cal.calibrate_contact(pkg, flexions_deg=(0.0,), levels=3)
    loaded = load_package(res.package)
    for pair in loaded.meta["contact"]["pairs"]:
        assert pair["calibrated"] is True and pair["solref"][0] < 0
    # every MJCF pair got its own stiffness from its patches (not one value for all)
    stiff = np.array([-p.solref[0] for p in loaded.spec.pairs if p.name.startswith("tf_contact_")])
    assert np.all(stiff > 0) and stiff.max() > 1.5 * stiff.min()
    km = cal.open_knee(res.package, probe_margin=None)
    pair = next(p for p in km.pairs if p["name"] == "tf_contact")
    smp = res.samples["tf_contact"][1]
    fam = cal.pose_family(km, pair)
    _, _, u = fam(smp.flexion, smp.approach, 0.0)
    got = cal.measure_static(km, pair, smp.qpos, u)
    tf_fit = next(f for f in res.pairs if f.name == "tf_contact")
    want = cal.predicted_forces([smp], tf_fit.law)[0]
    # closed-form law vs mj_inverse: the probe margin (1 mm) and the fitted one give MuJoCo
    # slightly different contact points for near pairs
    assert got["force"] == pytest.approx(want, rel=1e-2)
    assert got["ncon"] > 10


def test_sag_shifts_the_depth_and_margin():
    """A contact whose pieces' hulls stand sag above their surfaces carries the force of the
    depth delta + margin - sag (the MJCF pair margin is margin - sag)."""
    law = cal.PairLaw((0.8,), 0.2, 0.9, 0.5, 0.5, 2.0, 0.0001)

    def one(delta, sag):
        smp = cal.Sample(0.0, 0.0, np.zeros(1), 1.0, np.zeros(3), np.zeros(3), np.zeros(1), np.nan,
                         np.array([delta]), np.array([1.0]), np.zeros((1, 3)), np.zeros(1, int),
                         np.array([1.7]), np.zeros((1, 3)), np.array([1e4]), np.array([0.004]),
                         np.array([sag]))
        return float(cal.predicted_forces([smp], law)[0])

    assert one(0.0012, 0.0002) == pytest.approx(one(0.001, 0.0), rel=1e-12)
    assert one(0.00005, 0.0002) == 0.0  # past the pair's (negative) margin only
    want = cal.contact_force_law(np.array([0.0011]), 0.8 * 1e4 * 1.7, law.solimp(0.004), 1.7)[0]
    assert one(0.001, 0.0) == pytest.approx(want, rel=1e-12)


def test_fit_recovers_per_component_shapes():
    """Medial and lateral plateaus with different solimp shapes and margins: the
    per-component refit recovers both."""
    true = cal.PairLaw((0.6, 0.9), 0.2, 0.9, 0.4, 0.5, 2.0, 0.0,
                       ((0.2, 0.9, 0.4, 0.5, 2.0, 0.0002), (0.05, 0.95, 0.8, 0.3, 1.5, 0.0)))
    samples = _synthetic_samples(true)
    share_ef = np.array([s.ef_medial_share for s in samples])

    def share_err(law):
        fc = cal.predicted_component_forces(samples, law, 2)
        return float(np.max(np.abs(fc[:, 0] / fc.sum(axis=1) - share_ef)))

    law, rel = cal.fit_pair(samples, polish=False, medial=0, ncomp=2, n_starts=1)
    assert len(law.comp_shape) == 2
    assert share_err(law) < 0.01 and np.max(np.abs(rel)) < 0.01
    # the common shape alone cannot: the per-component margins differ by 0.2 mm
    common = cal.PairLaw(law.scale, law.d0, law.dw, law.width_per_h, law.mid, law.power, law.margin)
    assert share_err(common) > 0.02
