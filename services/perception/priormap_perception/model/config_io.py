"""Configurations as data: `--set KEY=VALUE` overrides, dictionaries in checkpoints, and YAML files.

A file is type-checked field by field against `paper()`, so a typo or a wrong type is refused in one line.
"""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

from priormap.errors import InvalidArgument, NotFound
from priormap_perception.model.config import (
    BackboneConfig,
    BevGridConfig,
    BevSegmentationConfig,
    DecoderConfig,
    DetectionHeadConfig,
    FPNConfig,
    FusionConfig,
    GridMaskConfig,
    LSSConfig,
    MapEncoderConfig,
    MapHeadConfig,
    ModelConfig,
    PerspectiveConfig,
)
from priormap_perception.model.presets import paper, preset


def _parse_value(key: str, text: str, current: object) -> object:
    """`text` as a value of `current`'s type (JSON syntax: true, 0.5, [1, 2]; bare words are strings)."""
    try:
        value: object = json.loads(text)
    except json.JSONDecodeError:
        value = text
    if isinstance(current, bool):
        ok = isinstance(value, bool)
    elif isinstance(current, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(current, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value  # type: ignore[arg-type]  # a number, checked just above
    elif isinstance(current, tuple):
        ok = isinstance(value, list) and len(value) == len(current)
        if ok:
            assert isinstance(value, list)
            value = tuple(_parse_value(key, json.dumps(v), c) for v, c in zip(value, current, strict=True))
    elif isinstance(current, str):
        ok = isinstance(value, str)
    else:
        ok = False
    if not ok:
        raise InvalidArgument("set", f"{key}={text}: expected a value like {json.dumps(current)}")
    return value


def with_overrides(config: ModelConfig, overrides: Sequence[str]) -> ModelConfig:
    """`config` with `section.field=value` settings replaced (e.g. `fpn.unit_scale=false`).

    The value must have the type of the field it replaces; the name gets `+key=value` per setting, so a
    checkpoint records what it was trained with, and the result is validated like any config.

    Raises:
        InvalidArgument: malformed setting, unknown field, wrong type or an inconsistent result.
    """

    def replace(node: object, path: list[str], key: str, text: str) -> object:
        if not dataclasses.is_dataclass(node) or isinstance(node, type):
            raise InvalidArgument("set", f"{key}: {'.'.join(path)} is not a settings section")
        names = [f.name for f in dataclasses.fields(node)]
        if path[0] not in names:
            raise InvalidArgument("set", f"{key}: unknown field {path[0]!r}; known: {', '.join(names)}")
        current = getattr(node, path[0])
        if len(path) == 1:
            if current is None or dataclasses.is_dataclass(current):
                raise InvalidArgument("set", f"{key}: a section, not a field; set one of its fields")
            value = _parse_value(key, text, current)
            hint = typing.get_type_hints(type(node))[path[0]]
            if typing.get_origin(hint) is Literal and value not in typing.get_args(hint):
                choices = ", ".join(map(str, typing.get_args(hint)))
                raise InvalidArgument("set", f"{key}={text}: expected one of {choices}")
        elif current is None:
            raise InvalidArgument("set", f"{key}: {path[0]} is off in {config.name}")
        else:
            value = replace(current, path[1:], key, text)
        return dataclasses.replace(node, **{path[0]: value})

    out = config
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key or any(not part for part in key.split(".")):
            raise InvalidArgument("set", f"{item!r}: expected section.field=value")
        if key == "name":
            raise InvalidArgument("set", "the name is derived from the preset and the settings")
        result = replace(out, key.split("."), key, text)
        assert isinstance(result, ModelConfig)
        out = result
    if overrides:
        out = dataclasses.replace(out, name=config.name + "".join(f"+{item}" for item in overrides))
    return out


def config_to_dict(config: ModelConfig) -> dict[str, object]:
    """A JSON-able nested dict of `config` (for checkpoints)."""
    return dataclasses.asdict(config)


def config_from_dict(data: dict[str, object]) -> ModelConfig:
    """Inverse of `config_to_dict`.

    Raises:
        InvalidArgument: unknown or missing fields.
    """
    sections: dict[str, type] = {
        "grid": BevGridConfig,
        "backbone": BackboneConfig,
        "fpn": FPNConfig,
        "lss": LSSConfig,
        "map_encoder": MapEncoderConfig,
        "fusion": FusionConfig,
        "grid_mask": GridMaskConfig,
        "perspective": PerspectiveConfig,
        "bev_segmentation": BevSegmentationConfig,
    }
    heads: dict[str, type] = {"detection": DetectionHeadConfig, "mapping": MapHeadConfig}

    def build(cls: type, values: object) -> object:
        if not isinstance(values, dict):
            raise InvalidArgument("config", f"{cls.__name__} expects a mapping")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise InvalidArgument("config", f"unknown {cls.__name__} fields: {sorted(unknown)}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        if "decoder" in kwargs:
            kwargs["decoder"] = build(DecoderConfig, kwargs["decoder"])
        return cls(**kwargs)

    top: dict[str, object] = {}
    for key, value in data.items():
        if key in sections:
            top[key] = None if value is None else build(sections[key], value)
        elif key in heads:
            top[key] = build(heads[key], value)
        else:
            top[key] = tuple(value) if isinstance(value, list) else value
    out = build(ModelConfig, top)
    assert isinstance(out, ModelConfig)
    return out


CONFIG_FILE_SUFFIXES = (".yaml", ".yml")


def load_config(name_or_file: str) -> ModelConfig:
    """A preset by name (`preset`), or the YAML file of a `write_config` (e.g. a run's `config.yaml`).

    Raises:
        InvalidArgument: an unknown preset, or a file that is not a valid configuration.
        NotFound: a configuration file that does not exist.
    """
    if not name_or_file.endswith(CONFIG_FILE_SUFFIXES):
        return preset(name_or_file)
    import yaml  # the model extra's; imported where a file is read

    path = Path(name_or_file)
    if not path.is_file():
        raise NotFound("config", f"no configuration file {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        line = f" (line {where.line + 1})" if where is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise InvalidArgument("config", f"{path} is not YAML{line}: {problem}") from exc
    if not isinstance(data, dict):
        raise InvalidArgument("config", f"{path} must hold a mapping of configuration fields")
    try:
        config = config_from_dict(data)
    except (TypeError, ValueError) as exc:  # a field of the wrong type, checked by the dataclasses
        raise InvalidArgument("config", f"{path}: {exc}") from exc
    _check_types(config, paper(), "")
    return config


def _check_types(value: object, reference: object, where: str) -> None:
    """Raise `InvalidArgument` where a field of `value` has another type than in `reference` (a preset)."""
    if dataclasses.is_dataclass(reference) and dataclasses.is_dataclass(value):
        for f in dataclasses.fields(reference):
            _check_types(getattr(value, f.name), getattr(reference, f.name), f"{where}{f.name}.")
        return
    if value is None or reference is None:
        return  # an optional section (a camera-only model has no map encoder)
    if isinstance(reference, tuple) and isinstance(value, tuple):
        if reference and value:
            for item in value:
                _check_types(item, reference[0], where)
        return
    ok = _same_kind(value, reference)
    if not ok:
        name = where.rstrip(".")
        raise InvalidArgument("config", f"{name}: expected {type(reference).__name__}, got {value!r}")


def _same_kind(value: object, reference: object) -> bool:
    """Whether `value` may stand where `reference` does (an int for a float; a bool only for a bool)."""
    if isinstance(reference, bool):
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if isinstance(reference, float):
        return isinstance(value, int | float)
    return isinstance(value, type(reference))


def write_config(config: ModelConfig, path: str | Path) -> Path:
    """Write `config` as YAML that `load_config` reads back equal (atomically: a temporary file renamed)."""
    import yaml

    def plain(value: object) -> object:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [plain(v) for v in value]
        return value

    file = Path(path)
    tmp = file.with_name(file.name + ".tmp")
    tmp.write_text(yaml.safe_dump(plain(config_to_dict(config)), sort_keys=False))
    os.replace(tmp, file)
    return file
