"""The demo's report page, from the summary the demo writes (`report/summary.json`)."""

from __future__ import annotations

import html
from typing import Any


def report_page(summary: dict[str, Any]) -> str:
    """The demo's self-contained HTML page: the metrics table, the prior map, the timings and every plot."""
    rows = [line for line in summary["table_markdown"].splitlines() if line.startswith("|")]
    table = "".join(
        "<tr>"
        + "".join(
            f"<{'th' if i == 0 else 'td'}>{html.escape(cell.strip())}</{'th' if i == 0 else 'td'}>"
            for cell in row.strip("|").split("|")
        )
        + "</tr>"
        for i, row in enumerate(r for r in rows if not set(r) <= set("|-: "))
    )
    images = "".join(
        f'<figure><img src="{html.escape(f)}"><figcaption>{html.escape(f)}</figcaption></figure>'
        for f in summary["files"]
        if f.endswith(".png")
    )
    timings = "".join(f"<li>{html.escape(k)}: {v:.1f} s</li>" for k, v in summary["timings_s"].items())
    jobs = "".join(
        f"<li>{html.escape(j['log'][:8])}: {j['voxels']} voxels in {j['layers']} tiles, plane-sweep "
        f"median |rel err| vs LiDAR {j['lidar_median_abs_rel']:.3f}</li>"
        for j in summary["prior_jobs"]
    )
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>priormap demo</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:4px 8px}}img{{max-width:520px}}
figure{{display:inline-block;margin:6px}}</style>
</head><body><h1>priormap demo</h1>
<p>The <code>small</code> model with a plane-sweep geometry prior, trained on the training drives of a
synthetic world (models/README.md), on a drive of that world it never saw: once with its prior, once
with the prior removed. docs/results.md has the ablation over seeds.</p>
<h2>Held-out drive: the prior removed vs the vision-built prior</h2><table>{table}</table>
<h2>Prior map</h2><ul>{jobs}</ul><h2>Timings</h2><ul>{timings}</ul>
<p>The held-out drive as a Rerun recording (cameras, the prior it read, truth and predictions on one
timeline): <code>rerun drive.rrd</code> in this folder.</p><h2>Plots</h2>{images}</body></html>"""
    return page
