"""The model file, parameter names, ties and the parameterisation map."""

from __future__ import annotations

import numpy as np
import pytest

from calib.model import (PARAMETER_NAMES, ModelError, default_model, load_file, load_string,
                         parse_param_list)

from pathlib import Path

# The steering copy of the spec, beside the repository (as on CI); the values are
# checked below in any case.
SPEC_TOML = Path(__file__).resolve().parents[2] / "shared/spec/reference-shoulder.toml"


def _blueprint_text(model) -> str:
    from importlib import resources
    return resources.files("calib").joinpath("data/reference-shoulder.toml").read_text()


def test_shipped_model_matches_the_spec_blueprint(model):
    import tomllib
    if SPEC_TOML.exists():
        spec = tomllib.loads(SPEC_TOML.read_text())
        assert tomllib.loads(_blueprint_text(model)) == spec
    v = model.values
    assert (v["A1x"], v["A2x"], v["A2y"]) == (68.7, -28.8, 62.4)
    assert (v["A3x"], v["A3y"], v["A4x"]) == (28.8, -62.4, -68.7)
    assert model.tied
    assert np.allclose(model.gains, 3.75) and np.allclose(model.offsets, 97.0)
    assert model.counts_max == 4095 and model.rate_hz == 20
    # k1 = |B1|, k2 = |B2|, k3 = |B1 - B2|, all about 89.4 mm (spec comment)
    assert np.allclose([v["k1"], v["k2"], v["k3"]], 89.4, atol=0.05)


def test_plate_points_reproduce_the_blueprint_home_pose(model):
    g = model.geometry()
    assert np.allclose(g.b1, [24.09, 37.65, 77.42])
    assert np.allclose(g.b2, [-24.09, -37.65, 77.42])


def test_noise_in_mm_is_about_015(model):
    # field notes: 40 mV at 3.75 mm/V is about 0.15 mm per sample
    assert np.allclose(model.noise_mm, 0.15, atol=0.002)


def test_ties_follow_the_blueprint_assumptions(model):
    m = model.with_values({"A1x": 69.0, "A2x": -28.9, "A2y": 62.2})
    assert m.values["A4x"] == -69.0
    assert (m.values["A3x"], m.values["A3y"]) == (28.9, -62.2)
    broken = model.with_values({"A2x": -28.9, "A3x": 30.0})
    assert broken.values["A3x"] == 30.0


def test_parameterization_maps_fitted_values_through_ties(model):
    p = model.parameterization(("d01", "A1x", "A2y"))
    full = p.full(np.array([96.8, 69.0, 62.2]))
    idx = {n: i for i, n in enumerate(PARAMETER_NAMES)}
    assert full[idx["d01"]] == 96.8 and full[idx["A4x"]] == -69.0 and full[idx["A3y"]] == -62.2
    assert full[idx["A3x"]] == 28.8               # A2x was not fitted: stays
    assert np.allclose(p.full(p.x0), model.full_vector())
    assert p.apply(model, np.array([96.8, 69.0, 62.2])).values["A4x"] == -69.0


def test_param_list_groups_and_errors():
    assert parse_param_list("offsets,geometry") == (
        "d01", "d02", "d03", "d04", "A1x", "A2x", "A2y")
    assert parse_param_list("d03, S3,d03") == ("d03", "S3")
    with pytest.raises(ValueError, match="unknown parameter 'd05'"):
        parse_param_list("offsets,d05")


@pytest.mark.parametrize("edit, key", [
    (lambda t: t.replace("A1 = [68.7, 0.0, 0.0]", "A1 = [68.7, 0.0]"), "geometry.A1"),
    (lambda t: t.replace("gain_mm_per_V = [3.75, 3.75, 3.75, 3.75]",
                         'gain_mm_per_V = [3.75, "x", 3.75, 3.75]'), "sensors.gain_mm_per_V"),
    (lambda t: t.replace("bits = 12", "bitz = 12"), "adc.bitz"),
    (lambda t: t.replace("rate_hz = 20", "rate_hz = -20"), "acquisition.rate_hz"),
    (lambda t: t.replace("offset_mm = [97.0, 97.0, 97.0, 97.0]\n", ""), "sensors.offset_mm"),
])
def test_bad_model_file_names_the_key(model, tmp_path, edit, key):
    bad = tmp_path / "bad.toml"
    bad.write_text(edit(_blueprint_text(model)))
    with pytest.raises(ModelError) as err:
        load_file(bad)
    msg = str(err.value)
    assert str(bad) in msg and key in msg and "\n" not in msg


def test_toml_syntax_error_names_file_and_line(tmp_path):
    bad = tmp_path / "syntax.toml"
    bad.write_text("[geometry]\nA1 = [1, 2]\nA2 == 3\n")
    with pytest.raises(ModelError, match=r"syntax\.toml.*line 3"):
        load_file(bad)


def test_asymmetric_geometry_is_untied(model):
    text = _blueprint_text(model).replace("A4 = [-68.7, 0.0, 0.0]", "A4 = [-69.5, 0.3, 0.0]")
    m = load_string(text)
    assert not m.tied
    assert m.with_values({"A1x": 70.0}).values["A4x"] == -69.5
    with pytest.raises(ModelError, match="geometry.symmetric"):
        load_string(text.replace("[geometry]", "[geometry]\nsymmetric = true"))


def test_default_model_is_the_package_copy():
    assert default_model().source == "reference-shoulder.toml"
