"""Does the prior help on new drives? The ablation's acceptance test, read off the runs of several seeds.

The test: at least `MIN_SEEDS` seeds; each prior row's paired map-mAP gain over the camera-only row of
the same seed, averaged over the seeds, reaches its `GAINS` entry (and, when the differences were
bootstrapped, the interval over samples and trainings lies above zero); and the mean map mAP rises
along `ORDER`, as the paper reports (camera-only < geometry < semantic).
"""

from __future__ import annotations

import itertools
import statistics
from dataclasses import dataclass

from priormap_apps.ablation.seeds import BASELINE, SeedBootstraps, SeedSummary

GAINS = {"geometry": 0.03, "semantic": 0.10}
"""Least mean paired map-mAP gain over the camera-only row, per prior row."""
MIN_SEEDS = 3
ORDER = (BASELINE, "geometry", "semantic")
"""Rows whose mean map mAP must rise in this order."""


@dataclass(frozen=True)
class Check:
    """One condition of the test, what was measured, and whether it holds."""

    name: str
    measured: str
    met: bool


def prior_checks(summary: SeedSummary, boot: SeedBootstraps | None = None) -> list[Check]:
    """Every condition of the test, in order (a missing row fails its conditions)."""
    seeds = len(summary.runs)
    checks = [Check("seeds", f"{seeds} (need {MIN_SEEDS})", seeds >= MIN_SEEDS)]
    for row, gain in GAINS.items():
        name = f"{row}: Δ map mAP ≥ +{gain:.2f}"
        if row not in summary.rows or BASELINE not in summary.rows:
            checks.append(Check(name, "row not run", False))
            continue
        mean = statistics.fmean(summary.paired(row, "map_map"))
        measured, met = f"{mean:+.3f} (mean over the seeds)", mean >= gain
        pooled = boot.paired_mean.get(row) if boot is not None else None
        if pooled is not None:
            low, high = pooled.total.low, pooled.total.high
            measured += f"; interval [{low:+.3f}, {high:+.3f}] over samples and trainings"
            met = met and low > 0
        checks.append(Check(name, measured, met))
    checks.append(_order_check(summary))
    return checks


def _order_check(summary: SeedSummary) -> Check:
    name = "order: " + " < ".join(ORDER)
    if any(row not in summary.rows for row in ORDER):
        return Check(name, "rows not run: " + ", ".join(r for r in ORDER if r not in summary.rows), False)
    means = [statistics.fmean(summary.values(row, "map_map")) for row in ORDER]
    per_seed = [[run.scores[row].map_map for row in ORDER] for run in summary.runs]
    holding = sum(all(a < b for a, b in itertools.pairwise(v)) for v in per_seed)
    measured = " < ".join(f"{m:.3f}" for m in means)
    measured += f" (mean map mAP); holds in {holding} of {len(per_seed)} seeds"
    return Check(name, measured, all(a < b for a, b in itertools.pairwise(means)))


def gate_markdown(checks: list[Check]) -> str:
    """The checks as a table, with the verdict first."""
    verdict = "met" if all(c.met for c in checks) else "not met"
    out = [
        f"## Does the prior help on new drives? **{verdict}**",
        "",
        "| condition | measured | |",
        "|:---|:---|:---|",
        *(f"| {c.name} | {c.measured} | {'met' if c.met else 'not met'} |" for c in checks),
    ]
    return "\n".join(out) + "\n"
