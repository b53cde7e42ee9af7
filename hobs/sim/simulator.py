"""The exact reference simulator, vectorised over agents.

The plant, the ``m`` sampled local observers and the estimates between events form one
linear system driven by the disturbance and the noise. Between two *marks* (record
instants, window openings ``t_j - tau`` and events ``t_j``) it is advanced in one step by
its exact lifted map over those ``N`` samples, built once per distinct ``N`` along the
plant's own (``hobs.core.plant.transitions``, the recursion the plant process steps); at window
openings the parameter estimators iterate ``q`` times through ``hobs.core.estimator``
for all agents at once. Agents of different ``n_i`` share zero-padded arrays.

Memory grows with the duration only through what is recorded: states are kept every
``stride`` samples, the stride chosen so that at most about ``RECORD_BUDGET`` numbers
are stored (and at most ``MAX_RECORDS`` instants); every event is kept exactly.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hobs.core import estimator, plant
from hobs.core.design import MAX_MAGNITUDE, TOO_LARGE, Design, safe_norm
from hobs.core.estimator import iteration_time
from hobs.core.graph import flocking_matrix
from hobs.core.linalg import block_diag_padded
from hobs.core.plant import MAX_RECORDS as MAX_RECORDS  # the recording's bounds, re-exported
from hobs.core.plant import RECORD_BUDGET as RECORD_BUDGET
from hobs.core.plant import record_stride
from hobs.errors import HobsError


@dataclass
class Trajectory:
    """A run: states every ``stride`` samples and exactly at every event.

    ``t`` (N,), ``x`` (N, n), ``xhat`` (N, m, n) the agents' estimates, ``w`` (N, sum n_i)
    the local observers' states side by side (column ``c`` belongs to agent ``w_agent[c]``);
    ``event_t`` (E,), ``event_x`` (E, n) and ``event_xhat`` (E, m, n) at ``t_j = j T``, just
    after the update. At an event instant the recorded row is also the updated value.
    """

    t: np.ndarray
    x: np.ndarray
    xhat: np.ndarray
    w: np.ndarray
    w_agent: np.ndarray
    event_t: np.ndarray
    event_x: np.ndarray
    event_xhat: np.ndarray

    def save(self, path: str | Path) -> None:
        """Write every array to one ``.npz`` file (``numpy.load(path)`` reads it back)."""
        np.savez(path, **{k: getattr(self, k) for k in self.__dataclass_fields__})

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        with np.load(path) as data:
            return cls(**{k: data[k] for k in cls.__dataclass_fields__})


class Stacked:
    """All agents' matrices in zero-padded arrays with a leading agent axis."""

    def __init__(self, design: Design) -> None:
        agents = design.agents
        n = design.n
        self.p = p = max(a.n_i for a in agents)
        self.s = s = max(a.s_i for a in agents)
        self.Phi = block_diag_padded([a.Phi for a in agents], p, p)
        self.Gamma = block_diag_padded([a.Gamma for a in agents], p, s)
        self.C = block_diag_padded([a.C for a in agents], s, n)
        self.P = np.stack([a.P for a in agents])
        self.Q = block_diag_padded([a.Q for a in agents], n, p)
        self.w0 = block_diag_padded([a.w0[:, None] for a in agents], p, 1)[..., 0]
        self.xhat0 = np.stack([a.xhat0 for a in agents])
        self.w_mask = np.zeros((len(agents), p), dtype=bool)
        out_agent, out_row = [], []
        for k, a in enumerate(agents):
            self.w_mask[k, : a.n_i] = True
            out_agent += [k] * a.s_i
            out_row += list(range(a.s_i))
        self.out_agent = np.array(out_agent)
        self.out_row = np.array(out_row)
        self.w_agent = np.concatenate([[a.id] * a.n_i for a in agents]).astype(int)


class _Lift:
    """The exact map of plant, observers and estimates over ``N`` samples: the observers'
    part built along the plant's own maps (``hobs.core.plant.transitions``)."""

    def __init__(self, design: Design, st: Stacked, N: int) -> None:
        n = design.n
        m = design.m
        GC = st.Gamma @ st.C
        with_nu = design.disturbance.active
        with_v = design.noise is not None
        S = np.zeros((m, st.p, n))
        Vnu = np.zeros((m, st.p, N))
        Phil = np.broadcast_to(np.eye(st.p), (m, st.p, st.p)).copy()
        Vv = np.zeros((m, st.p, N, st.s)) if with_v else None
        maps = plant.transitions(design.Ad, design.bd, N, with_nu)
        for l in range(N):
            Adl, Xnu = next(maps)  # x(t_{k+l}) = Adl x(t_k) + Xnu nu
            S = st.Phi @ S - GC @ Adl
            if with_nu:
                Vnu = st.Phi @ Vnu - GC @ Xnu
            if with_v:
                Vv[:, :, N - 1 - l, :] = -(Phil @ st.Gamma)
            Phil = st.Phi @ Phil
        self.plant = plant.Lift(*next(maps))
        self.AdN = self.plant.AdN
        self.forced = with_nu
        """Whether the disturbance drives the plant (the inputs ``nu`` are needed)."""
        self.PhiN = Phil
        self.Wx = S
        self.Wnu = Vnu if with_nu else None
        self.Wv = Vv

    def advance(
        self, x: np.ndarray, W: np.ndarray, nu: np.ndarray | None, v: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        W_new = (self.PhiN @ W[..., None])[..., 0] + self.Wx @ x
        x_new = self.plant.advance(x, nu)
        if self.Wnu is not None:
            W_new = W_new + self.Wnu @ nu
        if self.Wv is not None:
            W_new = W_new + np.einsum("mpls,lms->mp", self.Wv, v)
        return x_new, W_new


def simulate(
    design: Design, duration: float | None = None, record_every: float | None = None
) -> Trajectory:
    """Run the hybrid observer of ``design`` exactly for ``duration`` seconds (default: the config's)."""
    duration = design.duration if duration is None else duration
    h = design.h
    total = round(duration / h)
    E, Wn = design.event_samples, design.window_samples
    n_events = total // E
    st = Stacked(design)
    stride = record_stride(design, total, record_every)

    last_event = n_events * E
    n_records = total // stride + 1 + (total % stride != 0)
    n, m = design.n, design.m
    out_t = np.empty(n_records)
    out_x = np.empty((n_records, n))
    out_xhat = np.empty((n_records, m, n))
    out_w = np.empty((n_records, int(st.w_mask.sum())))
    ev_t = np.empty(n_events)
    ev_x = np.empty((n_events, n))
    ev_xhat = np.empty((n_events, m, n))

    x = design.x0.copy()
    W = st.w0.copy()
    Xhat = st.xhat0.copy()
    lifts: dict[int, _Lift] = {}
    flocking: dict[int, np.ndarray] = {}
    Zq = None
    rec = 0
    k = 0
    for mark in _marks(total, stride, E, Wn, last_event):
        if mark > k:
            N = mark - k
            lift = lifts.get(N)
            if lift is None:
                lift = lifts[N] = _Lift(design, st, N)
            nu = design.disturbance(h * np.arange(k, mark)) if lift.forced else None
            v = _noise(design, st, k, N) if lift.Wv is not None else None
            x, W = lift.advance(x, W, nu, v)
            Xhat = estimator.predict(lift.AdN, Xhat)
            k = mark
        if k % E == 0 and 0 < k <= last_event:
            j = k // E
            Xhat = estimator.event_update(design.expA_tau, Zq)
            ev_t[j - 1], ev_x[j - 1], ev_xhat[j - 1] = k * h, x, Xhat
            check_magnitudes(design, k * h, x, W, Xhat)
        if (k + Wn) % E == 0 and k + Wn <= last_event:
            Zq = run_window(design, st, (k + Wn) // E, Xhat, W, flocking)
        if k % stride == 0 or k == total:
            out_t[rec], out_x[rec], out_xhat[rec] = k * h, x, Xhat
            out_w[rec] = W[st.w_mask]
            rec += 1
    check_magnitudes(design, total * h, x, W, Xhat)
    return Trajectory(out_t, out_x, out_xhat, out_w, st.w_agent, ev_t, ev_x, ev_xhat)


def check_magnitudes(
    design: Design, t: float, x: np.ndarray, W: np.ndarray, Xhat: np.ndarray
) -> None:
    """Stop a run whose state, estimates or local observers outgrow ``MAX_MAGNITUDE``: its
    errors would be printed as nulls. ``build`` refuses what it can foresee (the state, the
    initial values); this catches the rest, such as a diverging estimator."""
    found = []
    if safe_norm(x) > MAX_MAGNITUDE:
        found.append("|x(t)|")
    for k, a in enumerate(design.agents):
        if safe_norm(Xhat[k]) > MAX_MAGNITUDE:
            found.append(f"|x_{a.id}(t)|")
        if safe_norm(W[k, : a.n_i]) > MAX_MAGNITUDE:
            found.append(f"|w_{a.id}(t)|")
    if found:
        raise HobsError(
            f"simulation: {found[0]} exceeds {MAX_MAGNITUDE:.0e} by t = {t:g} s"
            + (f" (and {len(found) - 1} more)" if len(found) > 1 else "")
            + f": {TOO_LARGE}"
        )


def _marks(total: int, stride: int, E: int, Wn: int, last_event: int) -> Iterator[int]:
    """Sample indices where something happens, in order, each once: records, windows, events."""
    previous = -1
    for k in heapq.merge(
        range(0, total + 1, stride),
        (total,),
        range(E, last_event + 1, E),
        range(E - Wn, last_event, E),
    ):
        if k != previous:
            yield k
            previous = k


def run_window(
    design: Design, st: Stacked, j: int, Z0: np.ndarray, W: np.ndarray, cache: dict[int, np.ndarray]
) -> np.ndarray:
    """The ``q`` parameter-estimator iterations of event ``j`` for all agents: ``z(q)``."""
    offset = estimator.estimator_offset(st.Q, W)
    Z = Z0
    for k in range(1, design.q + 1):
        version = design.graph.version_at(iteration_time(j, k, design.T, design.tau, design.q))
        F = cache.get(version)
        if F is None:
            F = cache[version] = flocking_matrix(design.graph.graph(version))
            if len(cache) > 512:
                cache.pop(next(iter(cache)))
        Z = estimator.estimator_step(F, Z, st.P, offset)
    return Z


def _noise(design: Design, st: Stacked, k0: int, N: int) -> np.ndarray:
    flat = design.noise.samples(k0, N)
    v = np.zeros((N, design.m, st.s))
    v[:, st.out_agent, st.out_row] = flat
    return v
