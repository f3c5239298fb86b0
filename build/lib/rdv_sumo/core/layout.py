"""Named blocks of a flat vector: the one way the OCP's parameters, decision variables,
constraint rows and outputs are addressed.  A reordered block is then a change in one place,
never a silent misreading somewhere else."""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class Layout:
    """Blocks (name, size) laid end to end."""

    blocks: tuple[tuple[str, int], ...]
    _slices: dict[str, slice] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        slices, start = {}, 0
        for name, size in self.blocks:
            if name in slices:
                raise ValueError(f"block {name!r} appears twice")
            slices[name] = slice(start, start + int(size))
            start += int(size)
        object.__setattr__(self, "_slices", slices)

    @property
    def size(self) -> int:
        return sum(int(n) for _, n in self.blocks)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.blocks)

    def __getitem__(self, name: str) -> slice:
        return self._slices[name]

    def index(self, name: str, i: int = 0) -> int:
        """The position of element i of block `name`."""
        s = self._slices[name]
        if not 0 <= i < s.stop - s.start:
            raise IndexError(f"block {name!r} has {s.stop - s.start} elements, not {i + 1}")
        return s.start + i

    def pack(self, **values: object) -> np.ndarray:
        """The flat vector from one value per block (every block, each of its size)."""
        missing = set(self.names) - set(values)
        extra = set(values) - set(self.names)
        if missing or extra:
            raise ValueError(
                f"pack needs exactly {self.names}; missing {sorted(missing)}, "
                f"unknown {sorted(extra)}"
            )
        parts = []
        for name, size in self.blocks:
            part = np.asarray(values[name], dtype=float).ravel()
            if part.size != size:
                raise ValueError(f"block {name!r} takes {size} numbers, got {part.size}")
            parts.append(part)
        return np.concatenate(parts)

    def unpack(self, vector: np.ndarray) -> dict[str, np.ndarray]:
        """Block name → its view of `vector`."""
        return {name: vector[s] for name, s in self._slices.items()}

    def symbols(self, prefix: str = "") -> tuple[ca.SX, dict[str, ca.SX]]:
        """One CasADi symbol per block, and the whole vector they stack into."""
        syms = {name: ca.SX.sym(prefix + name, size) for name, size in self.blocks}
        return ca.vertcat(*syms.values()), syms
