"""`canopy orchard` refuses an orchard past its stated size before growing any tree."""

import time

from canopy.cli import build_parser, main
from canopy.options import MAX_TREES


def test_too_many_trees_is_refused_at_once(tmp_path, capsys):
    start = time.monotonic()
    code = main(["orchard", "--out", str(tmp_path / "o"), "--rows", "1", "--trees-per-row", "100000"])
    err = capsys.readouterr().err
    assert code == 2 and "--trees-per-row" in err and str(MAX_TREES) in err, err
    assert time.monotonic() - start < 5.0
    assert not (tmp_path / "o").exists()


def test_the_limit_is_stated_in_help():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert f"at most {MAX_TREES} trees" in sub.choices["orchard"].format_help()
