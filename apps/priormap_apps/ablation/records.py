"""Settings records of an ablation's directories (`rows/<row>/row.json`, `stores/stores.json`).

A directory is claimed by the settings that make its contents: the first run writes the record, a later
run with other settings is refused rather than mixing two runs' results in one directory.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from priormap.errors import FailedPrecondition


def claim_directory(directory: Path, name: str, wanted: dict[str, Any], field: str, remedy: str) -> None:
    """Write `directory/name` with `wanted`, or check that the record there equals it.

    Args:
        directory: the directory the record describes.
        name: the record's file name.
        wanted: the settings (JSON-able; compared as read back, so tuples equal lists).
        field: the argument named in errors (e.g. `rows`).
        remedy: what the user can do, appended to errors.

    Raises:
        FailedPrecondition: the record differs (the message names the differing keys), or the directory
            holds files but no record (unknown settings).
    """
    path = directory / name
    wanted = json.loads(json.dumps(wanted))
    if path.is_file():
        found = json.loads(path.read_text())
        if found != wanted:
            changed = sorted(k for k in set(found) | set(wanted) if found.get(k) != wanted.get(k))
            raise FailedPrecondition(
                field, f"{directory} was made with other settings ({', '.join(changed)} differ); {remedy}"
            )
        return
    if directory.is_dir() and any(directory.iterdir()):
        raise FailedPrecondition(
            field, f"{directory} holds results without a {name} (unknown settings); {remedy}"
        )
    directory.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(wanted, indent=1, sort_keys=True))
    tmp.replace(path)
