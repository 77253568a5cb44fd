"""The flat parameter layout of one agent's network: pure metadata (no torch), so that services which only
move agent blobs (the PT's placement, backups, checkpoints) need not import torch."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Layout:
    """Where each tensor of one agent's network lives in its flat parameter row."""

    state_dim: int
    n_actions: int
    hidden: int
    head_hidden: int

    @property
    def shapes(self) -> dict[str, tuple[int, ...]]:
        s, a, h, hh = self.state_dim, self.n_actions, self.hidden, self.head_hidden
        return {
            "trunk1.w": (s, h), "trunk1.b": (h,), "norm.w": (h,), "norm.b": (h,),
            "trunk2.w": (h, h), "trunk2.b": (h,),
            "value1.w": (h, hh), "value1.b": (hh,), "value2.w": (hh, 1), "value2.b": (1,),
            "adv1.w": (h, hh), "adv1.b": (hh,), "adv2.w": (hh, a), "adv2.b": (a,),
        }  # fmt: skip

    @property
    def offsets(self) -> dict[str, tuple[int, int]]:
        out, pos = {}, 0
        for name, shape in self.shapes.items():
            n = math.prod(shape)
            out[name] = (pos, pos + n)
            pos += n
        return out

    @classmethod
    def of(cls, sc) -> Layout:
        """The network layout of a scenario's agents (what every blob encoder/decoder needs)."""
        return cls(sc.state_dim, sc.n_actions, sc.agent.hidden, sc.agent.head_hidden)

    @property
    def size(self) -> int:
        return sum(math.prod(s) for s in self.shapes.values())

    @property
    def signature(self) -> str:
        return f"d3qn-silu-ln:{self.state_dim}-{self.hidden}-{self.head_hidden}-{self.n_actions}"

    def split(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """Named tensors (views) of one flat parameter row, in [in, out] orientation."""
        return {k: flat[a:b].reshape(self.shapes[k]) for k, (a, b) in self.offsets.items()}
