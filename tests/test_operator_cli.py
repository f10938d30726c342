"""The operator commands against the real API server (over a fake controller) on a Unix socket."""
import json

import pytest

from _fake_cell import ServedFake
from controller.cell_states import CellState
from controller.cli import main
from controller.client import DaemonClient


@pytest.fixture
def daemon(tmp_path_factory):
    with ServedFake(tmp_path_factory.mktemp("d"), tcp_port=0) as served:
        yield served


def cli(served, *argv):
    """The exit status of ``deltacell ARGV --state-dir ...`` run in-process."""
    try:
        return main([argv[0], "--state-dir", str(served.paths.root), *argv[1:]])
    except SystemExit as exc:  # argparse usage errors
        return exc.code


def out_json(capsys):
    return json.loads(capsys.readouterr().out)


def test_status_text_and_json(daemon, capsys):
    assert cli(daemon, "status") == 0
    text = capsys.readouterr().out
    assert "state DISABLED" in text and "lock free" in text
    assert cli(daemon, "status", "--json") == 0
    assert out_json(capsys)["state"] == "DISABLED"


def test_no_daemon_is_exit_1_one_line(tmp_path, capsys):
    assert main(["status", "--state-dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert "no daemon running" in err and len(err.splitlines()) == 1


def test_wrong_state_is_exit_2_with_reason_and_lock_released(daemon, capsys):
    assert cli(daemon, "start", "--cycles", "2") == 2
    err = capsys.readouterr().err.strip()
    assert "DISABLED" in err and len(err.splitlines()) == 1
    assert not daemon.cell.moved()
    with DaemonClient(daemon.paths.root) as c:
        assert not c.get("/api/lock")["held"]


def test_power_teach_points_goto_delete(daemon, capsys):
    assert cli(daemon, "power", "on") == 0
    assert daemon.cell.state == CellState.IDLE
    assert cli(daemon, "teach", "cal-1", "--pixel", "10", "20") == 0
    assert "taught cal-1" in capsys.readouterr().out
    assert cli(daemon, "teach", "bad/name") == 2
    capsys.readouterr()
    assert cli(daemon, "points", "--json") == 0
    points = out_json(capsys)
    assert [p["name"] for p in points] == ["cal-1"] and points[0]["pixel"] == [10.0, 20.0]
    assert cli(daemon, "goto", "cal-1") == 0
    assert "at cal-1" in capsys.readouterr().out
    assert ("goto", "cal-1") in daemon.cell.calls
    assert cli(daemon, "goto", "nowhere") == 2
    assert cli(daemon, "points", "--delete", "cal-1") == 0
    assert "no taught points" in capsys.readouterr().out


def test_jog_step_renews_until_done(daemon, capsys):
    cli(daemon, "power", "on")
    capsys.readouterr()
    assert cli(daemon, "jog", "--joint", "1", "--step", "2.0", "--speed", "100") == 0
    assert ("jog", "joint", 1, 2.0, 100.0) in daemon.cell.calls
    assert "state IDLE" in capsys.readouterr().out
    assert cli(daemon, "jog", "--x", "5") == 0
    assert ("jog", "cartesian", "x", 5.0, None) in daemon.cell.calls


def test_jog_velocity_hold_to_run_for_a_duration(daemon):
    cli(daemon, "power", "on")
    assert cli(daemon, "jog", "--along", "z", "--velocity", "-20", "--duration", "0.5") == 0
    assert ("jog_velocity", "cartesian", "z", -20.0) in daemon.cell.calls
    assert ("jog_stop",) in daemon.cell.calls
    assert daemon.cell.state == CellState.IDLE


@pytest.mark.parametrize("argv", [
    ["jog", "--joint", "1", "--step", "2", "--speed", "300"],
    ["jog", "--joint", "1"],
    ["jog", "--x", "5", "--step", "2"],
    ["jog", "--velocity", "5", "--x", "1"],
    ["jog", "--joint", "9", "--step", "1"],
])
def test_bad_jog_arguments_exit_2_nothing_moves(daemon, argv, capsys):
    cli(daemon, "power", "on")
    assert cli(daemon, *argv) == 2
    assert not any(c[0].startswith("jog") for c in daemon.cell.calls)


def test_moving_command_refused_while_another_client_holds_the_lock(daemon, capsys):
    cli(daemon, "power", "on")
    with DaemonClient(daemon.paths.root) as other, other.control_lock("gui"):
        assert cli(daemon, "jog", "--joint", "0", "--step", "1") == 2
        assert "held by 'gui'" in capsys.readouterr().err
        assert cli(daemon, "estop") == 0  # e-stop needs no lock
    assert daemon.cell.state == CellState.ESTOP
    assert not any(c[0] == "jog" for c in daemon.cell.calls)


def test_start_stop_estop_reset(daemon, capsys):
    cli(daemon, "power", "on")
    assert cli(daemon, "start", "--cycles", "2", "--method", "svm") == 0
    assert "started cycle 1" in capsys.readouterr().out
    assert daemon.cell.calls[-1][:3] == ("start", 2, "svm")
    assert cli(daemon, "stop") == 0
    assert daemon.cell.state == CellState.IDLE
    capsys.readouterr()
    assert cli(daemon, "estop", "--json") == 0
    assert out_json(capsys)["state"] == "ESTOP"
    assert cli(daemon, "reset") == 0
    assert daemon.cell.state == CellState.DISABLED


def test_calibrate_from_file_and_bad_files(daemon, tmp_path, capsys):
    cli(daemon, "power", "on")
    good = tmp_path / "corr.csv"
    good.write_text("u_px,v_px,x_mm,y_mm\n0,0,-500,500\n500,0,500,500\n500,500,500,-500\n0,500,-500,-500\n")
    assert cli(daemon, "calibrate", "--file", str(good)) == 0
    assert "calibrated from 4 points" in capsys.readouterr().out
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0,-500\n")
    assert cli(daemon, "calibrate", "--file", str(bad)) == 2
    assert "line 1: expected 4 values" in capsys.readouterr().err
    assert cli(daemon, "calibrate", "--file", str(tmp_path / "missing.json")) == 2
    assert cli(daemon, "calibrate") == 2  # no taught correspondences: the controller refuses
    assert "at least 4" in capsys.readouterr().err


def test_gui_prints_one_time_url(daemon, capsys):
    assert cli(daemon, "gui", "--no-browser") == 0
    url = capsys.readouterr().out.strip()
    assert url.startswith(f"http://127.0.0.1:{daemon.tcp_port}/?code=")


def test_gui_without_tcp_is_exit_2(tmp_path_factory, capsys):
    with ServedFake(tmp_path_factory.mktemp("d")) as served:
        assert cli(served, "gui", "--no-browser") == 2
    assert "--tcp-port" in capsys.readouterr().err


def test_viewer_only_state_dir_with_socket_symlink(daemon, tmp_path_factory, capsys):
    """An operator's own state dir: a symlink to the daemon's socket and a file with a viewer token."""
    import os

    from controller.api.auth import read_token

    mine = tmp_path_factory.mktemp("v")
    (mine / "daemon.sock").symlink_to(daemon.paths.socket)
    viewer = read_token(daemon.paths.tokens, "viewer")
    (mine / "tokens.json").write_text(json.dumps({"tokens": {viewer: "viewer"}}))
    os.chmod(mine / "tokens.json", 0o600)
    assert main(["status", "--state-dir", str(mine)]) == 0
    assert "state DISABLED" in capsys.readouterr().out
    assert main(["power", "on", "--state-dir", str(mine)]) == 2
    assert "operator role" in capsys.readouterr().err
    assert main(["estop", "--state-dir", str(mine)]) == 0  # e-stop is open to viewers
    assert daemon.cell.state == CellState.ESTOP


def test_start_wait_follows_the_transitions(daemon, capsys):
    cli(daemon, "power", "on")
    daemon.cell.cycle_s = 2.0  # the CLI subscribes once the start is answered: a 0.3 s cycle had ended by then under load
    capsys.readouterr()
    assert cli(daemon, "start", "--wait") == 0
    out = capsys.readouterr().out
    assert "CAPTURE --captured--> ACQUIRE" in out  # (the start itself precedes the subscription)
    assert "ACQUIRE --abort--> IDLE" in out and "done:" in out
