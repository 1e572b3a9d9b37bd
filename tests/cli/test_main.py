import pytest

from sufleca.cli import COMMAND_MODULES, build_parser, main


def test_every_command_registers():
    """The parser's commands are exactly the command table, in its order (nothing missing, nothing
    registered twice or from elsewhere)."""
    import argparse

    parser = build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(subs) == 1
    assert list(subs[0].choices) == list(COMMAND_MODULES)


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_unknown_command_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["nope"])
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_one_command_parser_parses_its_arguments():
    args = build_parser("demo").parse_args(["demo", "--out", "x"])
    assert args.command == "demo" and args.out == "x" and callable(args.func)


def test_main_makes_openmp_wait_passively_unless_set(monkeypatch):
    import os

    from sufleca.cli import main

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    assert main([]) == 2
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    main([])
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"


def test_a_command_that_cannot_import_is_named(monkeypatch, capsys):
    """A command whose dependency is missing is reported, never skipped silently."""
    import importlib
    import sys

    monkeypatch.delitem(sys.modules, "sufleca.cli.eval", raising=False)
    real_import_module = importlib.import_module

    def fake_import_module(name, *a, **kw):
        if name == "sufleca.cli.eval":
            raise ImportError("No module named 'missing_dep'")
        return real_import_module(name, *a, **kw)

    monkeypatch.setattr(importlib, "import_module", fake_import_module)
    text = build_parser().format_help()
    err = capsys.readouterr().err
    assert "'eval' unavailable" in err and "missing_dep" in err
    assert "demo" in text
    assert main(["eval", "scan2cad"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "eval" in err[0] and "missing_dep" in err[0]
