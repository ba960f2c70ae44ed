"""How an overconstrained head settles: the two closures of the error model, as objects.

A head whose limbs transmit more constraint wrenches than the platform's three constrained
freedoms need (the paper's 2PRU-PRS, an Exechon) is overconstrained: its error model must say
which equations hold.  A :class:`Closure` is chosen once, by name, where a model is built
(:class:`hkmu.model.errors.ErrorModel`), and carries everything that depends on the choice:

* its wrench rows: which cross-pin couples it leaves out of ``J_e`` (:meth:`Closure.released`)
  and whether the rows are weighted least squares;
* its solve of the stacked wrench equations (Eq 21 or least squares, :meth:`Closure.solve`);
* its exact counterpart in the nonlinear model (:mod:`hkmu.model.exact` registers it:
  :attr:`Closure.prepare` and :attr:`Closure.close`), and whether the exact corrected commands
  solve it in one Newton loop (:attr:`Closure.solves_commands`).

``paper``: per limb the actuation and the constraint wrenches with each U joint's cross-pin couple
dropped, in limb order, until the rest determine the pose (the paper's square ``J_e``).
``lstsq``: every constraint wrench, couple rows times the couple length, in the least-squares
sense; the part an error cannot follow is its incompatibility.  For a head that is not
overconstrained the two coincide.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hkmu.head.mobility import released_couples


class Closure:
    """One way to settle the overconstraint (see the module docstring); use :func:`closure_named`."""

    name = ""
    other = ""
    keeps_couples = False
    """Whether every cross-pin couple stays a row of ``J_e`` (weighted by the couple length)."""
    has_incompatibility = False
    solves_commands = False
    """Whether :func:`hkmu.model.exact_commands.exact_commands` solves this closure's corrected commands."""
    prepare: Callable | None = None
    """The exact model's preparation of the nominal machine (registered by :mod:`hkmu.model.exact`)."""
    close: Callable | None = None
    """The exact model's loop closure of displaced machines (registered by :mod:`hkmu.model.exact`)."""

    def released(self, head) -> list[int]:
        """Per limb of ``head``, the cross-pin couples its rows leave out (in joint order)."""
        raise NotImplementedError

    def solve(self, Je: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Platform twist per unit right-hand side of the wrench equations ``J_e`` (..., r, 6):
        (..., 6, r), and the residual projector ``I - J_e J_e^+`` (..., r, r) or None."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"closure_named({self.name!r})"


def _least_squares(Je: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Jinv = np.linalg.solve(np.einsum("...ri,...rj->...ij", Je, Je), np.swapaxes(Je, -1, -2))
    return Jinv, np.eye(Je.shape[-2]) - Je @ Jinv


class PaperClosure(Closure):
    name, other, solves_commands = "paper", "lstsq", True

    def released(self, head) -> list[int]:
        dropped = released_couples(head)
        return [dropped.count(k) for k in range(len(head.limbs))]

    def solve(self, Je: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """:math:`J_e^{-1}` (Eq 21); a head whose rows are not square after the releases is solved in
        the least-squares sense."""
        if Je.shape[-2] == 6:
            return np.linalg.inv(Je), None
        return _least_squares(Je)[0], None


class LstsqClosure(Closure):
    name, other, keeps_couples, has_incompatibility = "lstsq", "paper", True, True

    def released(self, head) -> list[int]:
        return [0] * len(head.limbs)

    def solve(self, Je: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """:math:`J_e^+` and the residual projector: the part of a right-hand side the head cannot follow."""
        return _least_squares(Je)


RULES: dict[str, Closure] = {c.name: c for c in (PaperClosure(), LstsqClosure())}
CLOSURES = tuple(RULES)
"""The closures' names, as the command line and the machine files give them."""


def closure_named(name: str | Closure) -> Closure:
    """The closure called ``name`` (``paper`` or ``lstsq``); a :class:`Closure` is returned as it is.

    Raises
    ------
    ValueError
        For another name.
    """
    if isinstance(name, Closure):
        return name
    if name not in RULES:
        raise ValueError(f"closure must be one of {', '.join(CLOSURES)}, got {name!r}")
    return RULES[name]
