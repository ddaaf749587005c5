"""Limits on what a spec may ask of the derivation, in one place (documented in docs/spec_format.md).

Each bounds work that would otherwise hang or exhaust memory (a power ``d^(9^9^9)``, ten thousand
nested brackets, a 4,000-digit integer) or names that the generated C could not hold.  A spec that
passes a limit is refused with a :class:`derive.errors.SpecError` naming the key, line and limit.
"""

#: Longest expression text [characters].
MAX_EXPRESSION_CHARS = 2000
#: Deepest nesting of operators, calls and brackets in one expression [levels].
MAX_EXPRESSION_DEPTH = 40
#: Most syntax nodes (numbers, names, operators, calls) in one expression.
MAX_EXPRESSION_NODES = 400
#: Largest |exponent| of a power with a numeric exponent (``d^16`` is allowed, ``d^17`` is not).
MAX_EXPONENT = 16
#: Largest magnitude of an integer literal or of a constant sub-expression such as ``10^15``
#: (2^53: every integer up to it is exact in a C double).
MAX_INTEGER = 2**53
#: Largest magnitude of any constant (literal or constant sub-expression such as ``exp(700)``):
#: leaves room to multiply by a parameter without overflowing a double (max 1.8e308).
MAX_CONSTANT = 1e300
#: Longest spec name (parameters, coordinates, inputs, points, elements, outputs) [characters]:
#: with the model prefix and a suffix such as ``_X_..._DOT`` it stays within C99's 63 significant
#: characters of an identifier.
MAX_NAME_CHARS = 24
#: Longest identifier in generated code: a spec name with a derived prefix or suffix
#: (``F_<element>``, ``<coordinate>_dot``) [characters].
MAX_IDENTIFIER_CHARS = 32
#: Longest model name [characters] (the prefix of every generated C symbol).
MAX_MODEL_NAME_CHARS = 24
#: Longest free text (description, notes, unit) [characters].
MAX_TEXT_CHARS = 20000
#: Most elements, coordinates, parameters, ... in one section of a spec.
MAX_SECTION_ENTRIES = 200
