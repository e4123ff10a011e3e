"""Float32 ring buffer on the training device (ALGORITHMS.md §0.2).

Stores ``terminated`` apart from ``truncated`` and the true next observation (not the reset
observation that follows a time-limit cut). Sampling is one indexing op for all G minibatches.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor


class Batch(NamedTuple):
    """Minibatch tensors; a leading (G,) axis when sampled for G updates at once."""

    obs: Tensor
    act: Tensor
    rew: Tensor  # (..., 1)
    next_obs: Tensor
    terminated: Tensor  # (..., 1) float 0/1
    truncated: Tensor  # (..., 1) float 0/1 (kept for diagnostics; never masks the bootstrap)


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions; ``total`` counts every transition ever added."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device) -> None:
        self.capacity, self.device = capacity, device
        f32: dict[str, Any] = {"dtype": torch.float32, "device": device}
        self.obs = torch.zeros(capacity, obs_dim, **f32)
        self.act = torch.zeros(capacity, act_dim, **f32)
        self.rew = torch.zeros(capacity, 1, **f32)
        self.next_obs = torch.zeros(capacity, obs_dim, **f32)
        self.terminated = torch.zeros(capacity, 1, **f32)
        self.truncated = torch.zeros(capacity, 1, **f32)
        self.total = 0
        # Rows overwritten since ``mark()`` (global transition number, old row), so that the
        # buffer can be saved as it was at the mark (a checkpoint describes an episode end).
        self._undo: list[tuple[int, Tensor]] = []
        self._mark: int | None = None  # None: never marked, nothing is kept

    def __len__(self) -> int:
        return min(self.total, self.capacity)

    @property
    def ptr(self) -> int:
        """Index the next transition will be written to."""
        return self.total % self.capacity

    def add(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        rew: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> int:
        """Store one transition; returns its index in the ring."""
        i = self.ptr
        row = np.concatenate(
            [
                np.asarray(obs, np.float32).ravel(),
                np.asarray(act, np.float32).ravel(),
                np.asarray(next_obs, np.float32).ravel(),
                np.array([rew, float(terminated), float(truncated)], np.float32),
            ]
        )
        t = torch.from_numpy(row).to(self.device, non_blocking=True)
        o, a = self.obs.shape[1], self.act.shape[1]
        if self._mark is not None and self.total >= self.capacity:  # keep the row about to go
            self._undo.append((self.total - self.capacity, self._row(i)))
        self.obs[i] = t[:o]
        self.act[i] = t[o : o + a]
        self.next_obs[i] = t[o + a : 2 * o + a]
        self.rew[i, 0], self.terminated[i, 0], self.truncated[i, 0] = t[-3], t[-2], t[-1]
        self.total += 1
        return i

    def sample_indices(self, shape: tuple[int, ...], generator: torch.Generator) -> Tensor:
        """Uniform indices with replacement over the stored transitions (no host sync)."""
        return torch.randint(0, len(self), shape, generator=generator, device=self.device)

    def gather(self, idx: Tensor) -> Batch:
        """Transitions at ``idx`` (any shape); each field gets idx.shape + (dim,)."""
        return Batch(
            self.obs[idx],
            self.act[idx],
            self.rew[idx],
            self.next_obs[idx],
            self.terminated[idx],
            self.truncated[idx],
        )

    def _row(self, i: int) -> Tensor:
        return torch.cat([getattr(self, k)[i] for k in _FIELDS])

    def mark(self) -> None:
        """Remember the current fill; :meth:`state_dict` can then describe the buffer as it is
        now even after later additions (the rows they overwrite are kept until the next mark)."""
        self._mark = self.total
        self._undo.clear()

    def state_dict(self, at_mark: bool = False) -> dict[str, object]:
        """The filled part only (CPU tensors); ``at_mark``: as it was at the last ``mark()``."""
        total = self._mark if at_mark and self._mark is not None else self.total
        n = min(total, self.capacity)
        out: dict[str, object] = {"total": total, "capacity": self.capacity}
        fields = {k: getattr(self, k)[:n].cpu().clone() for k in _FIELDS}
        if at_mark:  # put back the rows written over since the mark
            widths = [getattr(self, k).shape[1] for k in _FIELDS]
            for glob, old in self._undo:
                if glob < total:  # the transition was still stored at the mark
                    parts = old.cpu().split(widths)
                    for k, part in zip(_FIELDS, parts, strict=True):
                        fields[k][glob % self.capacity] = part
        out.update(fields)
        return out

    def load_state_dict(self, state: dict[str, object]) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(f"buffer capacity {state['capacity']} != {self.capacity}")
        self.total = int(state["total"])  # type: ignore[call-overload]
        for k in _FIELDS:
            src = state[k]
            assert isinstance(src, Tensor)
            getattr(self, k)[: src.shape[0]] = src.to(self.device)
        self.mark()


_FIELDS = ("obs", "act", "rew", "next_obs", "terminated", "truncated")
