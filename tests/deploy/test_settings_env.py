"""Every PRIORMAP_<SERVICE>_* variable set by compose, a Dockerfile or a manifest is a real setting."""

from __future__ import annotations

import os
import shutil
from typing import Any

import pytest

from tests.deploy.deployfiles import (
    COMPOSE_FILES,
    ENV_PREFIX,
    OVERLAYS,
    SERVICES,
    compose,
    compose_environment,
    dockerfile,
    dockerfile_env,
    dummy_environment,
    interpolate_tree,
    manifest_environment,
    settings_class,
)


def environment_sources(service: str) -> list[tuple[str, dict[str, str]]]:
    """(where, {name: value}) for each place that configures the service; values resolved where static."""
    prefix = ENV_PREFIX[service]
    sources: list[tuple[str, dict[str, str]]] = []
    for file in COMPOSE_FILES:
        resolved = interpolate_tree(compose(file), dummy_environment())
        for name, entry in resolved["services"].items():
            env = {k: v for k, v in compose_environment(entry).items() if k.startswith(prefix)}
            if env:
                sources.append((f"{file} service {name}", env))
    for stage, env in dockerfile_env(dockerfile(service)).items():
        picked = {k: v for k, v in env.items() if k.startswith(prefix)}
        if picked:
            sources.append((f"services/{service}/Dockerfile stage {stage}", picked))
    if shutil.which("kubectl"):
        for overlay in OVERLAYS:
            env = {}
            for workload, container, entry in manifest_environment(overlay):
                if entry["name"].startswith(prefix):
                    # values from Secrets and ConfigMaps are checked by name only
                    env[entry["name"]] = entry.get("value", f"<from {workload}/{container}>")
            if env:
                sources.append((f"deploy/overlays/{overlay}", env))
    return sources


def _field_names(cls: Any) -> set[str]:
    return set(cls.model_fields)


@pytest.mark.parametrize("service", SERVICES)
def test_every_variable_names_a_setting(service: str) -> None:
    cls = settings_class(service)
    prefix = ENV_PREFIX[service]
    sources = environment_sources(service)
    assert sources, f"nothing configures {service}"
    unknown = [
        f"{where}: {name}"
        for where, env in sources
        for name in env
        if name[len(prefix) :].lower() not in _field_names(cls)
    ]
    assert not unknown, f"not fields of {cls.__name__}:\n" + "\n".join(unknown)


@pytest.mark.parametrize("service", SERVICES)
def test_literal_values_validate(service: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each source's literal values parse as the settings class reads them (JSON lists, ints, patterns)."""
    from pydantic import ValidationError

    cls = settings_class(service)
    prefix = ENV_PREFIX[service]
    for where, env in environment_sources(service):
        with monkeypatch.context() as patch:
            for name in [n for n in os.environ if n.startswith(prefix)]:
                patch.delenv(name)
            literal = {k: v for k, v in env.items() if not v.startswith("<from ")}
            for name, value in literal.items():
                patch.setenv(name, value)
            try:
                cls()
            except ValidationError as exc:  # pragma: no cover - the message is the point
                mine = [e for e in exc.errors() if f"{prefix}{e['loc'][0]}".upper() in literal]
                assert not mine, f"{where}: {mine}"


def test_maptile_reads_the_compose_settings_as_intended(monkeypatch: pytest.MonkeyPatch) -> None:
    cls = settings_class("maptile")
    resolved = interpolate_tree(compose(), dummy_environment())["services"]["maptile"]
    for name, value in compose_environment(resolved).items():
        monkeypatch.setenv(name, value)
    settings = cls()
    assert settings.zenoh_connect == ["tcp/zenoh:7447"]
    assert settings.zenoh_mode == "client"
    assert settings.store.startswith("s3://")
    assert settings.grpc_host == "0.0.0.0" and settings.http_host == "0.0.0.0"
    assert settings.write_token.get_secret_value() == "test-priormap_write_token"
