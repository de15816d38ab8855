"""The one place where spconv is adapted to the CPU.

**Streams.** spconv 2.3.8's CPU wheel asks `torch.cuda.current_stream()` for a stream handle in the
backward pass of every sparse convolution (through `spconv.pytorch.ops.get_current_stream`), which
raises "Torch not compiled with CUDA enabled" on CPU-only torch (traveller59/spconv#366 has the same
root cause). The CPU kernels ignore the stream, so where CUDA is absent the handle is 0. With CUDA
present nothing is changed.

**Threads.** Its CPU kernels race when torch's intra-op pool has more than one thread: the same
submanifold convolution of a few thousand voxels gives results that differ from call to call (errors of
0.3 % to several per cent against a dense convolution, gradients alike), while one thread gives the dense
result every time. So on CPU the sparse encoder runs with one thread (`single_threaded`, around the
forward pass, which also builds the index pairs), and the backward pass of every spconv autograd function
is wrapped to do the same for CPU tensors. CUDA tensors are untouched.

Import `spconv.pytorch` through `import_spconv()` so the adaptation is always in place.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any

import torch

_PATCHED = False
_SERIALISED = False


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """One thread in torch's intra-op pool inside the block, restored after."""
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _serial_on_cpu(backward: Callable[..., Any]) -> Callable[..., Any]:
    """`backward(ctx, *grads)` run single-threaded unless a gradient is a CUDA tensor."""

    @functools.wraps(backward)
    def wrapped(ctx: Any, *grads: Any) -> Any:
        if any(isinstance(g, torch.Tensor) and g.is_cuda for g in grads):
            return backward(ctx, *grads)
        with single_threaded():
            return backward(ctx, *grads)

    return wrapped


def _serialise_cpu_backward() -> None:
    """Wrap the backward of every autograd function of `spconv.pytorch.functional` (once)."""
    global _SERIALISED  # noqa: PLW0603  # one process-wide, idempotent adaptation
    if _SERIALISED:
        return
    import spconv.pytorch.functional as spconv_functional

    for value in vars(spconv_functional).values():
        is_function = isinstance(value, type) and issubclass(value, torch.autograd.Function)
        if is_function and "backward" in vars(value):
            value.backward = staticmethod(_serial_on_cpu(value.backward))
    _SERIALISED = True


def _null_stream() -> int:
    """The stream handle on CPU-only torch (the CPU kernels do not use it)."""
    return 0


def import_spconv() -> ModuleType:
    """`spconv.pytorch`, with the stream and thread adaptations of this module in place."""
    global _PATCHED  # noqa: PLW0603  # one process-wide, idempotent adaptation
    import spconv.pytorch as spconv_torch
    import spconv.pytorch.ops as spconv_ops

    if not _PATCHED and not torch.cuda.is_available():
        spconv_ops.get_current_stream = _null_stream
        _PATCHED = True
    _serialise_cpu_backward()
    module: ModuleType = spconv_torch  # spconv is untyped (Any)
    return module
