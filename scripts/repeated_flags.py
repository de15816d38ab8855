"""How often a second drive flags a cell again: inside the world's changes and outside them.

    .venv/bin/python scripts/repeated_flags.py OUT WORLD

OUT is an `eval-changes --out` (its store holds every drive's change record), WORLD its world. A flagged
cell is inside a change when it lies within one cell of the change's true cells (the scoring's rule); it
is repeated when records of two or more drives flag it or one of its 8 neighbours.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from priormap_apps.evaluation.changes import ChangeTruth, _near
from priormap_maptile.store import MapStore

Cell = tuple[int, int]


def flagging_drives(out: Path) -> dict[Cell, set[str]]:
    """Every flagged cell -> the drives whose records flag it."""
    store = MapStore(str(out / "map.zarr"), create=False)
    drives: dict[Cell, set[str]] = {}
    for manifest in store.list_manifests():
        doc = store.read_changes(manifest.meta.traversal_id, manifest.version)
        for change in doc.tiles if doc is not None else ():
            for x, y in change.cells.tolist():
                drives.setdefault((x, y), set()).add(doc.traversal_id)
    return drives


def repeated(cell: Cell, drives: dict[Cell, set[str]]) -> bool:
    """Two or more drives flag the cell or a neighbour."""
    seen = set().union(
        *(drives.get((cell[0] + dx, cell[1] + dy), set()) for dx in (-1, 0, 1) for dy in (-1, 0, 1))
    )
    return len(seen) >= 2


def main(out: Path, world: Path) -> None:
    truths = [ChangeTruth.from_json(e) for e in json.loads((world / "world.json").read_text())["changes"]]
    true_cells: set[Cell] = set().union(*(t.cells() for t in truths))
    drives = flagging_drives(out)
    flagged = set(drives)
    inside = _near(flagged, true_cells)
    for name, cells in (("inside the changes", inside), ("outside them", flagged - inside)):
        print(f"{name}: {sum(repeated(c, drives) for c in cells)} of {len(cells)} flagged cells repeated")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
