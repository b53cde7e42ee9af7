"""The plant ``xdot = A x + b nu(t)``, ``y_i = C_i x + v_i``, sampled exactly every ``h``.

Over one sample ``nu`` is held at ``nu(t_k)`` (zero-order hold), so
``x(t_k + h) = Ad x(t_k) + bd nu(t_k)`` with ``[Ad bd; 0 1] = expm([A b; 0 0] h)`` is exact.
Measurement noise ``v`` is Gaussian and addressable by sample index: sample ``k`` comes
from block ``k // NOISE_BLOCK`` of a generator seeded with ``(seed, block)``, so the
simulator and the plant process draw the same numbers whatever their chunking.

This module is the one implementation of stepping the plant: ``step`` is one sample,
``Plant`` produces the states and measurements sample by sample (the plant process, the
per-agent reference loop), and ``transitions`` / ``Lift`` carry the same recursion over
``N`` samples at once (the vectorised simulator). ``record_stride`` says at which samples
the true state is recorded, by the simulator and by the plant process alike.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from hobs.core.design import Design

NOISE_BLOCK = 1024
MAX_RECORDS = 10_000
RECORD_BUDGET = 5_000_000
"""Recording: at most about this many numbers of states, and at most ``MAX_RECORDS``
instants (``record_stride``)."""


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


def step(Ad: np.ndarray, bd: np.ndarray, x: np.ndarray, nu: float | None) -> np.ndarray:
    """One sample: ``x(t_k + h) = Ad x(t_k) + bd nu(t_k)`` (``nu`` None: no input)."""
    return Ad @ x if nu is None else Ad @ x + bd * nu


class Plant:
    """The true system from ``x0``: ``x(t_k + h) = Ad x(t_k) + bd nu(t_k)``,
    ``y_i(t_k) = C_i x(t_k) + v_i(t_k)``; ``k`` is the next sample, ``x`` its state."""

    def __init__(self, design: Design) -> None:
        self.design = design
        self.C = np.vstack([a.C for a in design.agents])
        self.splits = np.cumsum([a.s_i for a in design.agents])[:-1]
        self.x = design.x0.copy()
        self.k = 0

    def skip(self, until: int) -> None:
        """Advance the true state to sample ``until`` without producing measurements."""
        while self.k < until:
            self.advance(min(until - self.k, 10_000), measure=False)

    def advance(self, count: int, measure: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The next ``count`` samples: states ``(count, n)`` and stacked outputs
        ``(count, sum s_i)`` (no rows when not ``measure``)."""
        d = self.design
        xs = np.empty((count, d.n))
        nu = (
            d.disturbance(d.h * np.arange(self.k, self.k + count)) if d.disturbance.active else None
        )
        x = self.x
        Ad, bd = d.Ad, d.bd
        for r in range(count):
            xs[r] = x
            x = step(Ad, bd, x, None if nu is None else nu[r])
        self.x = x
        if not measure:
            self.k += count
            return xs, np.zeros((0, self.C.shape[0]))
        ys = xs @ self.C.T
        if d.noise is not None:
            ys = ys + d.noise.samples(self.k, count)
        self.k += count
        return xs, ys

    def per_agent(self, ys: np.ndarray) -> list[np.ndarray]:
        """Stacked outputs split into each agent's ``y_i`` columns, in the agents' order."""
        return np.split(ys, self.splits, axis=1)


def transitions(
    Ad: np.ndarray, bd: np.ndarray, N: int, forced: bool = True
) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
    """The plant's exact maps over ``l = 0, 1, ..., N`` samples, ``(Ad^l, X_l)`` with
    ``x(t_{k+l}) = Ad^l x(t_k) + X_l nu``, ``nu = (nu(t_k), ..., nu(t_{k+N-1}))``.

    Each is the previous one stepped by one sample (``step``): the free response with no
    input, the forced one ``X_l`` (``n x N``; None when not ``forced``) with the unit input
    of sample ``l``. The simulator builds its observers' lifted maps along this sequence.
    """
    n = Ad.shape[0]
    Adl = np.eye(n)
    X = np.zeros((n, N)) if forced else None
    yield Adl, X
    for l in range(N):
        Adl = step(Ad, bd, Adl, None)
        if X is not None:
            X = step(Ad, bd, X, None)
            X[:, l] += bd
        yield Adl, X


@dataclass(frozen=True)
class Lift:
    """The plant over ``N`` samples at once: ``x(t_{k+N}) = AdN x(t_k) + X nu`` (the last
    of ``transitions``; ``X`` None: no input)."""

    AdN: np.ndarray
    X: np.ndarray | None

    def advance(self, x: np.ndarray, nu: np.ndarray | None) -> np.ndarray:
        """``x(t_{k+N})`` from ``x(t_k)`` and the inputs ``nu(t_k .. t_{k+N-1})``."""
        x_new = self.AdN @ x
        if self.X is not None:
            x_new = x_new + self.X @ nu
        return x_new


def record_stride(design: Design, samples: int, record_every: float | None = None) -> int:
    """Samples between recorded instants of a run of ``samples`` samples: every
    ``record_every`` s if given, else as many as fit ``RECORD_BUDGET`` numbers (a row holds
    ``x``, every estimate and every local observer) and ``MAX_RECORDS`` rows."""
    if record_every is not None:
        return max(1, round(record_every / design.h))
    per_record = design.n + design.m * design.n + sum(a.n_i for a in design.agents)
    cap = max(100, min(MAX_RECORDS, RECORD_BUDGET // per_record))
    return max(1, math.ceil(samples / cap))
