"""The prior-map ablation: the paper's table rows trained and evaluated on a synthetic world."""

from priormap_apps.ablation.config import ROWS, STORES, AblationConfig, RowSpec, StoreSpec, preset

__all__ = ["ROWS", "STORES", "AblationConfig", "RowSpec", "StoreSpec", "preset"]
