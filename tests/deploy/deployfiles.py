"""Readers of the deployment files (compose, Dockerfiles, kustomize output) shared by tests/deploy."""

from __future__ import annotations

import functools
import importlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
SERVICES = ("maptile", "perception", "mapbuilder")
COMPOSE_FILES = ("docker-compose.yml", "docker-compose.gpu.yml")
OVERLAYS = ("dev", "prod")
ENV_PREFIX = {name: f"PRIORMAP_{name.upper()}_" for name in SERVICES}

# ---------------------------------------------------------------- compose


class MissingVariable(Exception):
    """A `${VAR:?message}` (or `${VAR?message}`) met an unset variable."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f"{name}: {message}")
        self.name = name
        self.message = message


_VAR = re.compile(
    r"\$(?:(?P<escaped>\$)|\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>[^}]*))?\}"
    r"|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))"
)


def interpolate(text: str, env: Mapping[str, str]) -> str:
    """Compose-style interpolation of one string (`$$`, `${V}`, `${V:-d}`, `${V-d}`, `${V:?e}`, `${V:+a}`)."""

    def replace(match: re.Match[str]) -> str:
        if match["escaped"]:
            return "$"
        name = match["name"] or match["bare"]
        op, arg = match["op"], match["arg"] or ""
        value = env.get(name)
        unset_or_empty = not value
        if op in (":-", "-"):
            missing = unset_or_empty if op == ":-" else value is None
            return arg if missing else str(value)
        if op in (":?", "?"):
            missing = unset_or_empty if op == ":?" else value is None
            if missing:
                raise MissingVariable(name, arg)
            return str(value)
        if op in (":+", "+"):
            present = not unset_or_empty if op == ":+" else value is not None
            return arg if present else ""
        return value or ""

    return _VAR.sub(replace, text)


def interpolate_tree(node: Any, env: Mapping[str, str]) -> Any:
    """Interpolate every string of a parsed YAML tree."""
    if isinstance(node, str):
        return interpolate(node, env)
    if isinstance(node, list):
        return [interpolate_tree(v, env) for v in node]
    if isinstance(node, dict):
        return {k: interpolate_tree(v, env) for k, v in node.items()}
    return node


def strings(node: Any) -> Iterator[str]:
    """Every string value in a parsed YAML tree."""
    if isinstance(node, str):
        yield node
    elif isinstance(node, list):
        for v in node:
            yield from strings(v)
    elif isinstance(node, dict):
        for v in node.values():
            yield from strings(v)


@functools.cache
def compose(name: str = "docker-compose.yml") -> dict[str, Any]:
    """A compose file as parsed YAML (not interpolated); YAML merge keys are resolved by PyYAML."""
    data: dict[str, Any] = yaml.safe_load((REPO / name).read_text())
    return data


def compose_environment(service: dict[str, Any]) -> dict[str, str]:
    """A service's `environment` as a mapping (compose allows a list of NAME=value too)."""
    env = service.get("environment") or {}
    if isinstance(env, list):
        return dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


def required_variables() -> dict[str, str]:
    """Every `${VAR:?message}` of the compose files: name -> message."""
    found: dict[str, str] = {}
    for name in COMPOSE_FILES:
        for text in strings(compose(name)):
            for match in _VAR.finditer(text):
                if match["op"] in (":?", "?"):
                    found[match["name"]] = match["arg"] or ""
    return found


def dummy_environment() -> dict[str, str]:
    """Values for every required variable, so that the compose files interpolate completely."""
    return {name: f"test-{name.lower()}" for name in required_variables()}


# ---------------------------------------------------------------- Dockerfiles


@dataclass(frozen=True)
class Instruction:
    """One Dockerfile instruction; `stage` is the name (or index) of the stage it belongs to."""

    keyword: str
    args: str
    stage: str


def dockerfile(service: str) -> list[Instruction]:
    """The instructions of services/<service>/Dockerfile, continuation lines joined, comments dropped."""
    lines: list[str] = []
    pending = ""
    for raw in (REPO / "services" / service / "Dockerfile").read_text().splitlines():
        stripped = raw.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        if pending and stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        lines.append(pending + stripped)
        pending = ""
    out: list[Instruction] = []
    stage = "<global>"
    count = 0
    for line in lines:
        keyword, _, args = line.partition(" ")
        keyword = keyword.upper()
        if keyword == "FROM":
            parts = args.split()
            stage = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else str(count)
            count += 1
        out.append(Instruction(keyword, args.strip(), stage))
    return out


def dockerfile_args(instructions: list[Instruction]) -> dict[str, str]:
    """Defaults of the global ARGs (before the first FROM)."""
    defaults: dict[str, str] = {}
    for ins in instructions:
        if ins.keyword == "ARG" and ins.stage == "<global>" and "=" in ins.args:
            name, value = ins.args.split("=", 1)
            defaults[name] = value.strip('"')
    return defaults


def dockerfile_env(instructions: list[Instruction]) -> dict[str, dict[str, str]]:
    """ENV assignments per stage (the `NAME=value ...` form)."""
    env: dict[str, dict[str, str]] = {}
    for ins in instructions:
        if ins.keyword == "ENV":
            for token in shlex.split(ins.args):
                name, _, value = token.partition("=")
                env.setdefault(ins.stage, {})[name] = value
    return env


def stages(instructions: list[Instruction]) -> dict[str, str]:
    """Stage name -> image it starts from (ARG defaults resolved)."""
    args = dockerfile_args(instructions)
    out: dict[str, str] = {}
    for ins in instructions:
        if ins.keyword == "FROM":
            base = ins.args.split()[0]
            out[ins.stage] = re.sub(r"\$\{?(\w+)\}?", lambda m: args.get(m[1], m[0]), base)
    return out


def dockerignore_patterns() -> list[str]:
    """The non-comment lines of .dockerignore."""
    text = (REPO / ".dockerignore").read_text()
    return [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]


# ---------------------------------------------------------------- the CLI


# Prints, as JSON, what `python -m priormap_apps.cli.main serve [<service>] --help` prints, building the
# parser once: one process instead of one per command (the parser imports every command module).
_HELP_SCRIPT = """
import contextlib, io, json, re, sys
from priormap_apps.cli.main import build_parser

def help_of(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        build_parser().parse_args([*argv, "--help"])
    return out.getvalue()

helps = {"serve": help_of(["serve"])}
match = re.search(r"[{]([^}]*)[}]", helps["serve"])
for service in (match[1].split(",") if match else []):
    helps["serve " + service] = help_of(["serve", service])
json.dump(helps, sys.stdout)
"""


@functools.cache
def _cli_helps() -> dict[str, str]:
    result = subprocess.run(
        [sys.executable, "-c", _HELP_SCRIPT],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
        check=False,
    )
    assert result.returncode == 0, f"priormap serve --help failed: {result.stderr[-2000:]}"
    helps: dict[str, str] = json.loads(result.stdout)
    return helps


def cli_help(*argv: str) -> str:
    """The output of `python -m priormap_apps.cli.main <argv> --help` (argv: `serve` or `serve <service>`)."""
    key = " ".join(argv)
    helps = _cli_helps()
    assert key in helps, f"`priormap {key}` does not exist"
    return helps[key]


@functools.cache
def serve_subcommands() -> tuple[str, ...]:
    """The services `priormap serve` knows, from its --help usage line."""
    match = re.search(r"\{([^}]*)\}", cli_help("serve"))
    assert match, f"no sub-command list in `priormap serve --help`:\n{cli_help('serve')}"
    return tuple(match[1].split(","))


SETTINGS_MODULES = ("priormap_{}.settings", "priormap_{}.serving.settings")


def settings_module(service: str) -> Any:
    """The module of a service's settings, or a skip while that service's settings do not exist yet."""
    for pattern in SETTINGS_MODULES:
        name = pattern.format(service)
        try:
            return importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not name.startswith(exc.name):
                raise  # the module exists but one of its imports is missing: a real error
    pytest.skip(f"no settings module for {service} yet (looked for {', '.join(SETTINGS_MODULES)})")


def settings_class(service: str) -> Any:
    """The pydantic-settings class of a service: the one whose env prefix is PRIORMAP_<SERVICE>_."""
    from pydantic_settings import BaseSettings

    module = settings_module(service)
    for value in vars(module).values():
        if (
            isinstance(value, type)
            and issubclass(value, BaseSettings)
            and value is not BaseSettings
            and value.model_config.get("env_prefix") == ENV_PREFIX[service]
        ):
            return value
    raise AssertionError(f"{module.__name__} has no BaseSettings with env_prefix {ENV_PREFIX[service]}")


def check_serve_command(argv: list[str], where: str) -> str:
    """Assert that argv is `priormap serve <service> [--flag ...]` with a real sub-command and flags.

    Returns the service name. Skips when the service's `serve` sub-command and settings are both not
    written yet (they are being written beside this deployment); fails when the settings exist but the
    sub-command does not.
    """
    assert argv[:2] == ["priormap", "serve"], f"{where}: {argv} is not `priormap serve ...`"
    assert len(argv) >= 3, f"{where}: {argv} names no service"
    service = argv[2]
    assert service in SERVICES, f"{where}: unknown service {service!r}"
    if service not in serve_subcommands():
        settings_module(service)  # skips while the service is not written yet
        raise AssertionError(
            f"{where}: `priormap serve {service}` is not a sub-command ({serve_subcommands()}) "
            f"although priormap_{service}.settings exists"
        )
    help_text = cli_help("serve", service)
    for token in argv[3:]:
        if token.startswith("--"):
            flag = token.split("=", 1)[0]
            assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", help_text), (
                f"{where}: `priormap serve {service}` has no flag {flag}:\n{help_text}"
            )
    return service


# ---------------------------------------------------------------- kustomize


def kubectl() -> str:
    """The kubectl binary, or a skip with the reason."""
    found = shutil.which("kubectl")
    if found is None:
        pytest.skip("kubectl is not installed: cannot render deploy/overlays (kubectl kustomize)")
    return found


@functools.cache
def render(overlay: str) -> tuple[dict[str, Any], ...]:
    """`kubectl kustomize deploy/overlays/<overlay>` as parsed objects (no cluster needed)."""
    result = subprocess.run(
        [kubectl(), "kustomize", str(REPO / "deploy" / "overlays" / overlay)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env={**os.environ, "KUBECONFIG": os.devnull},
    )
    assert result.returncode == 0, f"kubectl kustomize deploy/overlays/{overlay} failed:\n{result.stderr}"
    return tuple(doc for doc in yaml.safe_load_all(result.stdout) if doc)


def objects(overlay: str, kind: str) -> dict[str, dict[str, Any]]:
    """Rendered objects of one kind, by name."""
    return {o["metadata"]["name"]: o for o in render(overlay) if o["kind"] == kind}


WORKLOAD_KINDS = ("Deployment", "StatefulSet", "Job")


def containers(workload: dict[str, Any]) -> list[dict[str, Any]]:
    """The containers (init containers included) of a Deployment, StatefulSet or Job."""
    spec = workload["spec"]["template"]["spec"]
    return [*spec.get("initContainers", []), *spec["containers"]]


def manifest_environment(overlay: str) -> Iterator[tuple[str, str, dict[str, Any]]]:
    """(workload, container, env entry) of every rendered Deployment, StatefulSet and Job."""
    for kind in WORKLOAD_KINDS:
        for name, workload in objects(overlay, kind).items():
            for container in containers(workload):
                for entry in container.get("env", []):
                    yield name, container["name"], entry


_QUANTITY = {
    "": 1,
    "m": 1e-3,
    "Ki": 2**10,
    "Mi": 2**20,
    "Gi": 2**30,
    "Ti": 2**40,
    "k": 1e3,
    "M": 1e6,
    "G": 1e9,
}


def quantity(value: str | int | float) -> float:
    """A Kubernetes resource quantity as a number (cores or bytes)."""
    match = re.fullmatch(r"([0-9.]+)([A-Za-z]*)", str(value))
    assert match and match[2] in _QUANTITY, f"unreadable quantity {value!r}"
    return float(match[1]) * _QUANTITY[match[2]]
