"""Closed-form motion fields with sympy: the paper's symbolic example (eq. 61–79).

The same numeric core (:class:`~hyperkin_ros.kinematics.KinematicModel`) runs on
``dtype=object`` arrays of sympy symbols, so the closed forms come from the
exact code path used at control rate.  :func:`direct_fields` is the independent
check of the paper's Step 7 / eq. (79): symbolic differentiation of the
standard-DH forward kinematics.  sympy is an optional dependency, imported here
only.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import pi

import numpy as np
import sympy as sp

from .kinematics import KinematicModel

__all__ = ["DH_TABLES", "DHTable", "direct_fields", "hypercomplex_fields", "jet_symbols"]


@dataclass(frozen=True)
class DHTable:
    """Standard-DH table: a, d in the table's length unit; alpha as exact multiples of π."""

    a: tuple
    alpha_over_pi: tuple  # alpha_i / π as sympy-friendly rationals
    d: tuple
    unit: str

    def model(self) -> KinematicModel:
        return KinematicModel.from_dh(
            a=[float(x) for x in self.a],
            alpha=[float(x) * pi for x in self.alpha_over_pi],
            d=[float(x) for x in self.d],
        )


_IIWA_ALPHA = (
    sp.Rational(-1, 2),
    sp.Rational(1, 2),
    sp.Rational(1, 2),
    sp.Rational(-1, 2),
    sp.Rational(-1, 2),
    sp.Rational(1, 2),
    0,
)

DH_TABLES = {
    # The paper's printed example (Section VI): joint-2 axis 380 mm above the base, in mm.
    "paper": DHTable(
        a=(0,) * 7, alpha_over_pi=_IIWA_ALPHA, d=(380, 0, 400, 0, 400, 0, 126), unit="mm"
    ),
    # KUKA LBR iiwa 7 R800 as built: 340 / 400 / 400 / 126 mm, here in metres.
    "iiwa7": DHTable(
        a=(0,) * 7,
        alpha_over_pi=_IIWA_ALPHA,
        d=(
            sp.Rational(34, 100),
            0,
            sp.Rational(4, 10),
            0,
            sp.Rational(4, 10),
            0,
            sp.Rational(126, 1000),
        ),
        unit="m",
    ),
}


def jet_symbols(joints: int, order: int):
    """Symbols q_k and their derivatives: ``q[k]`` and ``d[j-1][k]`` = q_k^(j) (k from 1)."""
    q = tuple(sp.Symbol(f"q{k}", real=True) for k in range(1, joints + 1))
    d = [
        tuple(sp.Symbol(f"q{'d' * j}{k}", real=True) for k in range(1, joints + 1))
        for j in range(1, order + 1)
    ]
    return q, d


def _clean(expr):
    """Floats that are integers (380.0, 1.0) back to exact numbers, then simplify."""
    return sp.simplify(sp.nsimplify(expr, rational=True))


def hypercomplex_fields(table: DHTable, link: int, order: int):
    """Φ_j, a_j (j = 1..order) of DH link ``link`` from the multidual core on symbols
    (eq. 48, 56–57).

    Returns ``(phi, a, q, d)``: lists of sympy matrices, and the symbols used.
    """
    model = table.model()
    if not 1 <= link <= model.dof:
        raise ValueError(f"link must be between 1 and {model.dof}, got {link}")
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    q, d = jet_symbols(model.dof, order)
    # joints after `link` do not move it: give them zeros to keep the expressions small
    zero_tail = lambda row: [s if k < link else 0 for k, s in enumerate(row)]  # noqa: E731
    fields = model.motion_fields(
        np.array(zero_tail(q), dtype=object), np.array([zero_tail(r) for r in d], dtype=object)
    )
    i = model.link_names.index(f"link_{link}")
    phi = [sp.Matrix(3, 3, [_clean(x) for x in fields.phi[i, j].ravel()]) for j in range(order)]
    a = [sp.Matrix(3, 1, [_clean(x) for x in fields.a[i, j]]) for j in range(order)]
    return phi, a, q, d


def direct_fields(table: DHTable, link: int, order: int):
    """Φ_j = R^(j) Rᵀ, a_j = r^(j) − Φ_j r by symbolic differentiation of the DH map (eq. 79).

    Independent of the multidual core: plain sympy forward kinematics of link
    ``link`` along q_k(t), differentiated ``order`` times.
    """
    t = sp.Symbol("t", real=True)
    q, d = jet_symbols(len(table.a), order)
    funcs = [sp.Function(f"q{k + 1}")(t) for k in range(link)]
    g = sp.eye(4)
    for k in range(link):
        th, al = funcs[k], sp.pi * table.alpha_over_pi[k]
        rz = sp.Matrix(
            [
                [sp.cos(th), -sp.sin(th), 0, 0],
                [sp.sin(th), sp.cos(th), 0, 0],
                [0, 0, 1, 0],
                [0, 0, 0, 1],
            ]
        )
        tzx = sp.Matrix([[1, 0, 0, table.a[k]], [0, 1, 0, 0], [0, 0, 1, table.d[k]], [0, 0, 0, 1]])
        rx = sp.Matrix(
            [
                [1, 0, 0, 0],
                [0, sp.cos(al), -sp.sin(al), 0],
                [0, sp.sin(al), sp.cos(al), 0],
                [0, 0, 0, 1],
            ]
        )
        g = g * rz * tzx * rx
    subs = {}
    for k in range(link):
        for j in range(order, 0, -1):
            subs[sp.Derivative(funcs[k], (t, j))] = d[j - 1][k]
        subs[funcs[k]] = q[k]
    rot, pos = g[:3, :3], g[:3, 3]
    phi, a = [], []
    for j in range(1, order + 1):
        rj = rot.diff(t, j).subs(subs)
        pj = pos.diff(t, j).subs(subs)
        r0, p0 = rot.subs(subs), pos.subs(subs)
        phi_j = (rj * r0.T).applyfunc(sp.simplify)
        phi.append(phi_j)
        a.append((pj - phi_j * p0).applyfunc(sp.simplify))
    return phi, a, q, d
