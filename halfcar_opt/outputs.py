"""Where commands write, checked before they compute: no output is ever lost (docs: README).

The rule every command follows:

* an existing output file, or a non-empty output folder, is never overwritten unless the user
  gives ``--force`` (then files of the same name are replaced; other files stay);
* a default output folder is named after the command (``paper_out/``); when that exists and is
  not empty, the next free ``paper_out-2/``, ``paper_out-3/`` ... is used and the command says so;
* every path is checked (:func:`check_file`, :func:`check_folder`) before any computation;
* files are written atomically: into a temporary name beside the target, renamed on success
  (:func:`atomic_file`); folders are filled in a staging folder beside the target and moved in
  at the end (:func:`staged_folder`), so an interrupted run leaves only a ``.*.partial-PID``
  entry, never a half-written result under the real name.
"""

from __future__ import annotations

import argparse
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from halfcar_opt.errors import UserError


def cache_dir() -> Path:
    """The user cache (``$HALFCAR_OPT_CACHE`` or ``~/.cache/halfcar_opt``): models derived from user
    specs, compiled kernels, JIT scratch files, ``derive`` output outside a source checkout."""
    root = os.environ.get("HALFCAR_OPT_CACHE") or Path.home() / ".cache" / "halfcar_opt"
    return Path(root)


#: Figure formats matplotlib can write (by file extension), checked before a run.
PLOT_FORMATS = ("png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff", "webp")


def add_force_option(
    p: argparse.ArgumentParser, names: tuple[str, ...] = ("--force", "--overwrite")
) -> None:
    """Add ``--force`` (alias ``--overwrite``; ``fit damper``, whose ``--force`` names the force
    column, has only ``--overwrite``) as ``args.overwrite``: allow replacing existing outputs."""
    p.add_argument(
        *names,
        dest="overwrite",
        action="store_true",
        help="overwrite existing output files / write into a non-empty output folder "
        "(default: refuse, nothing is lost)",
    )


def _nonempty_dir(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def _check_parent(path: Path, option: str) -> None:
    """The nearest existing ancestor of ``path`` must be a writable folder."""
    parent = path.parent if str(path.parent) else Path(".")
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"{option} {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{option} {path}: folder {parent} is not writable")


def check_file(
    path: str | Path | None, force: bool, option: str, suffixes: tuple[str, ...] | None = None
) -> Path | None:
    """Validate an output file before any work; ``None`` passes through.

    ``suffixes`` (without dots) restricts the extension, e.g. :data:`PLOT_FORMATS`.
    """
    if path is None:
        return None
    if str(path).strip() == "":
        raise UserError(f"{option} '': give a file name")
    out = Path(path)
    if out.is_dir():
        raise UserError(
            f"{option} {out}: is a folder; give a file name"
            + (f" ending in one of .{', .'.join(suffixes)}" if suffixes else "")
        )
    if suffixes is not None and out.suffix.lower().lstrip(".") not in suffixes:
        raise UserError(
            f"{option} {out}: unsupported format '{out.suffix or '(none)'}'; "
            f"supported: .{', .'.join(suffixes)}"
        )
    if out.exists() and not force:
        raise UserError(
            f"{option} {out}: file exists; choose another name or add --force (--overwrite) "
            "to replace it"
        )
    _check_parent(out, option)
    return out


def check_plot(path: str | Path | None, force: bool, option: str = "--plot") -> Path | None:
    """:func:`check_file` for a figure: the extension must be one of :data:`PLOT_FORMATS`."""
    return check_file(path, force, option, PLOT_FORMATS)


def check_folder(path: str | Path, force: bool, option: str) -> Path:
    """Validate an output folder before any work: not a file; if not empty, only with ``force``."""
    if str(path).strip() == "":
        raise UserError(f"{option} '': give a folder name")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UserError(f"{option} {out}: is a file; {option} must be a directory")
    if _nonempty_dir(out) and not force:
        raise UserError(
            f"{option} {out}: folder exists and is not empty; choose another folder or "
            "add --force (--overwrite) to replace the files of the same name in it"
        )
    _check_parent(out, option)
    return out


def default_folder(command: str, where: Path | None = None) -> Path:
    """``<command>_out`` in ``where`` (default: the working folder), or the first free
    ``<command>_out-N`` (N = 2, 3, ...) when it exists and is not empty."""
    base = (where or Path(".")) / f"{command}_out"
    candidate, n = base, 2
    while candidate.exists() and (not candidate.is_dir() or _nonempty_dir(candidate)):
        candidate = base.with_name(f"{base.name}-{n}")
        n += 1
    return candidate


def choose_folder(
    path: str | Path | None, command: str, force: bool, option: str = "--out"
) -> tuple[Path, str]:
    """The output folder to use and a note for the user: ``path`` checked, or the default."""
    if path is not None:
        return check_folder(path, force, option), ""
    folder = default_folder(command)
    note = (
        ""
        if folder.name == f"{command}_out"
        else (
            f"note: {command}_out/ is not empty; writing into {folder}/ instead (nothing is overwritten)"
        )
    )
    return folder, note


def _partial(path: Path) -> Path:
    return path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")


@contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same extension); rename it to ``path`` on success."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = _partial(out)
    try:
        yield tmp
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def _merge(src: Path, dst: Path) -> None:
    """Move every entry of ``src`` into ``dst`` (replacing files of the same name)."""
    dst.mkdir(parents=True, exist_ok=True)
    for entry in src.iterdir():
        target = dst / entry.name
        if entry.is_dir() and target.is_dir():
            _merge(entry, target)
        else:
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(entry, target)


@contextmanager
def staged_folder(path: str | Path) -> Iterator[Path]:
    """Yield a staging folder beside ``path``; on success its contents become ``path``'s."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    try:
        yield stage
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        if not out.exists():
            os.replace(stage, out)
        else:
            _merge(stage, out)
    finally:
        if stage.exists():
            shutil.rmtree(stage)
