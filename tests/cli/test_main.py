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


def _record_collector(monkeypatch, module_name: str, seen: list, *, error: bool = False):
    """Replace a command's ``run`` by one that records whether the garbage collector is running."""
    import gc
    import importlib

    from sufleca.errors import SuflecaError

    def run(args):
        seen.append(gc.isenabled())
        if error:
            raise SuflecaError("bad input")
        return 0

    monkeypatch.setattr(importlib.import_module(f"sufleca.cli.{module_name}"), "run", run)


def test_one_shot_commands_run_with_the_collector_paused_and_restore_it(monkeypatch, tmp_path, capsys):
    """align (one-shot) runs with the cyclic collector paused, predict (a dataset run) with it
    running; after either, also after an error, the collector is as it was and nothing is frozen."""
    import gc

    from sufleca.cli import ONE_SHOT_COMMANDS

    assert {"align", "demo"} <= ONE_SHOT_COMMANDS and "predict" not in ONE_SHOT_COMMANDS
    seen: list[bool] = []
    _record_collector(monkeypatch, "align", seen, error=True)
    frozen = gc.get_freeze_count()
    assert gc.isenabled()
    assert main(["align", "--image", "a.png", "--depth", "d.png", "--mask", "m.png", "--intrinsics", "k.json",
                 "--cad", "c.ply", "--out", str(tmp_path / "o")]) == 2
    assert "bad input" in capsys.readouterr().err
    _record_collector(monkeypatch, "predict", seen)
    main(["predict", "--data", str(tmp_path), "--out", str(tmp_path / "p.csv")])
    assert seen == [False, True]
    assert gc.isenabled() and gc.get_freeze_count() == frozen


def test_the_console_script_freezes_the_heap_before_the_exit(monkeypatch, tmp_path):
    """main(exiting=True), what ``entry`` runs: every object frozen on the way out (the interpreter's
    last collection then has nothing to walk), the collector itself left running."""
    import gc

    seen: list[bool] = []
    _record_collector(monkeypatch, "predict", seen)
    try:
        assert main(["predict", "--data", str(tmp_path), "--out", str(tmp_path / "p.csv")], exiting=True) == 0
        assert gc.get_freeze_count() > 0 and gc.isenabled() and seen == [True]
    finally:
        gc.unfreeze()
