"""``hyperkin`` command line: motion fields of a URDF at one state, and the paper's closed forms.

    hyperkin fields [--urdf PATH] --q ... --dq ... [--ddq ...] [--dddq ...] [--d 4=...]
                    [--order N] [--json]
    hyperkin symbolic --dh paper --link 2 --order 3 [--check]

User mistakes (bad numbers, wrong lengths, broken URDF) print one line on
stderr and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

__all__ = ["main"]


def _numbers(text: str) -> np.ndarray:
    try:
        return np.array([float(v) for v in text.replace(",", " ").split()], dtype=float)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of numbers: {text!r}") from None


def _higher(text: str) -> tuple[int, np.ndarray]:
    order, sep, values = text.partition("=")
    if not sep or not order.strip().lstrip("+-").isdigit():
        raise argparse.ArgumentTypeError(f"expected ORDER=v1,v2,... (e.g. 4=0,0,1), got {text!r}")
    if int(order) < 1:
        raise argparse.ArgumentTypeError(
            f"derivative order must be >= 1 (1 = velocity), got {int(order)} in {text!r}"
        )
    return int(order), _numbers(values)


class _Parser(argparse.ArgumentParser):
    """Usage mistakes in one line (``PROG: error: ...``), not the usage block."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _default_urdf() -> str:
    from .resources import bundled_urdf

    return str(bundled_urdf())


def _derivative_rows(args, dof: int) -> np.ndarray:
    rows = {1: args.dq, 2: args.ddq, 3: args.dddq}
    for j, values in args.d or []:
        if j in rows and rows[j] is not None:
            raise ValueError(f"derivative order {j} given twice")
        rows[j] = values
    given = [j for j, v in rows.items() if v is not None]
    order = args.order if args.order is not None else max(given + [3])
    if order < 1:
        raise ValueError(f"--order must be >= 1, got {order}")
    beyond = [j for j in given if j > order]
    if beyond:
        raise ValueError(f"derivatives of order {beyond} given but --order is {order}")
    out = np.zeros((order, dof))
    for j in range(1, order + 1):
        values = rows.get(j)
        if values is None:
            continue
        if values.shape != (dof,):
            raise ValueError(
                f"derivative of order {j} has {values.size} values; the robot has {dof} joints"
            )
        out[j - 1] = values
    return out


def _cmd_fields(args) -> int:
    from .kinematics import KinematicModel

    model = KinematicModel.from_urdf(args.urdf or _default_urdf())
    if args.q.shape != (model.dof,):
        raise ValueError(
            f"--q has {args.q.size} values; the robot has {model.dof} joints "
            f"({', '.join(model.joint_names)})"
        )
    fields = model.motion_fields(args.q, _derivative_rows(args, model.dof))
    origin = fields.origin()
    if args.json:
        out = {
            "frame": model.root,
            "order": fields.order,
            "joint_names": list(model.joint_names),
            "links": [
                {
                    "link": name,
                    "phi": fields.phi[i].tolist(),
                    "a": fields.a[i].tolist(),
                    "pose": fields.pose[i].tolist(),
                    "origin": origin[i].tolist(),
                }
                for i, name in enumerate(fields.link_names)
            ],
        }
        json.dump(out, sys.stdout, indent=1)
        print()
        return 0
    np.set_printoptions(precision=6, suppress=True, linewidth=120)
    labels = ["velocity", "acceleration", "jerk", "snap", "crackle", "pop"]
    print(f"frame {model.root}, order {fields.order}, joints {', '.join(model.joint_names)}")
    for i, name in enumerate(fields.link_names):
        print(f"\n== {name}  origin at {fields.pose[i, :3, 3]} m")
        for j in range(fields.order):
            label = labels[j] if j < len(labels) else f"order {j + 1}"
            rows = np.array2string(fields.phi[i, j], separator=", ").replace("\n", "")
            print(f"  Phi_{j + 1} [1/s^{j + 1}] = {rows}")
            print(
                f"  a_{j + 1}   [m/s^{j + 1}] = {fields.a[i, j]}   origin {label}: {origin[i, j]}"
            )
    return 0


def _cmd_symbolic(args) -> int:
    import sympy as sp

    from .symbolic import DH_TABLES, direct_fields, hypercomplex_fields

    table = DH_TABLES[args.dh]
    phi, a, _, _ = hypercomplex_fields(table, args.link, args.order)
    printer = sp.latex if args.latex else sp.sstr
    print(
        f"# DH table {args.dh!r} (lengths in {table.unit}), link {args.link}, order {args.order}"
    )
    print("# symbols: q<k> joint k, qd<k> its first derivative, qdd<k> second, qddd<k> third, …")
    for j in range(args.order):
        print(f"Phi_{j + 1} = {printer(phi[j])}")
        print(f"a_{j + 1} = {printer(a[j].T)}")
    if args.check:
        phi_d, a_d, _, _ = direct_fields(table, args.link, args.order)
        worst = []
        for j in range(args.order):
            res_phi = (phi[j] - phi_d[j]).applyfunc(sp.simplify)
            res_a = (a[j] - a_d[j]).applyfunc(sp.simplify)
            zero = res_phi.is_zero_matrix and res_a.is_zero_matrix
            worst.append(zero)
            print(
                f"# eq. (79) residuals, order {j + 1}: Phi {sp.sstr(res_phi)}, "
                f"a {sp.sstr(res_a.T)}"
                f" -> {'identically zero' if zero else 'NOT ZERO'}"
            )
        return 0 if all(worst) else 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hyperkin", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("fields", help="print Φ_j and a_j of every link at one state")
    p.add_argument("--urdf", help="URDF file (default: the bundled KUKA LBR iiwa 7 R800)")
    p.add_argument(
        "--q",
        type=_numbers,
        required=True,
        help="joint positions, rad or m (comma/space separated)",
    )
    p.add_argument("--dq", type=_numbers, help="joint velocities")
    p.add_argument("--ddq", type=_numbers, help="joint accelerations")
    p.add_argument("--dddq", type=_numbers, help="joint jerks")
    p.add_argument(
        "--d",
        type=_higher,
        action="append",
        metavar="J=v1,v2,...",
        help="derivative of any order J (repeatable), e.g. --d 4=0,0,1,0,0,0,0",
    )
    p.add_argument(
        "--order", type=int, help="field order n (default: highest derivative given, at least 3)"
    )
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(run=_cmd_fields)

    p = sub.add_parser(
        "symbolic", help="closed-form fields from the same core run on sympy symbols"
    )
    p.add_argument(
        "--dh",
        choices=["paper", "iiwa7"],
        default="paper",
        help="DH table: 'paper' (the printed example, mm) or 'iiwa7' (as built, m)",
    )
    p.add_argument("--link", type=int, default=2)
    p.add_argument("--order", type=int, default=3)
    p.add_argument(
        "--check",
        action="store_true",
        help="also differentiate the DH map directly and print the residuals (eq. 79)",
    )
    p.add_argument("--latex", action="store_true")
    p.set_defaults(run=_cmd_symbolic)

    for register in _extensions():
        register(sub)
    return parser


def _extensions():
    """Sub-commands contributed by optional modules (bag tools)."""
    from importlib import import_module
    from importlib.util import find_spec

    return [
        import_module(f"{__package__}.{name}").register
        for name in ("bag.cli", "bag.fleet_cli", "envelope.cli")
        if find_spec(f"{__package__}.{name}") is not None
    ]


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except ValueError as exc:
        print(f"hyperkin {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. piped into head
        return 0
    except KeyboardInterrupt:
        print(f"hyperkin {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
