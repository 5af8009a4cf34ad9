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
    """Bad input (BopInputError) is exit 2 and one line on stderr naming the file; ``check`` of a
    file that is not there is the checker's verdict (exit 1: the CSV is not submittable)."""
    out = tmp_path / "r" / "oneviewall_lmo-test.csv"
    for argv in (
        ["run", "--dataset", "lmo", "--bop-path", str(tmp_path / "nowhere"), "--detections", "gt", "--out", str(out)],
        [
            "eval",
            "--dataset",
            "lmo",
            "--bop-path",
            str(tmp_path / "nowhere"),
            "--results",
            str(out),
            "--out",
            str(tmp_path),
        ],
    ):
        rc = cli.main(argv)
        err = capsys.readouterr()
        assert rc == 2, argv
        assert err.err.splitlines() == [f"error: {tmp_path / 'nowhere'}: dataset root is not a folder"], argv
        assert "Traceback" not in err.err + err.out
    rc = cli.main(["check", str(tmp_path / "missing_lmo-test.csv"), "--dataset", "lmo"])
    err = capsys.readouterr()
    assert rc == 1
    assert "Traceback" not in err.err + err.out
    assert f"{tmp_path / 'missing_lmo-test.csv'}: error: file not found" in err.err


@pytest.mark.slow
def test_a_subcommand_imports_only_its_own_module():
    """``bop-oneviewall run ...`` builds only run's parser: the evaluation (BOP19 and BOP 2024),
    mini-split and training modules are not imported (a second of start-up per call); the full
    parser still lists all."""
    import subprocess
    import sys

    code = (
        "import sys; from bop_toolkit_adapter import cli; p = cli.build_parser('run'); "
        "print(sorted(next(a for a in p._actions if a.dest == 'command').choices)); "
        "print(sorted(m for m in ('bop_toolkit_adapter.eval.api', 'bop_toolkit_adapter.eval.bop24', "
        "'bop_toolkit_adapter.sim.mini.cli', 'bop_oneviewall.train.cli') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "['run']" and out[1] == "[]"


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    assert all(name in text for name in cli.SUBCOMMANDS)
