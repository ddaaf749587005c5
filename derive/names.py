"""One rule for names and free text that reach generated code: identifiers are checked, text escaped.

Every printer (the Python, C and Markdown backends and ``halfcar_opt.export_c``) takes spec names
through :func:`identifier` and free text (descriptions, units, notes, file names, damper law names)
through :func:`py_comment`, :func:`c_comment`, :func:`c_string` or :func:`md_text`, so no text can
end a comment, string or docstring and become code.  Names are refused rather than mangled
(:func:`name_problem` says why), so a name is spelled the same in the spec, in the declaration and
in every use.
"""

from __future__ import annotations

import keyword
import re

from derive.limits import MAX_IDENTIFIER_CHARS, MAX_NAME_CHARS

_IDENTIFIER = re.compile(r"[A-Za-z][A-Za-z0-9_]*")

#: C99 keywords, plus ``entry`` (reserved by SymPy's C printer, which would rename it).
C_KEYWORDS = frozenset(
    {
        "auto",
        "break",
        "case",
        "char",
        "const",
        "continue",
        "default",
        "do",
        "double",
        "else",
        "entry",
        "enum",
        "extern",
        "float",
        "for",
        "goto",
        "if",
        "inline",
        "int",
        "long",
        "register",
        "restrict",
        "return",
        "short",
        "signed",
        "sizeof",
        "static",
        "struct",
        "switch",
        "typedef",
        "union",
        "unsigned",
        "void",
        "volatile",
        "while",
        "_Bool",
        "_Complex",
        "_Imaginary",
        "bool",
        "complex",
        "imaginary",
    }
)
#: Names the generated and exported C uses next to a spec's names (libm, stdio, macros, locals).
C_LIBRARY = frozenset(
    {
        "main",
        "exp",
        "log",
        "pow",
        "fabs",
        "fmax",
        "fmin",
        "sqrt",
        "sin",
        "cos",
        "tan",
        "atan",
        "tanh",
        "NAN",
        "INFINITY",
        "HUGE_VAL",
        "NULL",
        "EOF",
        "FILE",
        "errno",
        "assert",
        "isfinite",
        "isnan",
        "M_PI",
        "M_E",
        "stdin",
        "stdout",
        "stderr",
        "printf",
        "fprintf",
        "remove",
        "rename",
        "size_t",
    }
)
#: Names the generated Python uses next to a spec's names (the array library argument).
PY_RESERVED = frozenset({"fn", *keyword.kwlist})
#: Names with a meaning in spec expressions or endpoints.
SPEC_RESERVED = frozenset(
    {
        "pi",
        "d",
        "v",
        "t",
        "ground",
        "sin",
        "cos",
        "tan",
        "atan",
        "exp",
        "log",
        "sqrt",
        "tanh",
        "abs",
        "sign",
        "max",
        "min",
    }
)
#: Upper-case suffixes the C header uses after ``<MODEL>_X_`` etc. (``HALFCAR_P_DEFAULT``).
C_SUFFIXES = frozenset({"NAMES", "DEFAULT", "FROM_EQUILIBRIUM"})


def name_problem(name: str, max_chars: int = MAX_NAME_CHARS) -> str | None:
    """Why ``name`` cannot name a parameter, coordinate, input, point, element or output; None if it can."""
    if not isinstance(name, str) or not _IDENTIFIER.fullmatch(name):
        return (
            "is not valid: use ASCII letters, digits and '_', starting with a letter "
            "(generated Python and C use it as an identifier)"
        )
    if len(name) > max_chars:
        return f"is {len(name)} characters long: at most {max_chars} (C identifiers built from it must stay short)"
    if "__" in name:
        return "contains '__': double underscores are reserved in C"
    for what, words in (
        ("a Python keyword or a name the generated Python uses", PY_RESERVED),
        ("a C keyword or a name the generated C uses", C_KEYWORDS | C_LIBRARY),
        ("a function, constant or local name of spec expressions", SPEC_RESERVED),
    ):
        if name in words:
            return f"is reserved ({what}): rename it"
    if name.upper() in C_SUFFIXES:
        return f"is reserved (the C header defines <MODEL>_P_{name.upper()} and similar): rename it"
    return None


def identifier(name: str) -> str:
    """``name`` (a spec name, or one derived from it such as ``F_<element>``) for use as an identifier
    in generated code; a ValueError if it breaks the rule."""
    problem = name_problem(name, MAX_IDENTIFIER_CHARS)
    if problem is not None:
        raise ValueError(f"name {name!r} {problem}")
    return name


_LINE_BREAKS = frozenset("\t\n\v\f\r\x1c\x1d\x1e\x85\u2028\u2029")


def printable(text: str) -> str:
    """``text`` on one line: tabs and line breaks (also U+2028, U+2029) become spaces, every other
    control, format (bidi), separator or unprintable character (NUL, U+202E, ...) ``<U+XXXX>``."""
    return "".join(
        ch if ch.isprintable() else " " if ch in _LINE_BREAKS else f"<U+{ord(ch):04X}>"
        for ch in text
    )


def py_comment(text: str) -> str:
    """``text`` safe after ``#`` in Python source: one printable line (nothing can end the comment)."""
    return printable(text)


def c_comment(text: str) -> str:
    """``text`` safe inside a C ``/* ... */`` comment: one printable line without ``*/``, ``/*``,
    trigraphs (``??/`` is a backslash in C99) or backslashes (``\\`` at a line end splices lines)."""
    out = printable(text).replace("\\", "/").replace("??", "?-?")
    while "*/" in out or "/*" in out:
        out = out.replace("*/", "* /").replace("/*", "/ *")
    return out


def c_string(text: str) -> str:
    """A C string literal of ``text``: UTF-8 bytes, printable ASCII kept except ``"``, ``\\`` and
    ``?`` (trigraphs), which are escaped like every other byte (as 3-digit octal)."""
    out = []
    for byte in text.encode("utf-8", errors="backslashreplace"):
        ch = chr(byte)
        if 0x20 <= byte < 0x7F and ch not in '"\\?':
            out.append(ch)
        else:
            out.append(f"\\{byte:03o}")
    return '"' + "".join(out) + '"'


# '_' inside a word (y_c, F_D11) cannot start emphasis in CommonMark, so it stays as written.
_MD_SPECIAL = re.compile(r"[\\`*{}\[\]|$~]|_(?![A-Za-z0-9])|(?<![A-Za-z0-9])_")
_MD_LINE_START = re.compile(r"^(\s*)(\d*)([#+\-=.)])")
_HTML = {"&": "&amp;", "<": "&lt;", ">": "&gt;"}


def md_text(text: str) -> str:
    """``text`` as literal Markdown on one line: inline Markdown, LaTeX ``$`` and table ``|`` escaped
    with a backslash, HTML characters as entities, a leading heading/list/quote marker escaped."""
    out = _MD_SPECIAL.sub(lambda m: "\\" + m.group(0), printable(text))
    out = "".join(_HTML.get(ch, ch) for ch in out)
    return _MD_LINE_START.sub(lambda m: m.group(1) + m.group(2) + "\\" + m.group(3), out)


def md_block(text: str) -> str:
    """A spec's ``notes`` as literal Markdown: its line breaks (paragraphs) kept, each line :func:`md_text`."""
    return "\n".join(md_text(line) for line in text.split("\n"))
