"""`deltacell plan` per DESIGN.md §3: JSON result, CSV, plot; every bad input of issue 4 -> exit 2, one line."""
import json
import subprocess
import sys

import numpy as np
import pytest

from controller.cli import main

EXAMPLE = {"home": {"x": 0, "y": 0, "z": -1500, "yaw_deg": 0},
           "pick": {"x": -300, "y": 100, "yaw_deg": 30, "height_mm": 40, "radius_mm": 45},
           "place": {"x": 350, "y": -50, "yaw_deg": 90, "height_mm": 60},
           "obstacles": [{"x": 20, "y": 40, "radius_mm": 60, "height_mm": 120}],
           "table_z": -1800, "clearance_mm": 10}


def _write(tmp_path, obj, name="scene.json"):
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


def test_plan_json_csv_and_plot(tmp_path, capsys):
    scene = _write(tmp_path, EXAMPLE)
    out, png = tmp_path / "t.csv", tmp_path / "p.png"
    code = main(["plan", str(scene), "--interp", "ruckig", "--out", str(out), "--plot", str(png), "--json"])
    stdout = capsys.readouterr().out
    assert code == 0
    result = json.loads(stdout)
    assert result["collision_free"] is True and result["duration_s"] > 0 and result["plan_ms"] > 0
    assert [s["name"] for s in result["segments"]] == ["home->pick", "grip", "pick->place", "release",
                                                      "place->home"]
    assert result["limits"]["tcp_speed_max"] == 10000.0 and len(result["limits"]["joint_vel_max_deg_s"]) == 4
    assert out.read_text().splitlines()[0] == "t,x,y,z,yaw,q0,q1,q2,q3,grip"
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.isclose(rows[-1, 0], result["duration_s"]) and rows[:, 9].max() == 1
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plan_bspline_text_output(tmp_path, capsys):
    code = main(["plan", str(_write(tmp_path, EXAMPLE)), "--interp", "bspline", "--no-blend"])
    out = capsys.readouterr().out
    assert code == 0 and "bspline smart" in out and "collision-free" in out


def _scene(**patch):
    d = json.loads(json.dumps(EXAMPLE))
    for k, v in patch.items():
        a, _, b = k.partition(".")
        if b:
            if v is None:
                d[a].pop(b)
            else:
                d[a][b] = v
        else:
            d[a] = v
    return d


@pytest.mark.parametrize("content, needle", [
    (_scene(**{"pick.x": 2500}), "pick (2500, 100, -1760) mm unreachable"),
    (_scene(**{"place.x": -5000}), "place (-5000, -50, -1700) mm unreachable"),
    (_scene(obstacles=[{"x": -300, "y": 100, "radius_mm": 30, "height_mm": 20}]), "lies inside obstacle 0"),
    (_scene(obstacles=[{"x": 190, "y": -15, "radius_mm": 40, "height_mm": 550}]), "leaves the workspace"),
    (json.dumps(EXAMPLE).replace('"table_z": -1800', '"table_z": NaN'), "table_z: must be finite"),
    (json.dumps(EXAMPLE).replace('"x": -300', '"x": Infinity'), "pick.x: must be finite"),
    (_scene(**{"pick.radius_mm": None}), "pick.radius_mm: missing"),
    (_scene(**{"home": None}), "home: must be an object"),
    ('{"home": {"x": 0,', "malformed JSON"),
    ("", "malformed JSON"),
])
def test_bad_scenes_exit_2_with_one_line(tmp_path, capsys, content, needle):
    code = main(["plan", str(_write(tmp_path, content))])
    err = capsys.readouterr().err
    assert code == 2, err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err


def test_missing_file_and_bad_option(tmp_path, capsys):
    assert main(["plan", str(tmp_path / "none.json")]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and err.count("\n") == 1
    assert main(["plan", str(_write(tmp_path, EXAMPLE)), "--out", str(tmp_path / "no" / "t.csv")]) == 2
    assert "no such directory" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["plan", str(_write(tmp_path, EXAMPLE)), "--interp", "linear"])
    assert exc.value.code == 2


def test_console_script_refusal_has_no_traceback(tmp_path):
    scene = _write(tmp_path, _scene(**{"pick.x": 2500}))
    r = subprocess.run([sys.executable, "-m", "controller.cli", "plan", str(scene), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == "" and r.stderr.count("\n") == 1 and "unreachable" in r.stderr
