"""Per-vehicle records with a leading vehicle axis (docs/architecture.md, principle 2).

Each model's state and parameters are a numpy structured dtype; an array of shape (M,) holds M
vehicles and a compiled kernel works on one row (a record) at a time. One layout serves the lockstep
simulator (M = 10 000) and a vehicle process (M = 1): there is no second scalar copy of any model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Field:
    name: str
    default: Any = 0.0
    dtype: str = "f8"
    shape: tuple[int, ...] = ()
    doc: str = ""


class RecordSpec:
    """A named structured dtype with documented defaults."""

    def __init__(self, name: str, fields: list[Field]):
        self.name = name
        self.fields = {f.name: f for f in fields}
        self.dtype = np.dtype(
            [(f.name, f.dtype, f.shape) if f.shape else (f.name, f.dtype) for f in fields],
            align=True,
        )

    def new(self, m: int = 1, **overrides: Any) -> np.ndarray:
        """M records at their defaults; ``overrides`` set a field for all or for each vehicle."""
        unknown = set(overrides) - set(self.fields)
        if unknown:
            raise KeyError(f"{self.name}: unknown field(s) {sorted(unknown)}")
        arr = np.zeros(m, dtype=self.dtype)
        for f in self.fields.values():
            arr[f.name] = overrides.get(f.name, f.default)
        return arr

    def __repr__(self) -> str:
        return f"RecordSpec({self.name}, {list(self.fields)})"
