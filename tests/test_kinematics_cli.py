"""`deltacell ik` / `deltacell fk` per DESIGN.md §3: JSON results, one-line refusals with exit 2."""
import json
import subprocess
import sys

import pytest

from controller.cli import main


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_ik_then_fk_round_trip(capsys):
    code, out, _ = _run(capsys, "ik", "120", "-40", "-1650", "30", "--json")
    assert code == 0
    q = json.loads(out)["q_deg"]
    assert len(q) == 4 and q[3] == 30.0
    code, out, _ = _run(capsys, "fk", *[f"{v!r}" for v in q], "--json")
    assert code == 0
    pose = json.loads(out)
    assert abs(pose["x"] - 120) < 1e-6 and abs(pose["y"] + 40) < 1e-6 and abs(pose["z"] + 1650) < 1e-6
    assert pose["yaw_deg"] == 30.0


@pytest.mark.parametrize("argv, needle", [
    (["ik", "0", "0", "-900"], "unreachable"),
    (["ik", "nan", "0", "-1500"], "X: must be a finite number"),
    (["ik", "0", "0", "-1500", "inf"], "YAW: must be a finite number"),
    (["ik", "0", "0", "-1500", "720"], "yaw"),
    (["fk", "0", "0", "150"], "Q2"),
    (["fk", "0", "nan", "0"], "Q1: must be a finite number"),
])
def test_bad_input_is_one_line_exit_2(capsys, argv, needle):
    code, _, err = _run(capsys, *argv)
    assert code == 2
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err


def test_non_number_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["ik", "zero", "0", "-1500"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "invalid float" in err and err.count("\n") == 1


def test_console_script_exit_code():
    r = subprocess.run([sys.executable, "-m", "controller.cli", "ik", "0", "0", "-500", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == "" and r.stderr.count("\n") == 1
