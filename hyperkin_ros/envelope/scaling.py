"""The time-scaling inverse of the envelope: the joint limits that keep a Cartesian budget.

Running every motion s times faster, q_s(t) = q(s·t), moves every body point along the same
path s times faster: r_s(t) = r(s·t), so its j-th derivative (the order-j field a_j + Φ_j r,
paper eq. 35–36) is r_s⁽ʲ⁾(t) = s^j r⁽ʲ⁾(s·t), and the joint derivatives are
q_s⁽ᵏ⁾(t) = s^k q⁽ᵏ⁾(s·t). The limits (s·v, s²·a, s³·j) therefore admit exactly the states
(q, s·q̇, s²·q̈, s³·q⃛) of the states the limits (v, a, j) admit, and the order-j envelope under
the scaled limits is exactly s^j times the envelope under the original ones (its maximum,
its rigorous ``upper``, its witness value ``lower``, for every link and every point); no new
search is needed. Only float rounding of s^k·limit separates the two.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["budget_scale", "dominant_joint", "largest_scale"]

_MAX_ULP_STEPS = 64


def largest_scale(upper: float, budget: float, order: int) -> float:
    """The largest float s with s**order · upper <= budget (upper, budget in m/s^order, > 0).

    (budget / upper)^(1/order), moved by whole ulps until it is the largest float that keeps
    the budget as evaluated in float64.
    """
    s = (budget / upper) ** (1.0 / order)
    for _ in range(_MAX_ULP_STEPS):
        if s**order * upper <= budget:
            break
        s = float(np.nextafter(s, 0.0))
    for _ in range(_MAX_ULP_STEPS):
        up = float(np.nextafter(s, math.inf))
        if up**order * upper > budget:
            break
        s = up
    return s


def _budget_value(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
        raise ValueError(f"{what} must be a number, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{what} must be finite and > 0, got {value!r}")
    return value


def _budgets_by_link(envelope, budgets) -> dict[str, float]:
    """{link: budget}: one number for every link of the envelope, or a mapping."""
    if isinstance(budgets, dict):
        if not budgets:
            raise ValueError("no link budgets given")
        out = {}
        for link, value in budgets.items():
            if link not in envelope.links:
                raise ValueError(
                    f"budget for link {link!r}, which is not in the envelope "
                    f"(its links: {', '.join(envelope.links)})"
                )
            out[link] = _budget_value(value, f"budget of link {link!r}")
        return out
    value = _budget_value(budgets, "budget")
    return {link: value for link in envelope.links}


def budget_scale(envelope, budgets, order: int = 3) -> tuple[float, str]:
    """(s, limiting_link): the largest time scale s with s^order · upper <= budget for every
    budgeted link, by the rigorous ``upper`` of the order-``order`` envelope (m/s^order).

    ``budgets``: one number (every link of the envelope) or {link: budget}. s >= 1 means
    the limits could be raised by that factor; links whose upper is 0 (they never move)
    constrain nothing. Scale the limits with ``limits.scaled(s)``.
    """
    if isinstance(order, bool) or not isinstance(order, int) or not 1 <= order <= envelope.order:
        raise ValueError(f"budget order must be 1..{envelope.order} (the envelope's), got {order}")
    best, limiting = math.inf, None
    for link, budget in _budgets_by_link(envelope, budgets).items():
        per_order = envelope.links[link]
        if order not in per_order:
            raise ValueError(
                f"the envelope has no order-{order} bound for link {link!r} (the search stopped "
                "before it: give it more time)"
            )
        upper = float(per_order[order].upper)
        if not math.isfinite(upper) or upper < 0:
            raise ValueError(f"envelope upper of link {link!r} is {upper!r}, not a bound")
        if upper == 0.0:
            continue
        s = largest_scale(upper, budget, order)
        if s < best:
            best, limiting = s, link
    if limiting is None:
        raise ValueError(
            "every budgeted link has upper 0 (it never moves): any s keeps the budget"
        )
    return best, limiting


def dominant_joint(order_envelope, joint_names) -> str | None:
    """The joint whose limit the link's envelope is most sensitive to (largest ``share``), or
    None when the search gave no shares."""
    share = getattr(order_envelope, "share", None)
    if share is None:
        return None
    share = np.asarray(share, dtype=float)
    if share.size != len(joint_names) or not np.any(share > 0):
        return None
    return joint_names[int(np.argmax(share))]
