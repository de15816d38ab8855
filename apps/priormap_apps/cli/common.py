"""What every command shares: the help format, the token flags and the mapping of settings errors to flags.

Tokens come from one environment variable per role, the same names as `deploy/compose.env.example`:
`PRIORMAP_READ_TOKEN` (map-tile reads), `PRIORMAP_WRITE_TOKEN` (map-tile writes and job submission) and
`PRIORMAP_INFERENCE_TOKEN` (perception calls). A `--token` flag overrides the variable; the variable is
read when the command runs, so `--help` never prints a token.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Mapping
from typing import Any

READ_TOKEN = "PRIORMAP_READ_TOKEN"
WRITE_TOKEN = "PRIORMAP_WRITE_TOKEN"
INFERENCE_TOKEN = "PRIORMAP_INFERENCE_TOKEN"

EXIT_CODES = """exit codes:
  0  success
  1  the command failed while running: a service that cannot be reached or answers with an internal
     error, a timeout, a resource limit of the moment
  2  the command line or its input is wrong: a bad flag or value, a missing file, a name the service
     does not know, a token it refuses, a state that conflicts with the request (e.g. --out exists)"""


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that ends each flag's text with its default, unless the text already says what it is.

    `None` and `False` defaults are left out: they mean "not given", which the help text describes.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        setting = getattr(action, "setting", None)
        if setting is not None:
            return f"{text} (default: {setting_default(*setting)})"
        default = action.default
        if (
            not action.option_strings
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or "default" in text
            or default in ("", [], ())
        ):
            return text
        shown = " ".join(str(v) for v in default) if isinstance(default, list | tuple) else "%(default)s"
        return f"{text} (default: {shown})"


SettingSource = tuple[str, str, str]  # (module, settings class, field)


def add_setting_argument(
    parser: argparse.ArgumentParser, flag: str, source: tuple[str, str], field: str, help: str, **kw: Any
) -> argparse.Action:
    """A flag that overrides a service setting; `--help` shows the setting's variable and default.

    The settings module is imported only to format the help, so the CLI starts without it.
    """
    action = parser.add_argument(flag, default=None, help=help, **kw)
    action.setting = (*source, field)  # type: ignore[attr-defined]  # read by DefaultsHelpFormatter
    return action


def setting_default(module_name: str, class_name: str, field: str) -> str:
    """`$PRIORMAP_MAPTILE_GRPC_PORT, else 50051`: where an omitted flag's value comes from."""
    import importlib

    settings = getattr(importlib.import_module(module_name), class_name)
    prefix = settings.model_config.get("env_prefix", "")
    info = settings.model_fields[field]
    value = info.get_default(call_default_factory=True)
    shown = value if value not in ("", [], None) else "none"
    return f"${prefix}{field.upper()}, else {shown}"


def add_token_argument(parser: argparse.ArgumentParser, variable: str, what: str) -> None:
    """`--token`, read from `variable` when the flag is not given (see `resolve_tokens`)."""
    parser.add_argument(
        "--token",
        default=None,
        help=f"{what} (default: ${variable}, else none)",
    )
    parser.set_defaults(token_variable=variable)


def resolve_tokens(args: argparse.Namespace) -> None:
    """Fill `args.token` from its role's environment variable where the flag was not given."""
    variable = getattr(args, "token_variable", None)
    if variable is not None and getattr(args, "token", None) is None:
        args.token = os.environ.get(variable, "")


def validated_settings(
    loader: Callable[..., Any],
    env_prefix: str,
    flags: Mapping[str, str] | None = None,
    **overrides: object,
) -> Any:
    """`loader(**overrides)`, with a validation error named by the flag (or variable) that set the value.

    `flags` maps a settings field to its flag where the name is not the field's (`--` + dashes).

    Raises:
        InvalidArgument: a value is out of range or malformed, e.g. `--grpc-port: must be ≤ 65535`.
    """
    from pydantic import ValidationError

    from priormap.errors import InvalidArgument

    try:
        return loader(**overrides)
    except ValidationError as exc:
        error = exc.errors()[0]
        field = str(error["loc"][0]) if error["loc"] else ""
        if not field:  # a check across several settings
            name = "settings"
        elif overrides.get(field) is not None:
            name = (flags or {}).get(field, "--" + field.replace("_", "-"))
        else:
            name = env_prefix + field.upper()
        raise InvalidArgument(name, settings_message(error)) from exc


_BOUNDS = {"less_than_equal": "≤", "less_than": "<", "greater_than_equal": "≥", "greater_than": ">"}


def settings_message(error: Mapping[str, Any]) -> str:
    """A short message for one pydantic error: `must be ≤ 65535, got 70000`."""
    kind = str(error.get("type", ""))
    context = error.get("ctx") or {}
    got = f", got {error['input']!r}" if "input" in error and not isinstance(error["input"], dict) else ""
    for key, symbol in _BOUNDS.items():
        if kind == key:
            bound = next(iter(context.values()), "")
            return f"must be {symbol} {bound}{got}"
    if kind in ("int_parsing", "int_type"):
        return f"must be an integer{got}"
    if kind in ("float_parsing", "float_type"):
        return f"must be a number{got}"
    if kind == "literal_error":
        return f"must be one of {context.get('expected', '')}{got}"
    if kind == "extra_forbidden":
        return "is not a setting"
    message = str(error.get("msg", "invalid value")).removeprefix("Value error, ")
    return message[:1].lower() + message[1:] + got


def parse_tiles(city: str, specs: list[str]) -> list[Any]:
    """TileKeys of `--tile TX,TY` values of `city` (InvalidArgument naming --tile otherwise)."""
    from priormap.errors import InvalidArgument
    from priormap.mapformat import TileKey, validate_city

    if specs and not city:
        raise InvalidArgument("tile", "--tile needs --city")
    if specs:
        validate_city(city)
    tiles = []
    for spec in specs:
        try:
            tx, ty = (int(p) for p in spec.split(","))
        except ValueError as exc:
            raise InvalidArgument("tile", f"--tile {spec!r} is not TX,TY (two integers)") from exc
        tiles.append(TileKey(city, tx, ty))
    return tiles
