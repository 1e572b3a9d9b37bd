import pytest

from sufleca.cli import COMMAND_MODULES, build_parser, main


def test_every_command_registers():
    parser = build_parser()
    text = parser.format_help()
    for name in COMMAND_MODULES:
        assert name in text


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
