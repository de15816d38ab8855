"""Metric logs: a CSV file, plus TensorBoard when it is installed."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any


class MetricLog:
    """Appends one row per logged step to `<dir>/metrics.csv` (and TensorBoard scalars if available)."""

    def __init__(self, directory: str | Path, tensorboard: bool = True) -> None:
        self.path = Path(directory) / "metrics.csv"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fields: list[str] | None = None
        if self.path.exists():
            with self.path.open() as f:
                header = f.readline().strip()
            self._fields = header.split(",") if header else None
        self._writer: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # TensorBoard is optional
                self._writer = None
            else:
                self._writer = SummaryWriter(str(self.path.parent / "tensorboard"))

    def log(self, step: int, values: dict[str, float]) -> None:
        """Write one row (the first row fixes the columns; later unknown keys are dropped)."""
        row = {"step": step, **values}
        if self._fields is None:
            self._fields = list(row)
            with self.path.open("w", newline="") as f:
                csv.DictWriter(f, self._fields).writeheader()
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, self._fields, extrasaction="ignore").writerow(row)
        if self._writer is not None:
            for key, value in values.items():
                self._writer.add_scalar(key, value, step)

    def close(self) -> None:
        """Flush TensorBoard."""
        if self._writer is not None:
            self._writer.close()
