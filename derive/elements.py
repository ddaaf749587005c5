"""The registry of element types: one entry per type says everything the reader, the derivation
and the backends need to know about it.

An entry gives the type's name, the keys a spec entry of that type may use, how the element
attaches (between two points, or at one point), whether an entry without ``force`` is a force
port, which endpoints may be inputs, whether a deflection-only polynomial law of it goes into the
potential energy, and the names under which backends print its port kinematics.  Adding a type
is one entry in :data:`ELEMENT_TYPES` plus its tests (recipe: ``docs/architecture.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

#: Keys every element entry may use, whatever its type.
COMMON_KEYS = frozenset({"type", "force", "port", "description", "states"})


@dataclass(frozen=True)
class ElementType:
    """How one kind of force element is read, derived and printed.

    ``two_point`` elements act between ``top`` and ``bottom`` with deflection
    ``d = z_bottom - z_top`` (compression positive) and rate ``v``; their force ``F > 0`` pushes
    ``top`` up and ``bottom`` down, so they do virtual work ``-F dd``.  A one-point element acts
    at ``at`` with ``d`` its height and ``v`` its rate and does virtual work ``+F dz``.
    """

    name: str
    description: str
    two_point: bool
    #: an entry with neither ``force`` nor ``port`` is a force port (its law chosen at run time)
    port_by_default: bool = False
    #: a ``bottom`` that must be an input (a road under a tyre)
    bottom_must_be_input: bool = False
    #: a law of the deflection alone, polynomial in it, is stored in V (else virtual work only)
    may_store_energy: bool = True
    #: a one-sided law (max, min, piecewise) of this type carrying load at rest is worth a warning
    #: (a bump stop written "from ride height"); not for a tyre, whose contact carries the weight
    warn_one_sided_load: bool = True

    @property
    def keys(self) -> frozenset[str]:
        """Keys a spec entry of this type may use."""
        return COMMON_KEYS | ({"top", "bottom"} if self.two_point else {"at"})

    @property
    def virtual_work_sign(self) -> int:
        """Sign of ``F * d(kinematics)/dq`` in the generalised force."""
        return -1 if self.two_point else 1

    def kinematics_names(self, element: str) -> tuple[str, str]:
        """Names of a port's kinematics in generated code: deflection and rate, or height and rate."""
        return (
            (f"d_{element}", f"v_{element}")
            if self.two_point
            else (f"z_{element}", f"z_dot_{element}")
        )

    def output_prefixes(self) -> tuple[str, ...]:
        """Per-element output names: ``d_<e>``, ``v_<e>``, ``F_<e>`` (``F_<e>`` only at a point)."""
        return ("d", "v", "F") if self.two_point else ("F",)


ELEMENT_TYPES: dict[str, ElementType] = {
    t.name: t
    for t in (
        ElementType(
            "spring", "two-point element whose force is given as a law F(d, v)", two_point=True
        ),
        ElementType(
            "damper",
            "two-point element; without 'force' a port whose law is chosen at run time",
            two_point=True,
            port_by_default=True,
        ),
        ElementType(
            "tyre",
            "two-point element from a wheel to a road input (its bottom)",
            two_point=True,
            bottom_must_be_input=True,
            warn_one_sided_load=False,
        ),
        ElementType(
            "force",
            "force F(d, v) pushing point 'at' up (d: its height, v: its rate)",
            two_point=False,
            may_store_energy=False,
        ),
        ElementType(
            "actuator",
            "two-point force port (active suspension): its force is chosen at run "
            "time (zero by default, the optimiser's control in `optimize force`)",
            two_point=True,
            port_by_default=True,
        ),
    )
}


def element_type(name: str) -> ElementType:
    """The registry entry for ``name`` (the spec reader has checked that it exists)."""
    return ELEMENT_TYPES[name]
