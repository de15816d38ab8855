"""Evaluation: the predictions contract, AV2 detection and vectorised-map metrics, coverage subsets, reports.

Modules: `predictions` (the `P/` directory format) with its tables `predictions_detections` and
`predictions_map` and what they share, `predictions_columns`; `detection` (official av2 evaluator, traps
handled), `mapping` (StreamMapNet/MapTracker Chamfer mAP), `coverage` (overlap-k subsets), `groundtruth`
(ground truth from the data layer), `report` (JSON, markdown, PNGs), `runner` (whole evaluations).
"""
