"""Precision-recall curves, the one result type both evaluators share.

Notation:
    N: number of ranked predictions.
"""

from __future__ import annotations

from dataclasses import dataclass

from priormap.typing import NDArrayF64


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall after each ranked prediction (before the precision envelope).

    Attributes:
        recall: (N,) recall after the first i + 1 predictions.
        precision: (N,) precision after the first i + 1 predictions.
        threshold_m: the matching threshold (centre distance for boxes, Chamfer distance for polylines).
    """

    recall: NDArrayF64
    precision: NDArrayF64
    threshold_m: float
