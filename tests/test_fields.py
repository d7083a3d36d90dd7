"""The material parameters' table (glasspt.core.fields.MATERIAL_TABLE) and everything that must
follow it: the typed classes that spell the fields out, the scene loader's defaults and checks,
the parameter vectors and the fit's ranges and step sizes. Adding a field to the table and not to
one of them, or the other way round, fails here."""

from __future__ import annotations

import dataclasses
import math

import pytest

from glasspt.bsdf import SurfaceMaterial
from glasspt.core.arrays import DeviceMaterials
from glasspt.core.fields import (
    BSDF_FIELDS,
    COLOUR,
    COLOUR_FIELDS,
    FIELD,
    MATERIAL_FIELDS,
    MATERIAL_TABLE,
    SCALAR,
    SCALAR_FIELDS,
)
from glasspt.errors import SceneError
from glasspt.inverse.bounds import DEFAULT_RANGES, GAIN_RANGE
from glasspt.inverse.coords import STEP_SCALE
from glasspt.params import parse_params
from glasspt.scene import parse_scene
from glasspt.scene.types import ENVIRONMENT_MATERIAL, MATERIAL_MODELS, Materials

FILE = "fields.toml"


def scene(materials: dict, **extra) -> dict:
    return {
        "film": {"width": 4, "height": 4},
        "camera": {"eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 40.0},
        "materials": materials,
        "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": next(iter(materials))}],
        **extra,
    }


# --------------------------------------------------------------------------------------------
# the table itself


def test_the_table_is_well_formed():
    assert len(set(MATERIAL_FIELDS)) == len(MATERIAL_TABLE) > 0
    assert not set(MATERIAL_FIELDS) & set(MATERIAL_MODELS)  # models are not parameters
    for f in MATERIAL_TABLE:
        assert f.shape in (COLOUR, SCALAR), f.name
        assert f.size == (3 if f.shape == COLOUR else 1)
        assert f.default in f.file_range, f.name
        lo, hi = f.fit_range
        assert lo < hi and lo in f.file_range and hi in f.file_range, f.name
        for why in (f.why_shape, f.why_default, f.why_file_range, f.why_fit_range):
            assert why and "\n" not in why, f.name
        if f.colour:  # the loader's colour check has a closed lower end
            assert not f.file_range.open_lo, f.name


def test_the_derived_lists_keep_the_tables_order():
    assert COLOUR_FIELDS + SCALAR_FIELDS == tuple(sorted(MATERIAL_FIELDS, key=lambda n: not FIELD[n].colour))
    assert BSDF_FIELDS == tuple(n for n in MATERIAL_FIELDS if FIELD[n].bsdf)
    assert "emission" not in BSDF_FIELDS  # the integrator adds it; the BSDF never reads it
    assert list(FIELD) == list(MATERIAL_FIELDS)


# --------------------------------------------------------------------------------------------
# the typed classes spell the same fields, in the table's order


def test_materials_has_one_array_per_field_then_the_models():
    names = [f.name for f in dataclasses.fields(Materials)]
    assert names == ["names", *MATERIAL_FIELDS, *MATERIAL_MODELS]


def test_device_materials_has_one_array_per_field():
    assert DeviceMaterials._fields == MATERIAL_FIELDS


def test_surface_material_has_the_bsdf_fields_then_the_model_ids():
    assert SurfaceMaterial._fields == BSDF_FIELDS + MATERIAL_MODELS


def test_the_fit_knows_every_field():
    # every material field, and the views' gains (not a material field)
    assert DEFAULT_RANGES == {f.name: f.fit_range for f in MATERIAL_TABLE} | {"gain": GAIN_RANGE}
    assert set(STEP_SCALE) == set(MATERIAL_FIELDS) | {"gain"}  # coords.py's step sizes, in internal coordinates


# --------------------------------------------------------------------------------------------
# the loader and the parameter vectors follow the table


def test_a_field_left_out_is_its_default():
    m = parse_scene(scene({"plain": {}}), FILE).materials
    for f in MATERIAL_TABLE:
        a = getattr(m, f.name)
        assert a.dtype.name == "float32" and a.shape == (1, *f.shape), f.name
        assert (a == f.default).all(), f.name


def test_the_environment_row_is_the_defaults_but_emission():
    m = parse_scene(scene({"plain": {}}, environment={"radiance": [1.0, 2.0, 3.0]}), FILE).materials
    row = m.index(ENVIRONMENT_MATERIAL)
    for f in MATERIAL_TABLE:
        want = [1.0, 2.0, 3.0] if f.name == "emission" else f.default
        assert (getattr(m, f.name)[row] == want).all(), f.name


@pytest.mark.parametrize("spec", MATERIAL_TABLE, ids=lambda f: f.name)
def test_the_loader_checks_each_fields_range(spec):
    r = spec.file_range
    outside = [r.lo if r.open_lo else r.lo - 0.5] + ([r.hi + 0.5] if math.isfinite(r.hi) else [])
    for x in outside:
        with pytest.raises(SceneError) as info:
            parse_scene(scene({"m": {spec.name: x}}), FILE)
        assert info.value.field == f"materials.m.{spec.name}"
    inside = [r.lo + 0.25] + ([] if r.open_lo else [r.lo]) + ([r.hi] if math.isfinite(r.hi) else [])
    for x in inside:
        m = parse_scene(scene({"m": {spec.name: x}}), FILE).materials
        assert (getattr(m, spec.name)[0] == x).all(), (spec.name, x)
    if spec.colour:
        m = parse_scene(scene({"m": {spec.name: [inside[0]] * 3}}), FILE).materials
        assert getattr(m, spec.name).shape == (1, 3)
    else:
        with pytest.raises(SceneError, match="must be a number"):
            parse_scene(scene({"m": {spec.name: [inside[0]] * 3}}), FILE)


def test_a_parameter_has_its_fields_size():
    m = parse_scene(scene({"m": {}}), FILE).materials
    params = parse_params([f"m.{n}" for n in MATERIAL_FIELDS], m)
    assert [p.size for p in params] == [f.size for f in MATERIAL_TABLE]
