"""The ``hyperkin`` command line: numbers equal the library's, user mistakes exit 2 with one line."""

import json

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


def test_fields_text_and_higher_orders(capsys):
    assert main(["fields", "--q", Q, "--dq", DQ, "--d", "5=0,0,0,0,0,0,1"]) == 0
    text = capsys.readouterr().out
    assert "order 5" in text and "Phi_5" in text and "iiwa_link_ee" in text


@pytest.mark.parametrize("argv, message", [
    (["fields", "--q", "1,2,3"], "--q has 3 values; the robot has 7 joints"),
    (["fields", "--q", Q, "--dq", "1,2"], "order 1 has 2 values"),
    (["fields", "--q", Q, "--urdf", "/no/such.urdf"], "not found"),
    (["fields", "--q", Q, "--order", "2", "--dddq", DQ], "given but --order is 2"),
    (["fields", "--q", "0,0,0,0,0,0,nan"], "non-finite"),
])
def test_user_mistakes_exit_2_with_a_message(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_symbolic_paper_example_with_check(capsys):
    assert main(["symbolic", "--dh", "paper", "--link", "2", "--order", "3", "--check"]) == 0
    out = capsys.readouterr().out
    assert "a_1 = Matrix([[-380*qd2*cos(q1), -380*qd2*sin(q1), 0]])" in out
    assert out.count("identically zero") == 3
