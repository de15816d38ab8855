"""The CLI reads as one: shared flag names, help and defaults on every flag, and the documented exit codes.

The exit codes are checked on real processes of the command: 2 for a bad flag value, 1 for a service that
refuses the connection.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from typing import Any

import pytest

from priormap_apps.cli.common import (
    INFERENCE_TOKEN,
    READ_TOKEN,
    WRITE_TOKEN,
    resolve_tokens,
    settings_message,
    validated_settings,
)
from priormap_apps.cli.main import build_parser
from tests.support.cli import run_priormap
from tests.support.procs import free_port


def _commands(parser: argparse.ArgumentParser, path: str = "priormap") -> Iterator[tuple[str, Any]]:
    """(command path, parser) of every command that takes flags."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, f"{path} {name}")


def _flags(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if a.option_strings and not isinstance(a, argparse._HelpAction)]


def test_every_flag_has_help_and_its_default_shows() -> None:
    missing = []
    for path, parser in _commands(build_parser()):
        formatter = parser._get_formatter()
        for action in _flags(parser):
            if not action.help:
                missing.append(f"{path} {action.option_strings[0]}")
                continue
            shown = formatter._get_help_string(action) or ""
            if action.default not in (None, False, "", [], ()) and not hasattr(action, "setting"):
                assert "default" in shown, f"{path} {action.option_strings[0]}: {shown}"
    assert not missing, f"flags without help: {missing}"


def test_one_vocabulary() -> None:
    tokens = set()
    for path, parser in _commands(build_parser()):
        for action in _flags(parser):
            flag = action.option_strings[0]
            assert flag not in ("--prior", "--prior-largest-k"), f"{path}: the prior store is --store"
            if flag == "--logs":  # a list of log ids; a count is --num-logs
                assert action.nargs in ("+", "*") and action.type is None, path
            if flag == "--token":
                tokens.add(parser.get_default("token_variable"))
    assert tokens == {READ_TOKEN, WRITE_TOKEN, INFERENCE_TOKEN}


def test_a_token_comes_from_its_role_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    parser = build_parser()
    monkeypatch.setenv(READ_TOKEN, "reader")
    monkeypatch.setenv(WRITE_TOKEN, "writer")
    args = parser.parse_args(["patch", "--city", "SYN", "--x", "0", "--y", "0"])
    resolve_tokens(args)
    assert args.token == "reader"
    args = parser.parse_args(["ingest", "log", "--token", "given"])
    resolve_tokens(args)
    assert args.token == "given"


def test_settings_errors_name_the_flag_or_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    from priormap.errors import InvalidArgument
    from priormap_maptile.settings import load_settings

    with pytest.raises(InvalidArgument, match=r"^--grpc-port: must be ≤ 65535, got 70000$"):
        validated_settings(load_settings, "PRIORMAP_MAPTILE_", grpc_port=70000)
    monkeypatch.setenv("PRIORMAP_MAPTILE_HTTP_PORT", "-1")
    with pytest.raises(InvalidArgument, match=r"^PRIORMAP_MAPTILE_HTTP_PORT: must be ≥ 0, got '-1'$"):
        validated_settings(load_settings, "PRIORMAP_MAPTILE_", grpc_port=None)
    assert (
        settings_message({"type": "int_parsing", "msg": "x", "input": "abc"})
        == "must be an integer, got 'abc'"
    )


def test_help_documents_the_exit_codes() -> None:
    done = run_priormap("--help")
    assert done.returncode == 0
    assert "exit codes:" in done.stdout and "  1  " in done.stdout and "  2  " in done.stdout


def test_a_bad_flag_value_exits_2_naming_the_flag() -> None:
    done = run_priormap("serve", "maptile", "--grpc-port", "70000")
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == ["priormap: error: --grpc-port: must be ≤ 65535, got 70000"]
    done = run_priormap("patch", "--city", "SYN", "--x", "zero", "--y", "0")
    assert done.returncode == 2 and "--x" in done.stderr


def test_a_refused_connection_exits_1() -> None:
    port = free_port()  # nothing listens on it
    done = run_priormap(
        "patch", "--city", "SYN", "--x", "0", "--y", "0", "--maptile", f"127.0.0.1:{port}", "--timeout", "5"
    )
    assert done.returncode == 1, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "UNAVAILABLE" in done.stderr
