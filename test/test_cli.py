"""The ``hyperkin`` command line: numbers equal the library's, user mistakes exit 2 with one
line."""

import json
import re

import numpy as np
import pytest

from hyperkin_ros.cli import main
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

Q = "0.1,0.2,0.3,-0.4,0.5,0.6,-0.7"
DQ = "0.3 -0.2 0.1 0.4 -0.5 0.2 0.1"


def test_fields_json_matches_library(capsys):
    assert main(["fields", "--q", Q, "--dq", DQ, "--ddq", "1,0,0,0,0,0,2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    model = KinematicModel.from_urdf(bundled_urdf())
    q = np.array([float(v) for v in Q.split(",")])
    d = np.zeros((3, 7))
    d[0] = [float(v) for v in DQ.split()]
    d[1, 0], d[1, 6] = 1, 2
    f = model.motion_fields(q, d)
    assert out["order"] == 3 and out["frame"] == "iiwa_link_0"
    assert [link["link"] for link in out["links"]] == list(f.link_names)
    for i, link in enumerate(out["links"]):
        np.testing.assert_allclose(link["phi"], f.phi[i], rtol=0, atol=1e-15)
        np.testing.assert_allclose(link["a"], f.a[i], rtol=0, atol=1e-15)


_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def _printed(text):
    """{link: (origin, {j: (Phi_j 3x3, a_j, origin field j)})} parsed from the text output."""
    out, link = {}, None
    for line in text.splitlines():
        head = re.match(r"== (\S+)  origin at \[(.*)\] m$", line)
        if head:
            link = head.group(1)
            out[link] = (np.array(re.findall(_NUMBER, head.group(2)), float), {})
            continue
        phi = re.match(r"  Phi_(\d+) \[1/s\^\d+\] = (.*)$", line)
        if phi:
            out[link][1][int(phi.group(1))] = [
                np.array(re.findall(_NUMBER, phi.group(2)), float).reshape(3, 3)
            ]
            continue
        a = re.match(r"  a_(\d+)   \[m/s\^\d+\] = \[(.*)\]   origin \w+: \[(.*)\]$", line)
        if a:
            out[link][1][int(a.group(1))] += [
                np.array(re.findall(_NUMBER, g), float) for g in a.groups()[1:]
            ]
    return out


def test_fields_text_and_higher_orders(capsys):
    """The text output at order 5 (--d 5=... with the orders 2-4 zero): every link's origin, Φ_j,
    a_j and origin field a_j + Φ_j p equal the library's to the printed 6 decimals."""
    assert main(["fields", "--q", Q, "--dq", DQ, "--d", "5=0,0,0,0,0,0,1"]) == 0
    text = capsys.readouterr().out
    assert "order 5" in text and "Phi_5" in text and "iiwa_link_ee" in text
    model = KinematicModel.from_urdf(bundled_urdf())
    d = np.zeros((5, 7))
    d[0] = [float(v) for v in DQ.split()]
    d[4, 6] = 1.0
    f = model.motion_fields(np.array([float(v) for v in Q.split(",")]), d)
    printed = _printed(text)
    assert list(printed) == list(f.link_names)
    tol = 6e-7  # 6 decimals printed
    for i, name in enumerate(f.link_names):
        origin, orders = printed[name]
        np.testing.assert_allclose(origin, f.pose[i, :3, 3], rtol=0, atol=tol)
        assert sorted(orders) == [1, 2, 3, 4, 5]
        for j, (phi, a, field) in orders.items():
            np.testing.assert_allclose(
                phi, f.phi[i, j - 1], rtol=0, atol=tol, err_msg=f"{name} Phi_{j}"
            )
            np.testing.assert_allclose(a, f.a[i, j - 1], rtol=0, atol=tol, err_msg=f"{name} a_{j}")
            np.testing.assert_allclose(
                field,
                f.a[i, j - 1] + f.phi[i, j - 1] @ f.pose[i, :3, 3],
                rtol=0,
                atol=tol,
                err_msg=f"{name} origin field {j}",
            )
    ee = f.link_names.index("iiwa_link_ee")
    assert np.abs(f.phi[ee, 4]).max() > 1e-3  # the order-5 row really reached the output


@pytest.mark.parametrize(
    "argv, message",
    [
        (["fields", "--q", "1,2,3"], "--q has 3 values; the robot has 7 joints"),
        (["fields", "--q", Q, "--dq", "1,2"], "order 1 has 2 values"),
        (["fields", "--q", Q, "--urdf", "/no/such.urdf"], "not found"),
        (["fields", "--q", Q, "--order", "2", "--dddq", DQ], "given but --order is 2"),
        (["fields", "--q", "0,0,0,0,0,0,nan"], "non-finite"),
    ],
)
def test_user_mistakes_exit_2_with_a_message(capsys, argv, message):
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err
    assert message in err and "Traceback" not in err
    assert err.startswith("hyperkin fields: error: ") and err.count("\n") == 1, err  # one line
    assert captured.out == ""


def test_symbolic_paper_example_with_check(capsys):
    assert main(["symbolic", "--dh", "paper", "--link", "2", "--order", "3", "--check"]) == 0
    out = capsys.readouterr().out
    assert "a_1 = Matrix([[-380*qd2*cos(q1), -380*qd2*sin(q1), 0]])" in out
    assert out.count("identically zero") == 3
