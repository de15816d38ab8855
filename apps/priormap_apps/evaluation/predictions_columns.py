"""What both prediction tables share: the sample key and the checks of their scalar columns."""

from __future__ import annotations

from typing import Final

import numpy as np
import pandas as pd

from priormap.errors import InvalidArgument
from priormap.typing import NDArrayF64, NDArrayI64

KEY_COLUMNS: Final = ("log_id", "timestamp_ns")

SampleId = tuple[str, int]
"""(log_id, timestamp_ns) of one sample."""


def string_column(values: pd.Series, field_name: str) -> pd.Series:
    """The column as Python objects; refused unless every value is a non-empty string."""
    as_object = values.astype(object)
    bad = [v for v in as_object if not isinstance(v, str) or not v]
    if bad:
        raise InvalidArgument(field_name, f"must hold non-empty strings, found {bad[0]!r}")
    return as_object


def integer_column(values: pd.Series, field_name: str) -> NDArrayI64:
    """The column as int64; refused unless integer-typed, without nulls or negative values."""
    if not pd.api.types.is_integer_dtype(values.dtype) or pd.api.types.is_bool_dtype(values.dtype):
        raise InvalidArgument(field_name, f"must be an integer column, got dtype {values.dtype}")
    if values.isna().any():
        raise InvalidArgument(field_name, "contains nulls")
    out: NDArrayI64 = values.to_numpy(dtype=np.int64)
    if np.any(out < 0):
        raise InvalidArgument(field_name, "contains negative timestamps")
    return out


def float_column(values: pd.Series, field_name: str) -> NDArrayF64:
    """The column as float64; refused unless numeric and finite."""
    if not pd.api.types.is_numeric_dtype(values.dtype) or pd.api.types.is_bool_dtype(values.dtype):
        raise InvalidArgument(field_name, f"must be a numeric column, got dtype {values.dtype}")
    out: NDArrayF64 = values.to_numpy(dtype=np.float64, na_value=np.nan)
    if not np.all(np.isfinite(out)):
        raise InvalidArgument(
            field_name, f"contains NaN or infinite values (row {int(np.argmin(np.isfinite(out)))})"
        )
    return out
