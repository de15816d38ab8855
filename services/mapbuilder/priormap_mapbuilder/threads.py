"""The map builder's compute threads, set in one place per process (the worker's start, `priormap ingest`).

A builder is a batch process: by default it takes every CPU it has (its affinity mask, bounded by its
container's CPU quota: `priormap.cpus`), for torch's intra-op pool (the plane sweep, features) and the
voxel grid's pool alike; the two run one after the other, never at once. `PRIORMAP_MAPBUILDER_THREADS`
(or `priormap ingest --threads`) sets fewer, e.g. beside a perception service on the same machine.
"""

from __future__ import annotations

import torch

from priormap.cpus import available_cpus
from priormap_mapbuilder import voxel_grid


def configure_threads(requested: int) -> int:
    """Sets torch's and the voxel grid's threads to `requested` (0: every CPU); returns the count."""
    threads = voxel_grid.check_threads(requested) or available_cpus()
    voxel_grid.set_default_threads(threads)
    torch.set_num_threads(threads)
    return threads
