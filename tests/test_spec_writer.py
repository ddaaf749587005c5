"""derive.spec_writer: what it writes, load_spec reads back as the same spec."""

import dataclasses
import math
import tomllib

import pytest

from derive import SPEC_DIR
from derive.spec import load_spec
from derive.spec_writer import spec_to_toml, toml_table, toml_value


def _fields(spec) -> dict:
    """The spec's content: everything but where it was read from (path, hash, source text)."""
    return {
        f.name: getattr(spec, f.name)
        for f in dataclasses.fields(spec)
        if f.name not in ("path", "sha256", "source_lines")
    }


@pytest.mark.parametrize("name", sorted(p.stem for p in SPEC_DIR.glob("*.toml")))
def test_write_then_load_spec_gives_the_same_spec(tmp_path, name):
    original = load_spec(name)
    data = tomllib.loads(original.path.read_text(encoding="utf-8"))
    path = tmp_path / f"{name}.toml"
    path.write_text(spec_to_toml(data, header=f"rewritten {name}\nsecond line"), encoding="utf-8")
    back = load_spec(path)
    assert _fields(back) == _fields(original)
    assert tomllib.loads(path.read_text(encoding="utf-8")) == data  # the data too, key for key


def test_values_and_refusals():
    assert toml_value('a "quoted"\nline') == '"a \\"quoted\\"\\nline"'
    assert tomllib.loads("x = " + toml_value({"a": [1, 2.5, True], "b": "s"})) == {
        "x": {"a": [1, 2.5, True], "b": "s"}
    }
    back = tomllib.loads(toml_table({"lo": -math.inf, "n": math.nan, "t": (1.0, 2.0)}))
    assert back["lo"] == -math.inf and math.isnan(back["n"]) and back["t"] == [1.0, 2.0]
    with pytest.raises(ValueError, match="non-finite"):
        spec_to_toml({"parameters": {"k": {"value": math.nan}}})
    with pytest.raises(TypeError, match="cannot write"):
        toml_value(object())
