"""The command line: exit codes, files written, errors named on stderr."""

import json

import pytest

from robq_sim.cli import main


def test_run_verify_and_view(tmp_path, capsys):
    out = tmp_path / "ex1"
    assert main(["run", "paper-example1", "--seed", "7", "--out", str(out), "--no-figures",
                 "--rerun", str(tmp_path / "ex1.rrd")]) == 0
    text = capsys.readouterr().out
    assert "containment = 100.0%" in text and "J_o" in text
    assert (out / "trajectory.parquet").exists() and (out / "summary.json").exists()
    assert (tmp_path / "ex1.rrd").stat().st_size > 0
    assert main(["verify", str(out), "--json", str(tmp_path / "verify.json")]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("verify: OK")
    rep = json.loads((tmp_path / "verify.json").read_text())
    assert rep["ok"] and rep["filter_checked"] == 30
    assert main(["view", str(out)]) == 0
    assert (out / "recording.rrd").exists()


def test_bad_input_exits_2_with_a_named_error(tmp_path, capsys):
    assert main(["run", "no-such", "--out", str(tmp_path / "x")]) == 2
    assert "scenario: expected a built-in name" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("steps = 3\ndt = 0.01\ncolour = 'red'\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "y")]) == 2
    assert "unknown key(s) ['colour']" in capsys.readouterr().err


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as ei:
        main(["--help"])
    assert ei.value.code == 0
    text = capsys.readouterr().out
    for cmd in ("run", "verify", "bench", "validate-decoupling", "view", "campaign", "report"):
        assert cmd in text


def test_unreachable_viewer_is_a_named_error_and_keeps_the_file(tmp_path, capsys):
    """No viewer listens on this loopback port: exit 2 naming it, the .rrd and the run's
    files are written anyway (the gRPC client gives up after ~6 s)."""
    import socket

    with socket.socket() as s:  # a free loopback port, closed again: nobody listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "ex1"
    rrd = tmp_path / "ex1.rrd"
    code = main(["run", "paper-example1", "--out", str(out), "--no-figures", "--rerun", str(rrd),
                 "--rerun-connect", f"127.0.0.1:{port}"])
    assert code == 2
    assert f"Rerun viewer at 127.0.0.1:{port}" in capsys.readouterr().err
    assert rrd.stat().st_size > 0 and (out / "trajectory.parquet").exists()
