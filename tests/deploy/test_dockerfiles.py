"""services/<name>/Dockerfile, read as text: sources, stages, pins, user and command."""

from __future__ import annotations

import fnmatch
import json
import re
import tomllib

import pytest

from tests.deploy.deployfiles import (
    ENV_PREFIX,
    REPO,
    SERVICES,
    Instruction,
    check_serve_command,
    compose,
    compose_environment,
    dockerfile,
    dockerfile_args,
    dockerignore_patterns,
    stages,
)

GPU_SERVICES = ("perception", "mapbuilder")
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def final_stages(service: str) -> list[str]:
    """The stages that are images: `cuda` and the default (last) stage."""
    names = list(stages(dockerfile(service)))
    return [*(["cuda"] if service in GPU_SERVICES else []), names[-1]]


def in_stage(service: str, stage: str, keyword: str) -> list[Instruction]:
    return [i for i in dockerfile(service) if i.stage == stage and i.keyword == keyword]


def ignored(path: str) -> bool:
    """Whether .dockerignore keeps `path` (relative, no trailing slash) out of the build context."""
    verdict = False
    for line in dockerignore_patterns():
        negate = line.startswith("!")
        pattern = line.lstrip("!").rstrip("/")
        parts = path.split("/")
        prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
        hit = any(
            fnmatch.fnmatch(prefix, pattern) or fnmatch.fnmatch(prefix, pattern.removeprefix("**/"))
            for prefix in prefixes
        )
        if hit:
            verdict = not negate
    return verdict


@pytest.mark.parametrize("service", SERVICES)
def test_copy_sources_exist_and_reach_the_build_context(service: str) -> None:
    copies = [i for i in dockerfile(service) if i.keyword == "COPY" and "--from=" not in i.args]
    assert copies
    for ins in copies:
        parts = [p for p in ins.args.split() if not p.startswith("--")]
        for source in parts[:-1]:
            path = source.rstrip("/")
            assert (REPO / path).exists(), f"{service}: COPY {source} does not exist in the repository"
            assert not ignored(path), f"{service}: COPY {source} is excluded by .dockerignore"


def test_dockerignore_keeps_local_state_out() -> None:
    for path in (".venv", ".git", "data", "tests", ".env", "core/priormap/__pycache__"):
        assert ignored(path), f".dockerignore should exclude {path}"
    for path in ("core", "services", "clients", "pyproject.toml", "constraints.txt", "README.md"):
        assert not ignored(path), f".dockerignore must not exclude {path}"


@pytest.mark.parametrize("service", SERVICES)
def test_multi_stage_with_the_right_bases(service: str) -> None:
    bases = stages(dockerfile(service))
    assert len(bases) >= 2, "build and runtime stages"
    default = list(bases)[-1]
    assert bases[default] == "python:3.11-slim", f"{service}: the default target runs on python:3.11-slim"
    assert any(source in bases for source in ("build", "build-cpu")), "a separate build stage"
    if service in GPU_SERVICES:
        cuda = bases["cuda"]
        root = bases.get(cuda, cuda)
        assert root.startswith("nvidia/cuda:") and "-runtime-" in root, f"{service}: cuda target on {root}"


@pytest.mark.parametrize("service", SERVICES)
def test_images_run_as_a_non_root_user(service: str) -> None:
    for stage in final_stages(service):
        users = in_stage(service, stage, "USER")
        assert users, f"{service} stage {stage} sets no USER"
        user = users[-1].args.split(":")[0]
        assert user not in ("root", "0"), f"{service} stage {stage} runs as {user}"


def _pip_installs(service: str, stage: str) -> list[str]:
    runs = " && ".join(i.args for i in in_stage(service, stage, "RUN"))
    return [c.strip() for c in re.split(r"&&|;", runs) if "pip install" in c]


def _build_stages(service: str) -> list[str]:
    return [s for s in stages(dockerfile(service)) if s.startswith("build")]


@pytest.mark.parametrize("service", SERVICES)
def test_the_project_installs_with_constraints_and_real_extras(service: str) -> None:
    extras_known = set(PYPROJECT["project"]["optional-dependencies"])
    args = dockerfile_args(dockerfile(service))
    for stage in _build_stages(service):
        project = [c for c in _pip_installs(service, stage) if re.search(r'"\.\[', c)]
        assert len(project) == 1, f"{service} {stage}: one install of the project, got {project}"
        command = project[0]
        assert "-c constraints.txt" in command, f"{service} {stage}: install without constraints.txt"
        extras = re.search(r'"\.\[([^\]]+)\]"', command)
        assert extras
        names = re.sub(r"\$\{?(\w+)\}?", lambda m: args[m[1]], extras[1]).split(",")
        assert set(names) <= extras_known, f"{service}: unknown extras {set(names) - extras_known}"
        assert "dev" not in names
        if service == "maptile":
            assert names == ["maptile"], "map-tile needs neither torch nor the data layer"
        else:
            assert {"model", "data"} <= set(names)


@pytest.mark.parametrize("service", GPU_SERVICES)
def test_torch_goes_first_and_pinned_like_the_makefile(service: str) -> None:
    args = dockerfile_args(dockerfile(service))
    makefile = re.search(r"^TORCH_SPEC \?= (\S+)$", (REPO / "Makefile").read_text(), flags=re.M)
    assert makefile
    assert args["TORCH_SPEC"] == makefile[1], "the image pins the torch the Makefile pins"
    assert args["TORCH_SPEC"] in PYPROJECT["project"]["optional-dependencies"]["model"]
    assert "cpu" in args["TORCH_INDEX"] and "cu" in args["TORCH_CUDA_INDEX"]
    for stage in _build_stages(service):
        installs = _pip_installs(service, stage)
        first = next(i for i, c in enumerate(installs) if "TORCH_SPEC" in c)
        project = next(i for i, c in enumerate(installs) if '".[' in c)
        assert first < project, f"{service} {stage}: torch must be installed before the project"
        assert "--index-url" in installs[first]
        assert "-c constraints.txt" not in installs[first]


def test_maptile_installs_no_torch() -> None:
    instructions = dockerfile("maptile")
    assert not [i for i in instructions if i.keyword in ("RUN", "ARG") and "torch" in i.args.lower()]


@pytest.mark.parametrize("service", SERVICES)
def test_cmd_runs_a_real_serve_sub_command(service: str) -> None:
    for stage in final_stages(service):
        cmds = in_stage(service, stage, "CMD")
        assert cmds, f"{service} stage {stage} has no CMD"
        argv = json.loads(cmds[-1].args)  # exec form: signals reach the service, not a shell
        assert check_serve_command(argv, f"services/{service}/Dockerfile stage {stage}") == service


@pytest.mark.parametrize("service", SERVICES)
def test_exposed_ports_match_compose(service: str) -> None:
    env = compose_environment(compose()["services"][service])
    grpc_port = env[f"{ENV_PREFIX[service]}GRPC_PORT"]
    for stage in final_stages(service):
        exposed = " ".join(i.args for i in in_stage(service, stage, "EXPOSE")).split()
        assert grpc_port in exposed, f"{service} stage {stage} does not EXPOSE {grpc_port}"
