"""The prior test read off several seeds: each condition can fail on its own."""

from __future__ import annotations

from pathlib import Path

from priormap_apps.ablation.gate import gate_markdown, prior_checks
from priormap_apps.ablation.seeds import Scores, SeedRun, SeedSummary

ROWS = ("no-prior", "geometry", "semantic")


def _summary(maps: list[tuple[float, ...]], rows: tuple[str, ...] = ROWS) -> SeedSummary:
    runs = tuple(
        SeedRun(
            Path(f"s{seed}"),
            seed,
            {},
            {r: r for r in rows},
            {r: Scores(m, 0.1, 0.1) for r, m in zip(rows, row_maps, strict=True)},
        )
        for seed, row_maps in enumerate(maps)
    )
    return SeedSummary(rows, {r: r for r in rows}, runs)


def _met(summary: SeedSummary) -> dict[str, bool]:
    return {c.name.split(":")[0]: c.met for c in prior_checks(summary)}


def test_three_seeds_with_both_gains_and_the_order_meet_the_test() -> None:
    summary = _summary([(0.40, 0.44, 0.52), (0.42, 0.46, 0.55), (0.38, 0.41, 0.49)])
    assert all(_met(summary).values())
    assert "**met**" in gate_markdown(prior_checks(summary))


def test_a_geometry_gain_below_its_floor_fails_that_condition_alone() -> None:
    summary = _summary([(0.40, 0.42, 0.52), (0.42, 0.44, 0.55), (0.38, 0.40, 0.49)])  # +0.02
    assert _met(summary) == {"seeds": True, "geometry": False, "semantic": True, "order": True}
    assert "**not met**" in gate_markdown(prior_checks(summary))


def test_semantic_below_geometry_breaks_the_order_even_with_both_gains() -> None:
    summary = _summary([(0.30, 0.45, 0.42), (0.30, 0.46, 0.41), (0.30, 0.44, 0.43)])
    met = _met(summary)
    assert met["geometry"] and met["semantic"] and not met["order"]
    order = next(c for c in prior_checks(summary) if c.name.startswith("order"))
    assert "holds in 0 of 3 seeds" in order.measured


def test_two_seeds_or_a_missing_row_do_not_pass() -> None:
    assert _met(_summary([(0.40, 0.44, 0.52), (0.42, 0.46, 0.55)]))["seeds"] is False
    missing = _met(_summary([(0.4, 0.55)] * 3, rows=("no-prior", "semantic")))
    assert missing == {"seeds": True, "geometry": False, "semantic": True, "order": False}
