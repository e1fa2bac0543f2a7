"""A pydantic v2 field type for numpy arrays with a declared dtype and shape.

``NdArray(dtypes=("uint8",), shape=(None, None, 3))`` accepts a numpy array (or a nested list, converted
with the first dtype) whose dtype is one of ``dtypes`` and whose shape matches, ``None`` standing for any
length. The JSON Schema of such a field says so (``x-ndarray``), so that the committed schemas in
``api_schemas/`` document the array layout; on the bus arrays travel as raw buffers (``shared.codec``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic_core import PydanticCustomError, core_schema


@dataclass(frozen=True)
class NdArray:
    dtypes: tuple[str, ...]
    shape: tuple[int | None, ...]
    finite: bool = False  # reject NaN / inf (float arrays only)
    nonnegative: bool = False

    def validate(self, value: Any) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            try:
                value = np.asarray(value, dtype=self.dtypes[0])
            except (TypeError, ValueError) as exc:
                raise PydanticCustomError("ndarray_type", "expected an array: {err}", {"err": str(exc)})
        if value.dtype.name not in self.dtypes:
            raise PydanticCustomError(
                "ndarray_dtype",
                "array dtype {got} not allowed (expected one of {want})",
                {"got": value.dtype.name, "want": ", ".join(self.dtypes)},
            )
        if value.ndim != len(self.shape) or any(
            want is not None and got != want for got, want in zip(value.shape, self.shape)
        ):
            raise PydanticCustomError(
                "ndarray_shape",
                "array shape {got} does not match {want}",
                {"got": tuple(value.shape), "want": tuple("*" if s is None else s for s in self.shape)},
            )
        if value.dtype.kind == "f" and (self.finite or self.nonnegative) and value.size:
            # Two reductions instead of boolean temporaries: min/max propagate NaN (hot path: depth images).
            lo, hi = value.min(), value.max()
            if self.finite and not (np.isfinite(lo) and np.isfinite(hi)):
                raise PydanticCustomError("ndarray_finite", "array holds NaN or infinite values", {})
            if self.nonnegative and lo < 0:
                raise PydanticCustomError("ndarray_negative", "array holds negative values", {})
        return value

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self.validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                _serialize, info_arg=True, when_used="always"
            ),
        )

    def __get_pydantic_json_schema__(self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler) -> dict:
        return {
            "type": "array",
            "description": "numpy array; on the bus a raw little-endian C-order buffer (shared.codec)",
            "x-ndarray": {
                "dtypes": list(self.dtypes),
                "shape": [s if s is not None else "*" for s in self.shape],
                "finite": self.finite,
                "nonnegative": self.nonnegative,
            },
        }


def _serialize(value: np.ndarray, info: Any) -> Any:
    # JSON dumps (REST, logs) get lists; python-mode dumps (our codec) keep the array itself.
    return value.tolist() if info.mode == "json" else value
