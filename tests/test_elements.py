"""The element-type registry (derive/elements.py): every type reads, derives and prints from its entry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from derive.elements import ELEMENT_TYPES
from derive.errors import SpecError
from derive.spec import load_spec
from halfcar_opt.model import load_model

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
    np.testing.assert_allclose(xdot, [0.3, 0.1, (-50 * 0.01 + 7) / 2, (50 * 0.02 - 7) / 3], rtol=1e-14)
    dv = model.port_kinematics(x[:, None], np.zeros((0, 1)), p)[:, 0]
    np.testing.assert_allclose(dv, [-0.03, -0.2], rtol=1e-14)


def test_actuator_with_a_force_law_is_refused_as_a_port_with_force(tmp_path):
    text = ACTIVE.replace('bottom = "y2"\n[outputs]', 'bottom = "y2"\nport = true\nforce = "1"\n[outputs]')
    with pytest.raises(SpecError, match="give either 'force' or 'port = true'"):
        load_spec(write(tmp_path, text))
