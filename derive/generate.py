"""Write or check ``generated/<model>/`` for a spec: every backend's files, byte for byte."""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import generated
from derive import SPEC_DIR
from derive.backends import Backend, c, markdown, python
from derive.backends.common import NonFiniteExpression
from derive.errors import SpecError
from derive.lagrange import Derived, derive
from derive.names import py_comment
from derive.spec import Spec, load_spec

GENERATED_DIR = Path(generated.__file__).resolve().parent
#: Every target, one module each (docs/architecture.md, "New code-generation target").
BACKENDS: tuple[Backend, ...] = (python, c, markdown)


@dataclass
class Generation:
    """The files generated for one spec, relative to the output directory, and the time taken [s]."""

    spec: Spec
    derived: Derived
    files: dict[str, str]
    seconds: float


def derive_code_digest() -> str:
    """SHA-256 of the derivation's own source (derive/**/*.py): generated code depends on it too."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def shipped_specs() -> list[Path]:
    """The specs in ``derive/specs``, sorted by name."""
    return sorted(SPEC_DIR.glob("*.toml"))


def generate(spec_path: str | Path) -> Generation:
    """Derive a spec and render every backend (nothing is written)."""
    start = time.perf_counter()
    spec = load_spec(spec_path)
    derived = derive(spec)
    spec_file = spec.path.name
    files = {
        f"{spec.name}/__init__.py": f'"""Generated model `{spec.name}`: do not edit."""\n\n# spec file: {py_comment(spec_file)}\n'
    }
    for backend in BACKENDS:
        try:
            rendered = backend.render(derived, spec_file)
        except NonFiniteExpression as exc:
            raise SpecError(
                f"{spec.path}: {exc}: check divisions and constants of the spec"
            ) from None
        for name, text in rendered.items():
            files[f"{spec.name}/{name}"] = text
    return Generation(spec, derived, files, time.perf_counter() - start)


def write(gen: Generation, out_dir: Path = GENERATED_DIR) -> list[Path]:
    """Write the generated files (only those whose content changed); returns the paths written."""
    written = []
    for rel, text in gen.files.items():
        path = out_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
            written.append(path)
    return written


def stale_files(gen: Generation, out_dir: Path = GENERATED_DIR) -> list[Path]:
    """Files that are missing or differ from what the spec generates now, plus unexpected extras."""
    stale = []
    for rel, text in gen.files.items():
        path = out_dir / rel
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            stale.append(path)
    model_dir = out_dir / gen.spec.name
    if model_dir.is_dir():
        expected = {out_dir / rel for rel in gen.files}
        stale += sorted(
            p
            for p in model_dir.iterdir()
            if p.is_file() and p not in expected and p.suffix in {".py", ".c", ".h", ".md"}
        )
    return stale
