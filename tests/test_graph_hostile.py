"""Graph files and `canopy graph` against hostile values: every one is refused with exit 2 and a message
naming the key or option, before anything runs; a run whose actor failed exits 1."""

import sys

import pytest

from canopy.cli import main

GOOD = """
name = "g"
[[actor]]
name = "src"
type = "actors.examples:NoiseSource"
params = { rate_hz = 50.0, dim = 2 }
[[actor]]
name = "sink"
type = "actors.examples:Collector"
[[connection]]
from = "src.out"
to = "sink.samples"
"""


def _graph(tmp_path, text: str):
    path = tmp_path / "g.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("old", "new", "named"),
    [
        ('to = "sink.samples"', 'to = "sink.samples"\nfeedback = "false"', "feedback"),
        ('to = "sink.samples"', 'to = "sink.samples"\ncapacity = 0', "capacity"),
        ('to = "sink.samples"', 'to = "sink.samples"\ncapacity = -5', "capacity"),
        ('to = "sink.samples"', 'to = "sink.samples"\ncapacity = inf', "capacity"),
        ('to = "sink.samples"', 'to = "sink.samples"\ncapacity = 2.5', "capacity"),
        ("rate_hz = 50.0", "rate_hz = inf", "rate_hz"),
        ("rate_hz = 50.0", "rate_hz = nan", "rate_hz"),
        ("rate_hz = 50.0", "rate_hz = -1.0", "rate_hz"),
        ('type = "actors.examples:NoiseSource"', 'type = ".examples:NoiseSource"', "type"),
        ('type = "actors.examples:NoiseSource"', 'type = "os:system"', "type"),
        ('type = "actors.examples:NoiseSource"', 'type = "actors.examples:"', "type"),
    ],
)
def test_graph_check_refuses_hostile_values_naming_the_key(tmp_path, capsys, old, new, named):
    assert old in GOOD
    path = _graph(tmp_path, GOOD.replace(old, new, 1))
    assert main(["graph", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err


@pytest.mark.parametrize("deadline", ["-1", "0", "inf", "nan", '"soon"'])
def test_watch_deadline_must_be_finite_and_positive(tmp_path, capsys, deadline):
    path = _graph(tmp_path, GOOD + f'[[watch]]\nport = "sink.samples"\ndeadline_s = {deadline}\n')
    assert main(["graph", "check", str(path)]) == 2
    assert "deadline_s" in capsys.readouterr().err


def test_a_module_outside_the_actor_packages_is_never_imported(tmp_path, capsys):
    # a module that would run code on import: it must be refused by name, not imported
    (tmp_path / "evil_mod.py").write_text("raise SystemExit('imported')\n")
    sys.path.insert(0, str(tmp_path))
    try:
        path = _graph(tmp_path, GOOD.replace("actors.examples:NoiseSource", "evil_mod:Actor"))
        assert main(["graph", "check", str(path)]) == 2
        assert "evil_mod" not in sys.modules
        assert "actor packages" in capsys.readouterr().err
    finally:
        sys.path.remove(str(tmp_path))


def test_a_file_that_is_not_utf8_or_not_a_file_is_refused(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_bytes(b'name = "\xff\xfe"\n')
    assert main(["graph", "check", str(path)]) == 2
    assert "UTF-8" in capsys.readouterr().err
    assert main(["graph", "check", str(tmp_path)]) == 2
    assert str(tmp_path) in capsys.readouterr().err


@pytest.mark.parametrize("duration", ["nan", "inf", "-1", "0"])
def test_graph_run_refuses_a_non_finite_duration(tmp_path, capsys, duration):
    assert main(["graph", "run", str(_graph(tmp_path, GOOD)), "--duration", duration]) == 2
    assert "--duration" in capsys.readouterr().err


def test_graph_run_refuses_a_json_path_that_is_a_directory_before_running(tmp_path, capsys):
    path = _graph(tmp_path, GOOD)
    assert main(["graph", "run", str(path), "--duration", "1", "--json", str(tmp_path)]) == 2
    captured = capsys.readouterr()
    assert "--json" in captured.err and "trace_digest" not in captured.out


def test_graph_run_exits_1_when_an_actor_failed(tmp_path, capsys):
    # a negative sample size makes the source raise on its first tick; with no restarts it fails
    path = _graph(tmp_path, GOOD.replace("dim = 2", "dim = -3"))
    assert main(["graph", "run", str(path), "--duration", "1"]) == 1
    assert "failed: src" in capsys.readouterr().out
    assert main(["graph", "run", str(_graph(tmp_path, GOOD)), "--duration", "1"]) == 0
