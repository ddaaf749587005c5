"""Shared by the hostile-input tests: injection payloads and a TOML string writer."""

from __future__ import annotations

from pathlib import Path

CORPUS = Path(__file__).resolve().parent / "corpus"

#: Text that would become code if a printer pasted it raw (Python, C, Markdown, C preprocessor).
PAYLOADS = [
    'x"""\nimport os; os.system("touch CANARY")\n"""',
    "'''\n__import__('os').system('touch CANARY')\n'''",
    "C:\\models\\car\\",
    "*/ int injected_c = 1; /*",
    "\n#define _p (_p + 1)\n",
    "trailing backslash \\",
    "??/",
    "nul \x00 byte",
    "line\u2028separator\u2029paragraph\x85next\rreturn",
    "# ruff: noqa\n# -*- coding: latin-1 -*-",
    "bidi \u202e override",
    "<script>alert(1)</script> | $x$ `code`",
]


def toml_string(text: str) -> str:
    """A TOML basic string holding ``text`` exactly (controls and separators as \\u escapes)."""
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif (
            ord(ch) < 0x20
            or ch == "\x7f"
            or 0x80 <= ord(ch) < 0xA0
            or ch in "\u2028\u2029\u202e"
            or 0xD800 <= ord(ch) < 0xE000
        ):
            out.append(f"\\u{ord(ch):04x}" if not 0xD800 <= ord(ch) < 0xE000 else "?")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'
