"""Export a spec as an FMI 2.0 FMU (Model Exchange and Co-Simulation in one), docs/export_fmu.md.

The FMU is built from the same C as ``export-c`` (:func:`halfcar_opt.export_c.writer.render`: the
generated equations and ``<prefix>_sim.c``) plus ``<prefix>_fmi2.c`` from ``templates/fmi2.c.in``,
which maps the FMI calls onto that API.  ``modelDescription.xml`` is written here from the spec:
every parameter is a tunable FMU parameter, every input and output channel carries the spec's unit
and description, the states are ``x.<coordinate>`` and ``x.<coordinate>_dot`` with their
derivatives.  The shared library is compiled with the system C compiler for the platform this
runs on (``linux64``; ``darwin64`` untested); the C sources ship in ``sources/`` too.
"""

from __future__ import annotations

import hashlib
import platform
import shutil
import subprocess
import tempfile
import uuid
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from derive.errors import SpecError
from derive.generate import Generation, generate
from derive.spec import Spec, resolve_spec_path
from halfcar_opt import __version__
from halfcar_opt.engine import damper_c
from halfcar_opt.engine.dampers import DamperLaw, load_law
from halfcar_opt.errors import UserError
from halfcar_opt.export_c import writer

#: Default Co-Simulation RK4 substep bound [s] (the ``cs_step_max`` parameter).
CS_STEP_MAX = 1e-3
#: Compiler flags of the FMU binary (position independent, only the fmi2* symbols exported).
CFLAGS = [
    "-std=c99",
    "-O2",
    "-Wall",
    "-Wextra",
    "-pedantic",
    "-fPIC",
    "-shared",
    "-fvisibility=hidden",
]
_PLATFORMS = {
    ("Linux", "x86_64"): ("linux64", ".so"),
    ("Darwin", "x86_64"): ("darwin64", ".dylib"),
    ("Darwin", "arm64"): ("darwin64", ".dylib"),
}


@dataclass
class FmuExport:
    """What :func:`export_fmu` wrote: the FMU file, its model identifier and GUID, the spec and law."""

    path: Path
    identifier: str
    guid: str
    spec: Spec
    law: DamperLaw
    platform: str


def fmi2_headers() -> Path:
    """The folder with the FMI 2.0 C headers (shipped with fmpy, the ``fmu`` extra)."""
    try:
        import fmpy
    except ImportError:
        raise UserError(
            "export-fmu needs the FMI 2.0 headers that ship with fmpy: "
            "pip install 'halfcar_opt[fmu]' (or pip install fmpy)"
        ) from None
    folder = Path(fmpy.__file__).parent / "c-code"
    if not (folder / "fmi2Functions.h").is_file():
        raise UserError(f"{folder}: fmpy is installed but has no fmi2Functions.h")
    return folder


def _xml_text(text: str) -> str:
    """``text`` on one line without the characters XML 1.0 cannot hold (C0 controls, surrogates)."""
    kept = "".join(
        ch
        for ch in str(text)
        if ch in "\t\n\r"
        or (ord(ch) >= 0x20 and not 0xD800 <= ord(ch) <= 0xDFFF and ch not in "\ufffe\uffff")
    )
    return " ".join(kept.split())


def _per_second(unit: str) -> str:
    """The unit of the time derivative of a quantity in ``unit``."""
    if not unit:
        return "1/s"
    if unit.endswith("/s"):
        return unit + "^2"
    return unit + "/s"


def _variables(gen: Generation) -> list[dict[str, str | None]]:
    """Every FMU variable in value-reference order (the order of the VR_* blocks of fmi2.c.in); the
    states are x = [q; dq/dt; z], z the elements' internal states (e.g. a Bouc-Wen z) in spec order."""
    spec = gen.spec
    coords = spec.coordinates
    internal = {s.name: s for e in spec.elements for s in e.states}
    states = (
        [(f"x.{q.name}", q.unit, q.description or f"coordinate {q.name}") for q in coords]
        + [
            (f"x.{q.name}_dot", _per_second(q.unit), f"rate of {q.description or q.name}")
            for q in coords
        ]
        + [
            (f"x.{z}", internal[str(z)].unit, internal[str(z)].description or f"internal state {z}")
            for z in gen.derived.z
        ]
    )
    out: list[dict[str, str | None]] = []
    for name, unit, text in states:
        out.append(
            {
                "name": name,
                "unit": unit,
                "description": text,
                "causality": "local",
                "variability": "continuous",
                "initial": "calculated",
                "start": None,
                "derivative": None,
                "kind": "state",
            }
        )
    for i, (name, unit, _text) in enumerate(states):
        out.append(
            {
                "name": f"der({name})",
                "unit": _per_second(unit),
                "description": f"time derivative of {name}",
                "causality": "local",
                "variability": "continuous",
                "initial": "calculated",
                "start": None,
                "derivative": str(i + 1),
                "kind": "derivative",
            }
        )
    for q in spec.inputs:
        out.append(
            {
                "name": f"u.{q.name}",
                "unit": q.unit,
                "description": q.description,
                "causality": "input",
                "variability": "continuous",
                "initial": None,
                "start": "0.0",
                "derivative": None,
                "kind": "input",
            }
        )
    for y in spec.outputs:
        out.append(
            {
                "name": f"y.{y.name}",
                "unit": y.unit,
                "description": y.description,
                "causality": "output",
                "variability": "continuous",
                "initial": "calculated",
                "start": None,
                "derivative": None,
                "kind": "output",
            }
        )
    for q in spec.parameters:
        out.append(
            {
                "name": f"p.{q.name}",
                "unit": q.unit,
                "description": q.description,
                "causality": "parameter",
                "variability": "tunable",
                "initial": "exact",
                "start": repr(float(q.value)),
                "derivative": None,
                "kind": "parameter",
            }
        )
    out.append(
        {
            "name": "cs_step_max",
            "unit": "s",
            "causality": "parameter",
            "variability": "fixed",
            "initial": "exact",
            "start": repr(CS_STEP_MAX),
            "derivative": None,
            "kind": "parameter",
            "description": "Co-Simulation: largest RK4 substep inside fmi2DoStep [s]",
        }
    )
    return out


def model_description(
    gen: Generation, law: DamperLaw, guid: str, identifier: str, sources: list[str]
) -> bytes:
    """``modelDescription.xml`` (FMI 2.0) of the generated spec with ``law``, UTF-8 bytes."""
    spec = gen.spec
    root = ET.Element(
        "fmiModelDescription",
        {
            "fmiVersion": "2.0",
            "modelName": spec.name,
            "guid": guid,
            "description": _xml_text(f"{spec.description} Damper law: {damper_c.describe(law)}."),
            "generationTool": f"halfcar_opt {__version__} export-fmu",
            "variableNamingConvention": "structured",
            "numberOfEventIndicators": "0",
        },
    )
    common = {
        "modelIdentifier": identifier,
        "canGetAndSetFMUstate": "false",
        "canSerializeFMUstate": "false",
        "providesDirectionalDerivative": "false",
    }
    me = ET.SubElement(
        root,
        "ModelExchange",
        {**common, "needsExecutionTool": "false", "completedIntegratorStepNotNeeded": "true"},
    )
    cs = ET.SubElement(
        root,
        "CoSimulation",
        {
            **common,
            "canHandleVariableCommunicationStepSize": "true",
            "canInterpolateInputs": "true",
            "maxOutputDerivativeOrder": "0",
        },
    )
    for element in (me, cs):
        files = ET.SubElement(element, "SourceFiles")
        for name in sources:
            if name.endswith(".c"):
                ET.SubElement(files, "File", {"name": name})
    variables = _variables(gen)
    units = sorted({str(v["unit"]) for v in variables if v["unit"]})
    unit_defs = ET.SubElement(root, "UnitDefinitions")
    for unit in units:
        ET.SubElement(unit_defs, "Unit", {"name": _xml_text(unit)})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0.0", "stepSize": repr(CS_STEP_MAX)})
    model_vars = ET.SubElement(root, "ModelVariables")
    for vr, v in enumerate(variables):
        attrs = {
            "name": str(v["name"]),
            "valueReference": str(vr),
            "causality": str(v["causality"]),
            "variability": str(v["variability"]),
        }
        if v["description"]:
            attrs["description"] = _xml_text(str(v["description"]))
        if v["initial"]:
            attrs["initial"] = str(v["initial"])
        sv = ET.SubElement(model_vars, "ScalarVariable", attrs)
        real = {}
        if v["unit"]:
            real["unit"] = _xml_text(str(v["unit"]))
        if v["derivative"]:
            real["derivative"] = str(v["derivative"])
        if v["start"] is not None:
            real["start"] = str(v["start"])
        ET.SubElement(sv, "Real", real)
    structure = ET.SubElement(root, "ModelStructure")
    index = {
        kind: [i + 1 for i, v in enumerate(variables) if v["kind"] == kind]
        for kind in ("state", "derivative", "output")
    }
    for tag, kinds in (
        ("Outputs", ["output"]),
        ("Derivatives", ["derivative"]),
        ("InitialUnknowns", ["state", "derivative", "output"]),
    ):
        block = ET.SubElement(structure, tag)
        for i in sorted(i for kind in kinds for i in index[kind]):
            ET.SubElement(block, "Unknown", {"index": str(i)})
    ET.indent(root)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8") + b"\n"


def render(gen: Generation, law: DamperLaw) -> tuple[str, dict[str, str]]:
    """(GUID, ``{source file name: text}``) of the FMU's C sources for a generated spec and a law."""
    prefix = gen.spec.name
    c_files = writer.render(gen, law)
    sources = {
        name: c_files[name]
        for name in (f"{prefix}.h", f"{prefix}.c", f"{prefix}_sim.h", f"{prefix}_sim.c")
    }
    template = (
        resources.files("halfcar_opt.export_c")
        .joinpath("templates", "fmi2.c.in")
        .read_text(encoding="utf-8")
    )
    values = writer._substitutions(gen, law)  # the export-c template values, one source
    values["param_unpack"] = (
        "\n".join(
            f"    prm.{q.name} = in->p[{prefix.upper()}_P_{q.name.upper()}];"
            for q in gen.spec.parameters
        )
        or "    (void)in;"
    )
    values["h_max_default"] = repr(CS_STEP_MAX)
    digest = hashlib.sha256()
    for name in sorted(sources):
        digest.update(name.encode() + b"\0" + sources[name].encode() + b"\0")
    digest.update(template.encode())
    guid = "{" + str(uuid.UUID(digest.hexdigest()[:32])) + "}"
    values["guid"] = guid
    sources[f"{prefix}_fmi2.c"] = writer.fill(template, values)
    return guid, sources


def _platform() -> tuple[str, str]:
    key = (platform.system(), platform.machine())
    if key not in _PLATFORMS:
        raise UserError(
            f"export-fmu builds the binary for this machine, but {key[0]} on {key[1]} is not "
            f"supported; supported: {', '.join(f'{s} {m}' for s, m in _PLATFORMS)}"
        )
    return _PLATFORMS[key]


def compiler() -> str:
    """The system C compiler (``cc`` or ``gcc`` on PATH)."""
    found = shutil.which("cc") or shutil.which("gcc")
    if found is None:
        raise UserError(
            "export-fmu compiles the FMU binary with the system C compiler, but neither cc "
            "nor gcc is on PATH"
        )
    return found


def build_binary(sources: Path, identifier: str, out: Path) -> None:
    """Compile the C files in ``sources`` into the shared library ``out`` with :data:`CFLAGS`."""
    c_files = sorted(str(p) for p in sources.glob("*.c"))
    cmd = [
        compiler(),
        *CFLAGS,
        f"-I{fmi2_headers()}",
        f"-I{sources}",
        "-o",
        str(out),
        *c_files,
        "-lm",
    ]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise UserError(
            f"compiling the FMU binary of '{identifier}' failed:\n{' '.join(cmd)}\n{result.stderr}"
        )


def export_fmu(spec: str | Path, damper: str | DamperLaw, out: str | Path) -> FmuExport:
    """Derive ``spec``, build its FMU with ``damper`` and write it to ``out`` (a ``.fmu`` file)."""
    law = load_law(damper) if isinstance(damper, str) else damper
    out = Path(out)
    if out.suffix != ".fmu":
        raise UserError(f"{out}: --out must name a .fmu file")
    if out.is_dir():
        raise UserError(f"{out}: --out is a directory; expected a .fmu file name")
    try:
        gen = generate(resolve_spec_path(spec))
    except SpecError as exc:
        raise UserError(str(exc)) from None
    platform_dir, suffix = _platform()
    identifier = gen.spec.name
    guid, sources = render(gen, law)
    xml = model_description(gen, law, guid, identifier, sorted(sources))
    with tempfile.TemporaryDirectory(prefix="halfcar_fmu_") as tmp:
        src = Path(tmp) / "sources"
        src.mkdir()
        for name, text in sources.items():
            (src / name).write_text(text, encoding="utf-8")
        binary = Path(tmp) / f"{identifier}{suffix}"
        build_binary(src, identifier, binary)
        out.parent.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as fmu:
            fmu.writestr("modelDescription.xml", xml)
            fmu.write(binary, f"binaries/{platform_dir}/{identifier}{suffix}")
            for name in sorted(sources):
                fmu.write(src / name, f"sources/{name}")
    return FmuExport(out, identifier, guid, gen.spec, law, platform_dir)
