"""Mitsuba 3 XML: glasspt's scenes written as XML (``glasspt convert --to mitsuba``) and Mitsuba
scenes read back; an imported scene agrees with Mitsuba's own render of the file on every tile
(the reference suite's tile test: 16 replicates of 16 spp at 64x64, family-wise 1%)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import glasspt
from glasspt.errors import SceneError

SCENE_XML = """<?xml version="1.0"?>
<scene version="3.0.0">
  <default name="spp" value="8"/>
  <integrator type="volpath"><integer name="max_depth" value="9"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="50"/>
    <transform name="to_world"><lookat origin="0, 1, 3" target="0, 1, 0" up="0, 1, 0"/></transform>
    <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    <film type="hdrfilm"><integer name="width" value="40"/><integer name="height" value="20"/></film>
  </sensor>
  <bsdf type="twosided" id="floor">
    <bsdf type="roughconductor"><string name="material" value="none"/><float name="alpha" value="0.1"/>
      <string name="distribution" value="ggx"/><rgb name="specular_reflectance" value="0.7"/></bsdf>
  </bsdf>
  <shape type="rectangle">
    <transform name="to_world"><rotate x="1" angle="-90"/><scale value="2"/></transform>
    <ref id="floor"/>
  </shape>
  <shape type="sphere">
    <point name="center" x="0" y="1" z="0"/><float name="radius" value="0.5"/>
    <bsdf type="roughdielectric"><string name="int_ior" value="bk7"/><float name="ext_ior" value="1.0"/>
      <float name="alpha" value="0.15"/></bsdf>
    <medium type="homogeneous" name="interior"><rgb name="sigma_t" value="0.2, 0.5, 1.0"/>
      <float name="albedo" value="0"/></medium>
  </shape>
  <shape type="sphere">
    <transform name="to_world"><scale value="0.25"/><translate x="1" y="2" z="0"/></transform>
    <emitter type="area"><rgb name="radiance" value="10, 9, 8"/></emitter>
  </shape>
</scene>
"""


def test_import_of_a_mitsuba_scene(tmp_path):
    path = tmp_path / "s.xml"
    path.write_text(SCENE_XML)
    s = glasspt.load_scene(path)
    m = s.materials
    assert s.settings.max_depth == 8 and s.settings.spp == 8 and (s.film.width, s.film.height) == (40, 20)
    # fov_axis x (the default) of 50 degrees on a 40 x 20 film: the vertical fov
    assert s.camera.fov == pytest.approx(math.degrees(2 * math.atan(math.tan(math.radians(25)) * 0.5)))
    np.testing.assert_allclose(s.camera.eye, [0, 1, 3])
    np.testing.assert_allclose(s.camera.target, [0, 1, 2])
    f = m.index("floor")
    np.testing.assert_allclose(m.Ks[f], 0.7)
    np.testing.assert_array_equal(m.Kd[f], 0.0)
    assert (m.ndf[f], m.fresnel[f]) == ("ggx", "none")
    assert m.alpha[f] == pytest.approx(2 / 0.1**2 - 2, rel=1e-6)
    g = int(np.flatnonzero(m.Kt.max(axis=1) > 0)[0])
    assert m.ior[g] == pytest.approx(1.5046) and (m.ndf[g], m.fresnel[g]) == ("beckmann", "exact")
    np.testing.assert_allclose(m.Kt[g], np.exp(-np.array([0.2, 0.5, 1.0])), rtol=1e-6)
    np.testing.assert_allclose(s.spheres.center[1], [1, 2, 0])
    np.testing.assert_allclose(s.spheres.radius[1], 0.25)
    np.testing.assert_allclose(m.emission[s.spheres.material[1]], [10, 9, 8])
    # rectangle: the [-1, 1]^2 square of z = 0, scaled by 2 and turned to face +y
    q = s.quads
    np.testing.assert_allclose(np.cross(q.edge1[0], q.edge2[0]) / 16.0, [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(q.corner[0], [-2, 0, 2], atol=1e-6)


@pytest.mark.parametrize("old, new, field, approx", [
    ('<string name="material" value="none"/>', '<string name="material" value="Au"/>', "material", "F = 1"),
    ('<float name="albedo" value="0"/>', '<float name="albedo" value="0.5"/>', "interior.albedo", "albedo 0"),
    ('<scene version="3.0.0">', '<scene version="3.0.0"><emitter type="point"/>', "emitter[0]", "dropped"),
])
def test_unmappable_mitsuba_features(tmp_path, old, new, field, approx):
    path = tmp_path / "s.xml"
    path.write_text(SCENE_XML.replace(old, new))
    with pytest.raises(SceneError) as e:
        glasspt.load_scene(path)
    assert field in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)
    assert any(field in n and approx in n for n in glasspt.load_scene(path, approximate=True).notes)


def test_bad_mitsuba_files(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene><shape")
    with pytest.raises(SceneError, match="invalid XML"):
        glasspt.load_scene(bad)
    bad.write_text(SCENE_XML.replace('type="roughdielectric"', 'type="hair"'))
    with pytest.raises(SceneError, match="bsdf 'hair' is not supported"):
        glasspt.load_scene(bad)
    bad.write_text(SCENE_XML.replace('value="bk7"', 'value="unobtainium"'))
    with pytest.raises(SceneError, match="unknown named ior 'unobtainium'"):
        glasspt.load_scene(bad)


def test_convert_cli_and_its_errors(tmp_path, capsys):
    from glasspt.cli import main

    scenes = Path(__file__).resolve().parent.parent / "scenes"
    assert main(["convert", str(scenes / "room.toml"), "--to", "mitsuba", str(tmp_path / "room.xml")]) == 2
    assert "materials.floor: Lambert plus a Schlick lobe" in capsys.readouterr().err  # one line, no traceback
    assert main(["convert", str(scenes / "scene2.toml"), "--to", "mitsuba", str(tmp_path / "s2.xml"),
                 "--nearest", "--width", "32", "--height", "32"]) == 0
    assert (tmp_path / "s2.xml").is_file() and any((tmp_path / "s2_meshes").glob("*.ply"))
    with pytest.raises(SceneError, match="roughplastic"):  # --nearest's coated floor
        glasspt.load_scene(tmp_path / "s2.xml")
    back = glasspt.load_scene(tmp_path / "s2.xml", approximate=True)
    assert any("roughplastic" in n for n in back.notes)
    orig = glasspt.load_scene(scenes / "scene2.toml")
    assert len(back.triangles.vertices) == len(orig.triangles.vertices) + 2 * len(orig.quads.corner)
    assert back.film.width == 32 and back.settings.max_depth == orig.settings.max_depth


@pytest.mark.reference
def test_an_imported_mitsuba_scene_agrees_with_mitsuba_on_every_tile(tmp_path):
    """The reference suite's mixed_models scene (a GGX floor of F = 1 x 0.7, Beckmann rough glass,
    diffuse walls) written as Mitsuba XML: Mitsuba renders the file, glasspt imports it."""
    pytest.importorskip("mitsuba")
    from glasspt.reference.compare import compare_replicates
    from glasspt.reference.mitsuba_render import use_variant
    from glasspt.reference.mitsuba_xml import write_mitsuba_xml
    from glasspt.reference.suite import CASES, render_glasspt

    xml = tmp_path / "mixed.xml"
    write_mitsuba_xml(CASES["mixed_models"].scene(), xml, width=64, height=64)
    text = xml.read_text()
    assert 'value="none"' in text and 'value="beckmann"' in text
    mi = use_variant("scalar_rgb")
    ms = mi.load_file(str(xml))
    ref = np.stack([np.array(mi.render(ms, seed=1000 + k, spp=16), np.float32)[..., :3] for k in range(16)])
    ours = render_glasspt(glasspt.load_scene(xml), 16, 16).images
    c = compare_replicates(ours, ref, 8, 0.01)
    assert c.agrees, (c.summary(), c.failing.tolist())
