"""Bad input that used to crash: each is one line naming the file or key (exit 2)."""

from __future__ import annotations

import copy

import pytest
from scenario_texts import example2_doc, example2_toml

from robq_sim.campaign import load_spec
from robq_sim.campaign.spec import MAX_RUNS, parse_spec
from robq_sim.cli import main
from robq_sim.errors import ConfigError
from robq_sim.scenarios import MAX_ENTRY, load_scenario, parse_scenario

BASE = example2_doc(5)
TOML = example2_toml(5)


def _one_line(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_non_utf8_scenario_names_the_file(tmp_path, capsys):
    f = tmp_path / "latin1.toml"
    f.write_bytes(TOML.replace("steps = 5", "# caf\xe9\nsteps = 5").encode("latin-1"))
    with pytest.raises(ConfigError, match=r"scenario '.*latin1.toml': expected UTF-8 text \(TOML\), "
                                          r"found byte 0xe9 at offset 5 \(line 1\)"):
        load_scenario(f)
    line = _one_line(capsys, ["run", str(f), "--out", str(tmp_path / "o")])
    assert line.startswith(f"robq-sim: error: scenario '{f}': expected UTF-8 text")


def test_non_utf8_spec_names_the_file(tmp_path, capsys):
    f = tmp_path / "spec.toml"
    f.write_bytes(b'name = "x"\nscenarios = ["paper-example1"]\ncontrollers = ["ce"]\n'
                  b'noise = ["uniform"]\nseeds = 2 # \xff\n')
    with pytest.raises(ConfigError, match=r"campaign spec '.*spec.toml': expected UTF-8 text \(TOML\), "
                                          r"found byte 0xff at offset \d+ \(line 5\)"):
        load_spec(f)
    line = _one_line(capsys, ["campaign", str(f), "--out", str(tmp_path / "c")])
    assert "campaign spec" in line and "expected UTF-8 text" in line


@pytest.mark.parametrize(("table", "key", "where", "set_"), [
    ("system", "A", "[system].A", lambda m, v: m[0].__setitem__(0, v)),
    ("system", "B", "[system].B", lambda m, v: m[1].__setitem__(0, v)),
    ("system", "C", "[system].C", lambda m, v: m[0].__setitem__(1, v)),
    ("cost", "Q", "[cost].Q", lambda m, v: m[0].__setitem__(0, v)),
    ("cost", "R", "[cost].R", lambda m, v: m[0].__setitem__(0, v)),
    ("bounds", "W", "[bounds].W", lambda m, v: m[1].__setitem__(1, v)),
    ("bounds", "V", "[bounds].V", lambda m, v: m[0].__setitem__(0, v)),
    ("initial", "xhat", "[initial].xhat", lambda m, v: m.__setitem__(1, v)),
    ("initial", "P", "[initial].P", lambda m, v: m[0].__setitem__(0, v)),
])
def test_overflowing_entries_name_the_key(table, key, where, set_):
    doc = copy.deepcopy(BASE)
    set_(doc[table][key], 1e300)
    with pytest.raises(ConfigError) as info:
        parse_scenario(doc)
    msg = str(info.value)
    assert msg.startswith(f"{where}: expected entries of magnitude <= 1e+75")
    assert "found 1e+300 at [" in msg and "\n" not in msg
    # the limit itself is accepted (the check is on the magnitude, not on the problem)
    doc = copy.deepcopy(BASE)
    set_(doc[table][key], MAX_ENTRY if key not in ("Q", "R", "W", "V", "P") else 1.0)
    parse_scenario(doc)


def test_continuous_model_overflowing_after_discretisation():
    doc = copy.deepcopy(BASE)
    doc["system"] = {"A": [[800.0, 0.0], [0.0, -1.0]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]],
                     "continuous": True, "discretisation": "zoh"}
    doc["dt"] = 1.0  # e^800 overflows
    with pytest.raises(ConfigError, match=r"^\[system\]\.A \(discretised, zoh, dt = 1 s\): expected "
                                          r"entries of magnitude <= 1e\+75, found a non-finite one"):
        parse_scenario(doc)


def test_schedule_overflowing_at_its_limit():
    # (s atan k)^2 M tends to (s pi / 2)^2 M: 2.5e76 for s = 1e38
    doc = copy.deepcopy(BASE)
    doc["bounds"]["W"] = {"form": "atan-squared", "scale": 1e38, "matrix": [[1.0, 0.0], [0.0, 1.0]]}
    with pytest.raises(ConfigError, match=r"\[bounds\]\.W: expected entries of magnitude"):
        parse_scenario(doc)


def test_the_cli_error_for_an_overflowing_entry(tmp_path, capsys):
    f = tmp_path / "big.toml"
    f.write_text(TOML.replace("A = [[1.0, 0.01]", "A = [[1e300, 0.01]"))
    line = _one_line(capsys, ["run", str(f), "--out", str(tmp_path / "o")])
    assert line.startswith("robq-sim: error: [system].A: expected entries of magnitude <= 1e+75")


def _spec(**kw):
    doc = {"name": "s", "scenarios": ["paper-example1"], "controllers": ["ce"], "noise": ["uniform"],
           "seeds": 3}
    doc.update(kw)
    return doc


def test_huge_seed_count_is_a_named_limit(tmp_path, capsys):
    with pytest.raises(ConfigError, match=rf"^seeds: expected a count from 1 to {MAX_RUNS} \(or a list "
                                          r"of seeds\), found 1000000000000$"):
        parse_spec(_spec(seeds=1000000000000))
    f = tmp_path / "huge.toml"
    f.write_text('scenarios = ["paper-example1"]\ncontrollers = ["ce"]\nnoise = ["uniform"]\n'
                 "seeds = 1000000000000\n")
    line = _one_line(capsys, ["campaign", str(f), "--out", str(tmp_path / "c")])
    assert line == f"robq-sim: error: seeds: expected a count from 1 to {MAX_RUNS} (or a list of seeds), " \
                   "found 1000000000000"
    assert not (tmp_path / "c").exists()  # refused before anything was made


def test_grid_and_seed_values_have_named_limits():
    with pytest.raises(ConfigError, match=r"expected at most 1000000 runs, found 1500000 = 1 scenarios "
                                          r"x 3 controllers x 1 noise x 500000 seeds"):
        parse_spec(_spec(controllers=["ce", "robust", "lqg"], seeds=500000))
    with pytest.raises(ConfigError, match=r"seeds\[1\]: expected a seed <= 2\*\*63 - 1"):
        parse_spec(_spec(seeds=[1, 2**70]))
    assert parse_spec(_spec(seeds=MAX_RUNS)).n_runs == MAX_RUNS  # the limit itself is accepted


def test_non_utf8_overlay_names_the_file(tmp_path, capsys):
    f = tmp_path / "ov.toml"
    f.write_bytes(b"steps = 5 # \xff\n")
    line = _one_line(capsys, ["run", "paper-example2", "--overlay", str(f), "--out", str(tmp_path / "o")])
    assert line == (f"robq-sim: error: --overlay '{f}': expected UTF-8 text (TOML), found byte 0xff "
                    "at offset 12 (line 1)")
