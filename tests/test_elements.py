"""The element-type registry (derive/elements.py): every type reads, derives and prints from its entry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from derive.elements import ELEMENT_TYPES
from derive.errors import SpecError
from derive.spec import load_spec
from halfcar_opt.engine.model import load_model

# Two masses, a spring between them and an active actuator (the recipe's example entry).
ACTIVE = """
[model]
name = "active"
[parameters]
m1 = { value = 2.0 }
m2 = { value = 3.0 }
k = { value = 50.0 }
[coordinates]
y1 = { unit = "m" }
y2 = { unit = "m" }
[bodies.one]
mass = "m1"
z = "y1"
[bodies.two]
mass = "m2"
z = "y2"
[elements.spring]
type = "spring"
top = "y1"
bottom = "ground"
force = "k*d"
[elements.spring2]
type = "spring"
top = "y2"
bottom = "ground"
force = "k*d"
[elements.push]
type = "actuator"
top = "y1"
bottom = "y2"
[outputs]
F = { expr = "F_push", unit = "N" }
"""


def write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_every_registered_type_has_a_description_and_its_keys():
    for name, kind in ELEMENT_TYPES.items():
        assert kind.name == name and kind.description
        assert {"type", "force", "port"} <= kind.keys
        assert ({"top", "bottom"} <= kind.keys) == kind.two_point


def test_actuator_is_a_port_that_pushes_top_up_and_bottom_down(tmp_path):
    """The recipe's example entry: a force port between two bodies, Newton's third law."""
    model = load_model(write(tmp_path, ACTIVE))
    assert model.ports == ["push"] and model.port_types == ["actuator"]
    assert model.module.PORT_KINEMATICS == ("d_push", "v_push")
    p = model.param_defaults
    x = np.array([0.01, -0.02, 0.3, 0.1])
    xdot = model.rhs(x[:, None], np.zeros((0, 1)), np.array([[7.0]]), p)[:, 0]
    # m1 y1'' = -k y1 + F, m2 y2'' = -k y2 - F (d = y2 - y1, F > 0 pushes top = y1 up)
    np.testing.assert_allclose(
        xdot, [0.3, 0.1, (-50 * 0.01 + 7) / 2, (50 * 0.02 - 7) / 3], rtol=1e-14
    )
    dv = model.port_kinematics(x[:, None], np.zeros((0, 1)), p)[:, 0]
    np.testing.assert_allclose(dv, [-0.03, -0.2], rtol=1e-14)


def test_actuator_with_a_force_law_is_refused_as_a_port_with_force(tmp_path):
    text = ACTIVE.replace(
        'bottom = "y2"\n[outputs]', 'bottom = "y2"\nport = true\nforce = "1"\n[outputs]'
    )
    with pytest.raises(SpecError, match="give either 'force' or 'port = true'"):
        load_spec(write(tmp_path, text))


QUARTERCAR = Path(__file__).resolve().parents[1] / "derive" / "specs" / "quartercar.toml"
STOP = """[elements.stop]
type = "spring"
top = "y_b"
bottom = "y_w"
force = "k_s*max(d - 0.05, 0)"

[elements.tyre]"""


def test_one_sided_element_loaded_at_rest_is_named_with_its_load(tmp_path):
    """A bump stop written "from ride height" (5 cm gap, but the static deflection is 7.8 cm)."""
    text = (
        QUARTERCAR.read_text()
        .replace("[elements.tyre]", STOP)
        .replace("[coordinates]", 'k_s = { value = 1.0e6, unit = "N/m" }\n\n[coordinates]')
    )
    with pytest.warns(
        UserWarning, match=r"element 'stop' has a one-sided law and carries ([0-9.]+) N at rest"
    ) as rec:
        model = load_model(write(tmp_path, text))
    load = float(str(rec[0].message).split("carries ")[1].split(" N")[0])
    M, k = (
        model.param_defaults[model.param_names.index("M")],
        model.param_defaults[model.param_names.index("k")],
    )
    d = (M * 9.81 + 1e6 * 0.05) / (k + 1e6)  # the stop engaged: k d + k_s (d - gap) = M g
    assert load == pytest.approx(1e6 * (d - 0.05), rel=1e-5)
    # shifted by the static deflection, the same stop is unloaded at rest: no warning
    shifted = text.replace("max(d - 0.05, 0)", f"max(d - {float(M * 9.81 / k + 0.05)!r}, 0)")
    assert not load_model(write(tmp_path, shifted, "shifted.toml")).rest_loads(model.param_defaults)


def test_unilateral_tyre_carrying_the_weight_is_not_a_warning(tmp_path):
    text = QUARTERCAR.read_text().replace('force = "k_t*d"', 'force = "max(k_t*d, 0)"')
    model = load_model(write(tmp_path, text))
    assert model.module.ONE_SIDED == () and model.rest_loads(model.param_defaults) == []
