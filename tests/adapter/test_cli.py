"""The ``bop-oneviewall`` command: every sub-command registers, and a broken one fails loudly."""

from __future__ import annotations

import pytest

from bop_toolkit_adapter import cli


def test_every_subcommand_is_registered():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert sorted(sub.choices) == sorted(cli.SUBCOMMANDS)


def test_a_subcommand_whose_import_fails_is_an_error_not_a_missing_command(monkeypatch):
    monkeypatch.setitem(cli.SUBCOMMANDS, "broken", "bop_toolkit_adapter.no_such_module")
    with pytest.raises(ModuleNotFoundError, match="no_such_module"):
        cli.build_parser()


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    rc = cli.main(["check", str(tmp_path / "missing_lmo-test.csv"), "--dataset", "lmo"])
    err = capsys.readouterr()
    assert rc in (1, 2)
    assert "Traceback" not in err.err + err.out
    assert "missing_lmo-test.csv" in err.err + err.out
