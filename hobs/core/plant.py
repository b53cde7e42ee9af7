"""The plant ``xdot = A x + b nu(t)``, ``y_i = C_i x + v_i``, sampled exactly every ``h``.

Over one sample ``nu`` is held at ``nu(t_k)`` (zero-order hold), so
``x(t_k + h) = Ad x(t_k) + bd nu(t_k)`` with ``[Ad bd; 0 1] = expm([A b; 0 0] h)`` is exact.
Measurement noise ``v`` is Gaussian and addressable by sample index: sample ``k`` comes
from block ``k // NOISE_BLOCK`` of a generator seeded with ``(seed, block)``, so the
simulator and the plant process draw the same numbers whatever their chunking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NOISE_BLOCK = 1024


@dataclass(frozen=True)
class Disturbance:
    """``nu(t)``: ``amplitude * cos(frequency t)``, ``... sin(...)``, a step at ``start``, or 0."""

    kind: str = "none"
    amplitude: float = 0.0
    frequency: float = 0.0
    start: float = 0.0

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.kind == "cos":
            return self.amplitude * np.cos(self.frequency * t)
        if self.kind == "sin":
            return self.amplitude * np.sin(self.frequency * t)
        if self.kind == "step":
            return np.where(t >= self.start, self.amplitude, 0.0)
        return np.zeros_like(t)

    @property
    def active(self) -> bool:
        return self.kind != "none" and self.amplitude != 0.0


def discretize(A: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Ad, bd)``: the exact one-sample transition and the held-input column."""
    from scipy.linalg import expm

    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = b
    E = expm(M * h)
    return E[:n, :n], E[:n, n]


class Noise:
    """``v_i ~ N(0, std^2)`` on every output of every agent, independent across samples.

    Columns follow the agents' outputs in order (agent 1's ``s_1`` outputs first).
    """

    def __init__(self, std: float, seed: int, outputs: int) -> None:
        self.std = float(std)
        self.seed = int(seed)
        self.outputs = int(outputs)
        self._last: tuple[int, np.ndarray] | None = None

    def samples(self, k0: int, count: int) -> np.ndarray:
        """The noise of samples ``k0 .. k0+count-1``: shape ``(count, outputs)``."""
        out = np.empty((count, self.outputs))
        k = k0
        while k < k0 + count:
            block, offset = divmod(k, NOISE_BLOCK)
            take = min(NOISE_BLOCK - offset, k0 + count - k)
            out[k - k0 : k - k0 + take] = self._block(block)[offset : offset + take]
            k += take
        return out

    def _block(self, block: int) -> np.ndarray:
        if self._last is None or self._last[0] != block:
            rng = np.random.default_rng([self.seed, block])
            self._last = (block, self.std * rng.standard_normal((NOISE_BLOCK, self.outputs)))
        return self._last[1]
