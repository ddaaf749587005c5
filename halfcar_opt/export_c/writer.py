"""Write the standalone C99 library of a spec: generated equations, API wrapper, example, build files.

The model equations are the C backend of the derive pipeline (``derive.generate.generate``: the
spec is derived and rendered on every export, so the C is always the spec's own, never re-typed).
This module adds, from the templates in ``templates/``: ``<prefix>_sim.h/.c`` (parameter and
state structs, static equilibrium, the damper law from :mod:`halfcar_opt.engine.damper_c`, one RK4 step, the
reported channels), ``example.c`` (CSV in, CSV out), a ``Makefile`` and a ``CMakeLists.txt``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from derive.errors import SpecError
from derive.generate import Generation, generate
from derive.names import c_comment, c_string, identifier
from derive.spec import Spec, resolve_spec_path
from halfcar_opt.engine import damper_c
from halfcar_opt.engine.dampers import DamperLaw, load_law
from halfcar_opt.errors import UserError

_PLACEHOLDER = re.compile(r"\$\{(\w+)\}")
_TEMPLATES = {
    "sim.h.in": "{prefix}_sim.h",
    "sim.c.in": "{prefix}_sim.c",
    "example.c.in": "example.c",
    "Makefile.in": "Makefile",
    "CMakeLists.txt.in": "CMakeLists.txt",
}


@dataclass
class Export:
    """What :func:`export_c` wrote: the model prefix, the law and the files (in ``out_dir``)."""

    prefix: str
    spec: Spec
    law: DamperLaw
    out_dir: Path
    files: list[Path]


def fill(template: str, values: Mapping[str, str]) -> str:
    """Replace every ``${name}`` in ``template``; an unknown name is a KeyError (a template bug)."""

    def value(match: re.Match[str]) -> str:
        if match.group(1) not in values:
            raise KeyError(f"template placeholder {match.group(0)} has no value")
        return values[match.group(1)]

    return _PLACEHOLDER.sub(value, template)


def _substitutions(gen: Generation, law: DamperLaw) -> dict[str, str]:
    spec = gen.spec
    prefix, up = spec.name, spec.name.upper()
    fields, defaults, pack = [], [], []
    for q in spec.parameters:
        unit = f"[{q.unit}] " if q.unit else ""
        name = identifier(q.name)
        fields.append(
            f"    double {name};  /**< {c_comment(unit + q.description)} (default {q.value!r}) */"
        )
        defaults.append(f"    prm.{name} = {up}_P_DEFAULT[{up}_P_{name.upper()}];")
        pack.append(f"    p[{up}_P_{name.upper()}] = prm->{name};")
    if spec.ports:
        forces = [
            f"    double dv[2 * {up}_NF];  /* per port: deflection [m], deflection velocity [m/s] */",
            f"    {prefix}_port_kinematics(x, u, p, dv);",
        ]
        for e in spec.ports:
            idx = f"{up}_F_{identifier(e.name).upper()}"
            if e.type == "damper":
                forces.append(f"    F[{idx}] = damper_law(dv[2 * {idx} + 1]);")
            else:
                forces.append(f"    F[{idx}] = 0.0;  /* {e.type} port: zero force */")
    else:
        forces = [
            "    (void)x;",
            "    (void)u;",
            "    (void)p;",
            "    (void)F;  /* the model has no ports */",
        ]
    inputs = ", ".join(q.name for q in spec.inputs) or "none"
    prototypes = re.findall(
        rf"^void ({prefix}_\w+)(\(.*\));$", gen.files[f"{prefix}/{prefix}.h"], flags=re.M
    )
    # renamed, and declared static inline before their definitions (which then have internal
    # linkage, C99 6.2.2): gcc inlines them into the RK4 step instead of calling them four times
    private = [f"#define {name} {name}_in_sim_" for name, _ in prototypes]
    private += [f"static inline void {name}{args};" for name, args in prototypes]
    private.append(f'#include "{prefix}.c"')
    return {
        "prefix": prefix,
        "PREFIX": up,
        "spec_file": c_comment(gen.spec.path.name),
        "spec_sha": spec.sha256,
        "description": c_comment(spec.description),
        "damper": c_comment(damper_c.describe(law)),
        "damper_name": c_string(law.name),
        "damper_rule": c_string(law.outside),
        "damper_law": damper_c.render(law, prefix),
        "param_fields": "\n".join(fields),
        "param_defaults": "\n".join(defaults),
        "param_pack": "\n".join(pack) or "    (void)prm;\n    (void)p;",
        "port_forces": "\n".join(forces),
        "port_names": ", ".join(c_string(e.name) for e in spec.ports) or '""',
        "port_is_damper": ", ".join(str(int(e.type == "damper")) for e in spec.ports) or "0",
        "equilibrium_method": "closed form"
        if gen.derived.equilibrium is not None
        else "Newton's method from q = 0, at most 50 iterations",
        "input_columns": c_comment(inputs),
        "private_model": "\n".join(private),
    }


def render(gen: Generation, law: DamperLaw) -> dict[str, str]:
    """``{file name: text}`` of the whole export for a generated spec and a damper law."""
    prefix = gen.spec.name
    values = _substitutions(gen, law)
    files = {
        f"{prefix}.h": gen.files[f"{prefix}/{prefix}.h"],
        f"{prefix}.c": gen.files[f"{prefix}/{prefix}.c"],
    }
    folder = resources.files("halfcar_opt.export_c").joinpath("templates")
    for template, name in _TEMPLATES.items():
        files[name.format(prefix=prefix)] = fill(
            folder.joinpath(template).read_text(encoding="utf-8"), values
        )
    return files


def export_c(spec: str | Path, damper: str | DamperLaw, out_dir: str | Path) -> Export:
    """Derive ``spec`` (shipped name or path) and write its C99 library with ``damper`` to ``out_dir``."""
    law = load_law(damper) if isinstance(damper, str) else damper
    try:
        gen = generate(resolve_spec_path(spec))
    except SpecError as exc:
        raise UserError(str(exc)) from None
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: --out must be a directory, but this is a file")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in render(gen, law).items():
        path = out / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return Export(gen.spec.name, gen.spec, law, out, written)
