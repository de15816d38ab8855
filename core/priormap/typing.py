"""Array type aliases used across priormap.

Notation (shapes in docstrings and comments):
    N: number of points.
    D: descriptor width (64 after PCA).
    L: number of layers.
"""

from typing import Any

import numpy as np
import numpy.typing as npt

NDArrayF64 = npt.NDArray[np.float64]
NDArrayF32 = npt.NDArray[np.float32]
NDArrayF16 = npt.NDArray[np.float16]
NDArrayU8 = npt.NDArray[np.uint8]
NDArrayI64 = npt.NDArray[np.int64]
NDArrayI32 = npt.NDArray[np.int32]
NDArrayBool = npt.NDArray[np.bool_]
NDArrayAny = npt.NDArray[Any]
