"""The one place where spconv is adapted to CPU-only torch.

spconv 2.3.8's CPU wheel asks `torch.cuda.current_stream()` for a stream handle in the backward pass of every
sparse convolution (through `spconv.pytorch.ops.get_current_stream`), which raises "Torch not compiled with
CUDA enabled" on CPU-only torch (traveller59/spconv#366 has the same root cause). The CPU kernels ignore the
stream, so where CUDA is absent the handle is 0. With CUDA present nothing is changed.

Import `spconv.pytorch` through `import_spconv()` so the adaptation is always in place.
"""

from __future__ import annotations

from types import ModuleType

import torch

_PATCHED = False


def _null_stream() -> int:
    """The stream handle on CPU-only torch (the CPU kernels do not use it)."""
    return 0


def import_spconv() -> ModuleType:
    """`spconv.pytorch`, with `ops.get_current_stream` returning 0 when torch has no CUDA."""
    global _PATCHED  # noqa: PLW0603  # one process-wide, idempotent adaptation
    import spconv.pytorch as spconv_torch
    import spconv.pytorch.ops as spconv_ops

    if not _PATCHED and not torch.cuda.is_available():
        spconv_ops.get_current_stream = _null_stream
        _PATCHED = True
    module: ModuleType = spconv_torch  # spconv is untyped (Any)
    return module
