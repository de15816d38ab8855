"""Detection AP per evaluated class of two or more `priormap eval` reports, as grouped bars.

    .venv/bin/python scripts/per_class_ap.py OUT.png LABEL=EVAL_DIR [LABEL=EVAL_DIR ...]

Each EVAL_DIR is a `priormap eval --out` holding `metrics.json` (its `predictions` run, subset `all`,
not a `--baseline`); the classes are those the detection mean averages over.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # after the backend


def detection(eval_dir: Path) -> dict[str, object]:
    """The detection results of the report's `predictions` run over all samples."""
    metrics = json.loads((eval_dir / "metrics.json").read_text())
    result = next(r for r in metrics["results"] if r["subset"] == "all" and r["run"] == "predictions")
    found: dict[str, object] = result["detection"]
    return found


def main(out: Path, runs: list[tuple[str, Path]]) -> None:
    results = [(label, detection(path)) for label, path in runs]
    classes = list(results[0][1]["averaged_categories"])  # type: ignore[call-overload]
    width = 0.8 / len(results)
    fig, ax = plt.subplots(figsize=(1.1 * len(classes) + 2, 3.6))
    for i, (label, det) in enumerate(results):
        per_class = det["per_class"]  # type: ignore[index]
        aps = [per_class[c]["AP"] for c in classes]
        xs = [j + (i - (len(results) - 1) / 2) * width for j in range(len(classes))]
        ax.bar(xs, aps, width, label=f"{label} (mAP {det['mAP']:.3f})")  # type: ignore[index]
    ax.set_xticks(range(len(classes)), [c.replace("_", " ").lower() for c in classes], rotation=20)
    ax.set_ylabel("AP (held-out drives)")
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    pairs = [arg.split("=", 1) for arg in sys.argv[2:]]
    main(Path(sys.argv[1]), [(label, Path(path)) for label, path in pairs])
