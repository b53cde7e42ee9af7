"""From a config to the matrices every agent runs: the observer design of section III.

Per agent ``i`` (the paper's notation):

- ``L_i`` (``n_i x n``): rows spanning the complement of the unobservable space ``[C_i|A]``,
  so ``ker L_i = [C_i|A]``; computed orthonormal unless the config gives one.
- ``Abar_i``, ``Cbar_i``: the unique solutions of ``L_i A = Abar_i L_i`` and ``C_i = Cbar_i L_i``;
  ``(Cbar_i, Abar_i)`` is observable.
- ``K_i``: the local observer gain, ``wdot_i = (Abar_i + K_i Cbar_i) w_i - K_i y_i``.
- ``Phi_i``, ``Gamma_i``: the same observer on samples every ``h``,
  ``w_i(t + h) = Phi_i w_i(t) - Gamma_i y_i(t)``, exact at the samples (see ``sample_observer``).
- ``Q_i = L_i'(L_i L_i')^-1`` (or ``L_i' G_i``) and ``P_i = I - Q_i L_i``, used by the parameter
  estimator ``z_i(k) = P_i zbar_i(k-1) + Q_i w_i(t_j - tau)``.

Everything the user typed is checked here; failures are ``ConfigError`` naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hobs.core import graph as graphs
from hobs.core import linalg
from hobs.core.plant import Disturbance, Noise, discretize
from hobs.errors import ConfigError

if TYPE_CHECKING:
    from hobs.config import Config, GraphConfig

KERNEL_TOLERANCE = 1e-9
MAX_SAMPLES = 1e9
MAX_STATES = 300
"""Largest ``n``: the design's work grows as ``m n^3`` (Riccati gains, Sylvester samplings,
the certificate); with four agents each seeing all of a dense ``A`` it took 8 s at
``n = 200``, 25 s at 300 and 85 s at 500 on two cores."""
MAX_ITERATIONS = 10_000
"""Most parameter-estimator iterations per event: each is a round of ``z`` messages between
neighbours, about 0.2 ms in a lockstep swarm, so ``q = 10000`` already takes 2 s per event."""
MAX_MAGNITUDE = 1e150
"""Largest norm of a state, estimate or local observer state: its square must fit float64
(the errors and rates are norms)."""
TOO_LARGE = "hobs supports no larger numbers, whose squares overflow float64"
PLACE_MAX_STATES = 12
"""Largest ``n_i`` whose default gain is found by pole placement (else by a Riccati design)."""


@dataclass(frozen=True, eq=False)
class AgentDesign:
    """Agent ``id``'s local observer and parameter-estimator matrices (see the module doc)."""

    id: int
    C: np.ndarray
    L: np.ndarray
    Abar: np.ndarray
    Cbar: np.ndarray
    K: np.ndarray
    K_source: str
    poles: np.ndarray
    Phi: np.ndarray
    Gamma: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    w0: np.ndarray
    xhat0: np.ndarray

    @property
    def n_i(self) -> int:
        return self.L.shape[0]

    @property
    def s_i(self) -> int:
        return self.C.shape[0]

    @property
    def rate(self) -> float:
        """The local observer's decay rate: ``-max Re eig(Abar_i + K_i Cbar_i)``."""
        return float(-np.max(self.poles.real))


@dataclass(frozen=True, eq=False)
class Design:
    """A checked config turned into numbers: the plant, the agents, timing and the graph.

    ``T`` is the event period (``t_j = j T``), ``tau`` the iteration window
    ``[t_j - tau, t_j)``, ``q`` the iterations per event and ``h`` the sampling period.
    """

    name: str
    A: np.ndarray
    x0: np.ndarray
    b: np.ndarray
    disturbance: Disturbance
    noise: Noise | None
    agents: tuple[AgentDesign, ...]
    T: float
    tau: float
    q: int
    h: float
    omega: float
    graph: graphs.GraphSchedule
    duration: float
    Ad: np.ndarray
    bd: np.ndarray
    expA_tau: np.ndarray
    expA_rest: np.ndarray
    """``e^{A tau}`` and ``e^{A (T - tau)}``."""
    rejoin_listen: tuple[float, ...] = ()
    """Per agent, simulated seconds it listens after joining a running swarm before it
    sends (``observer.rejoin_listen``; empty: none)."""

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return len(self.agents)

    @property
    def event_samples(self) -> int:
        """Samples per event period, ``T / h``."""
        return round(self.T / self.h)

    @property
    def window_samples(self) -> int:
        """Samples per iteration window, ``tau / h``."""
        return round(self.tau / self.h)

    @property
    def events(self) -> int:
        """How many events ``t_j <= duration`` the run has."""
        return round(self.duration / self.h) // self.event_samples

    @property
    def outputs(self) -> int:
        return sum(a.s_i for a in self.agents)

    def replace(self, **changes: object) -> Design:
        from dataclasses import replace

        return replace(self, **changes)


def check_duration(duration: float, T: float, h: float, field: str = "run.duration") -> None:
    """A run's length: at least one event period, and within the samples hobs supports.
    Raises ``ConfigError`` naming ``field``."""
    if duration < T:
        raise ConfigError(
            field,
            f"{duration:g} s is shorter than one event period (observer.T = {T:g} s): the run "
            "would have no event, so no estimate",
        )
    if duration / h > MAX_SAMPLES:
        raise ConfigError(
            field,
            f"{duration:g} s at observer.h = {h:g} s is {duration / h:.3g} samples; at most "
            f"{MAX_SAMPLES:.0e} are supported",
        )


def build(config: Config) -> Design:
    """Check ``config`` and compute every agent's design. Raises ``ConfigError``."""
    from scipy.linalg import expm  # scipy is imported where designs are built, not where they run

    A = matrix(config.system.A, "system.A")
    n = A.shape[0]
    if A.shape[1] != n:
        raise ConfigError("system.A", f"must be square; it is {A.shape[0]} x {A.shape[1]}")
    if n > MAX_STATES:
        raise ConfigError("system.A", too_many_states(n))
    x0 = vector(config.system.x0, "system.x0", n, "n, the size of system.A")
    b = vector(config.system.b, "system.b", n, "n, the size of system.A")
    dist = config.system.disturbance
    disturbance = Disturbance()
    if dist is not None and dist.kind != "none":
        if config.system.b is None:
            raise ConfigError("system.disturbance", "needs system.b, the column nu enters through")
        disturbance = Disturbance(dist.kind, dist.amplitude, dist.frequency, dist.start)

    m = len(config.agents)
    Cs = []
    for i, agent in enumerate(config.agents, start=1):
        C = matrix(agent.C, f"agents[{i}].C")
        if C.shape[1] != n:
            raise ConfigError(
                f"agents[{i}].C",
                f"has {C.shape[1]} columns; expected n = {n} (the size of system.A)",
            )
        if not np.any(C):
            raise ConfigError(
                f"agents[{i}].C", "is zero; every agent must sense something (C_i != 0)"
            )
        Cs.append(C)

    obs = config.observer
    if obs.tau >= obs.T:
        raise ConfigError("observer.tau", f"must be smaller than T = {obs.T:g}; it is {obs.tau:g}")
    if obs.q > MAX_ITERATIONS:
        raise ConfigError(
            "observer.q",
            f"{obs.q} iterations per event are more than the {MAX_ITERATIONS} hobs supports "
            "(each is a round of z messages between neighbours, about 0.2 ms in a swarm: "
            f"q = {MAX_ITERATIONS} already takes 2 s per event)",
        )
    check_duration(config.run.duration, obs.T, obs.h)
    for name, value in (("T", obs.T), ("tau", obs.tau)):
        ratio = value / obs.h
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            raise ConfigError(
                f"observer.{name}",
                f"= {value:g} is not a whole multiple of observer.h = {obs.h:g} ({ratio:.6g} samples)",
            )

    check_magnitudes(config, A, x0, b, obs.T, config.run.duration)
    schedule = build_graph(config.graph, m, obs)

    bases = [linalg.observable_basis(C, A) for C in Cs]
    check_joint_observability(bases, n)

    noise = None
    if config.system.noise is not None and config.system.noise.std > 0:
        noise = Noise(
            config.system.noise.std, config.system.noise.seed, sum(C.shape[0] for C in Cs)
        )

    agents = tuple(
        design_agent(i, A, Cs[i - 1], bases[i - 1], config.agents[i - 1], obs.omega, obs.h)
        for i in range(1, m + 1)
    )
    Ad, bd = discretize(A, b, obs.h)
    return Design(
        name=config.name,
        A=A,
        x0=x0,
        b=b,
        disturbance=disturbance,
        noise=noise,
        agents=agents,
        T=obs.T,
        tau=obs.tau,
        q=obs.q,
        h=obs.h,
        omega=obs.omega,
        graph=schedule,
        duration=config.run.duration,
        Ad=Ad,
        bd=bd,
        expA_tau=expm(A * obs.tau),
        expA_rest=expm(A * (obs.T - obs.tau)),
        rejoin_listen=rejoin_listen(obs.rejoin_listen, agents),
    )


def too_many_states(n: int) -> str:
    """Why a plant of ``n > MAX_STATES`` states is refused."""
    return (
        f"n = {n} states is more than the {MAX_STATES} hobs supports "
        f"(the design's work grows as n^3: about 25 s at n = {MAX_STATES})"
    )


def check_magnitudes(
    config: Config, A: np.ndarray, x0: np.ndarray, b: np.ndarray, T: float, duration: float
) -> None:
    """Refuse a state, estimate or local observer state whose norm exceeds ``MAX_MAGNITUDE``
    during the run: ``x`` over ``run.duration`` (with the disturbance at its amplitude), each
    estimate ``x_i = e^{A t} xhat0_i`` until the first event, each ``w0_i`` and the noise."""
    dist = config.system.disturbance
    amplitude = abs(dist.amplitude) if dist is not None and dist.kind != "none" else 0.0
    crossing = first_crossing(A, x0, b * amplitude, duration)
    if crossing is not None:
        t, free = crossing
        field = "system.x0" if free else "system.disturbance.amplitude"
        raise ConfigError(
            field, f"|x(t)| exceeds {MAX_MAGNITUDE:.0e} by t = {t:.3g} s: {TOO_LARGE}"
        )
    zero = np.zeros(A.shape[0])
    for i, agent in enumerate(config.agents, start=1):
        if agent.xhat0 is not None and len(agent.xhat0) == A.shape[0]:
            crossing = first_crossing(A, np.array(agent.xhat0), zero, min(T, duration))
            if crossing is not None:
                raise ConfigError(
                    f"agents[{i}].xhat0",
                    f"|x_{i}(t)| exceeds {MAX_MAGNITUDE:.0e} by t = {crossing[0]:.3g} s: {TOO_LARGE}",
                )
        if agent.w0 is not None and safe_norm(np.array(agent.w0)) > MAX_MAGNITUDE:
            raise ConfigError(
                f"agents[{i}].w0", f"|w_{i}(t)| exceeds {MAX_MAGNITUDE:.0e} by t = 0 s: {TOO_LARGE}"
            )
    noise = config.system.noise
    if noise is not None and noise.std > MAX_MAGNITUDE:
        raise ConfigError(
            "system.noise.std", f"{noise.std:g} exceeds {MAX_MAGNITUDE:.0e}: {TOO_LARGE}"
        )


def first_crossing(
    A: np.ndarray,
    x0: np.ndarray,
    forcing: np.ndarray,
    duration: float,
    limit: float = MAX_MAGNITUDE,
) -> tuple[float, bool] | None:
    """When a bound on ``|x(t)|``, ``xdot = A x + forcing nu`` with ``|nu| <= 1``, first exceeds
    ``limit`` within ``[0, duration]``, and whether ``e^{A t} x0`` alone does; None if never.

    With ``zeta`` the largest eigenvalue of ``(A + A')/2`` (so ``|e^{A s}| <= e^{zeta s}``),
    ``e^{zeta D} (|x0| + D |forcing|)`` settles most configs at once. Otherwise ``e^{A t} x0``
    is taken exactly on a grid of at least 1000 steps (fine enough that ``e^{zeta step} <=
    e^5``, where at most 100000 steps do), and the forced part is bounded by
    ``sum_k step e^{zeta step} |e^{A t_k} forcing|``.
    """
    from scipy.linalg import expm

    zeta = max(float(np.max(np.linalg.eigvalsh((A + A.T) / 2))), 0.0)
    start = safe_norm(x0) + duration * safe_norm(forcing)
    if start == 0.0 or (zeta * duration < 700 and start * math.exp(zeta * duration) <= limit):
        return None
    steps = int(min(100_000, max(1000, math.ceil(zeta * duration / 5))))
    dt = duration / steps
    within = math.exp(min(zeta * dt, 700.0))
    step = expm(A * dt)
    X = np.stack([x0, forcing], axis=1)
    forced = 0.0
    with np.errstate(all="ignore"):
        for k in range(steps + 1):
            free = safe_norm(X[:, 0])
            if free > limit:
                return k * dt, True
            if free + forced > limit:
                return k * dt, False
            forced += dt * within * safe_norm(X[:, 1])
            X = step @ X
    return None


def safe_norm(v: np.ndarray) -> float:
    """``|v|_2`` without overflow in the squares; infinite for a non-finite ``v``."""
    top = float(np.max(np.abs(v))) if v.size else 0.0
    if not math.isfinite(top):
        return math.inf
    return top * float(np.linalg.norm(v / top)) if top else 0.0


REJOIN_SHRINK = 1e9
"""``rejoin_listen = "auto"``: listen until the local observer's error has shrunk this much."""


def rejoin_listen(setting: float | str, agents: Sequence[AgentDesign]) -> tuple[float, ...]:
    """Each agent's listening time after a rejoin: ``setting`` seconds, or for ``"auto"``
    ``ln(REJOIN_SHRINK) / rate_i``, its local observer's time to shrink its error that much
    (an agent that observes nothing by itself has no error of its own to wait out)."""
    if setting != "auto":
        return tuple(float(setting) for _ in agents)
    return tuple(math.log(REJOIN_SHRINK) / a.rate if a.n_i else 0.0 for a in agents)


def matrix(value: Sequence[Sequence[float]], field: str) -> np.ndarray:
    """A rectangular, non-empty matrix of finite numbers (pydantic checked the numbers)."""
    if not value or not value[0]:
        raise ConfigError(field, "is empty")
    width = len(value[0])
    for r, row in enumerate(value, start=1):
        if len(row) != width:
            raise ConfigError(field, f"row {r} has {_entries(len(row))}; row 1 has {width}")
    return np.array(value, dtype=float)


def vector(value: Sequence[float] | None, field: str, size: int, what: str) -> np.ndarray:
    """A vector of ``size`` entries, zeros when absent."""
    if value is None:
        return np.zeros(size)
    if len(value) != size:
        raise ConfigError(field, f"has {_entries(len(value))}; expected {what} = {size}")
    return np.array(value, dtype=float)


def _entries(count: int) -> str:
    return f"{count} entr{'y' if count == 1 else 'ies'}"


def build_graph(cfg: GraphConfig, m: int, obs: object) -> graphs.GraphSchedule:
    """The neighbour-graph schedule, each graph checked for strong connectivity."""
    if cfg.neighbors is not None:
        adj = neighbor_graph(cfg.neighbors, m, "graph.neighbors")
        if not graphs.is_strongly_connected(adj):
            raise ConfigError(
                "graph.neighbors", "is not strongly connected: " + graphs.describe_unreachable(adj)
            )
        return graphs.FixedGraph(adj)
    if cfg.schedule is not None:
        if not cfg.schedule:
            raise ConfigError("graph.schedule", "is empty")
        starts, adjs = [], []
        for k, entry in enumerate(cfg.schedule, start=1):
            field = f"graph.schedule[{k}]"
            if k == 1 and entry.at != 0:
                raise ConfigError(
                    f"{field}.at", f"the first graph must start at 0; it starts at {entry.at:g}"
                )
            if k > 1 and entry.at <= starts[-1]:
                raise ConfigError(
                    f"{field}.at",
                    f"= {entry.at:g} must be later than the entry before ({starts[-1]:g})",
                )
            adj = neighbor_graph(entry.neighbors, m, f"{field}.neighbors")
            if not graphs.is_strongly_connected(adj):
                raise ConfigError(
                    f"{field}.neighbors",
                    f"the graph from t = {entry.at:g} s is not strongly connected: "
                    + graphs.describe_unreachable(adj),
                )
            starts.append(entry.at)
            adjs.append(adj)
        return graphs.PiecewiseGraph(starts, adjs)
    rnd = cfg.random
    assert rnd is not None
    return graphs.RandomGraph(m, rnd.seed, rnd.switch_every, rnd.arc_probability)


def neighbor_graph(lists: Sequence[Sequence[int]], m: int, field: str) -> np.ndarray:
    """Check neighbour lists ``N_1 .. N_m`` (labels 1..m) and return the adjacency."""
    if len(lists) != m:
        raise ConfigError(field, f"has {len(lists)} lists; expected one per agent ({m})")
    for i, labels in enumerate(lists, start=1):
        for j in labels:
            if not 1 <= j <= m:
                raise ConfigError(f"{field}[{i}]", f"{j} is not an agent label (agents are 1..{m})")
    return graphs.from_neighbor_lists(lists, m)


def check_joint_observability(bases: list[np.ndarray], n: int) -> None:
    """Raise naming the directions of x that no agent observes, if there are any."""
    hidden = linalg.null_basis(np.hstack(bases).T)
    if hidden.shape[1]:
        dirs = "; ".join(format_direction(hidden[:, k]) for k in range(min(hidden.shape[1], 3)))
        more = hidden.shape[1] - 3
        raise ConfigError(
            "agents",
            f"the system is not jointly observable: no agent sees the direction{'s' if hidden.shape[1] > 1 else ''} "
            + dirs
            + (f" and {more} more" if more > 0 else "")
            + " of x",
        )


def format_direction(v: np.ndarray) -> str:
    v = v / v[np.argmax(np.abs(v))]
    v[np.abs(v) < 1e-12] = 0.0
    return "[" + ", ".join(f"{c:.4g}" for c in v) + "]"


def design_agent(
    i: int, A: np.ndarray, C: np.ndarray, basis: np.ndarray, cfg: object, omega: float, h: float
) -> AgentDesign:
    """Agent ``i``'s ``L, Abar, Cbar, K, Phi, Gamma, Q, P`` (see the module docstring)."""
    n = A.shape[0]
    n_i = basis.shape[1]
    if cfg.L is None:
        L = basis.T.copy()
    else:
        L = matrix(cfg.L, f"agents[{i}].L")
        check_L(L, basis, n, i)
    L_pinv = np.linalg.pinv(L)
    Abar = L @ A @ L_pinv
    Cbar = C @ L_pinv
    s_i = C.shape[0]

    if cfg.K is None:
        try:
            K, source = place_observer(Abar, Cbar, omega)
        except np.linalg.LinAlgError:
            raise ConfigError(
                f"agents[{i}].K",
                f"no local observer decaying at omega = {omega:g} could be computed: (Cbar_{i}, "
                f"Abar_{i}) is too weakly observable for float64 ({n_i} states seen through "
                f"{s_i} output{'s' if s_i > 1 else ''}); give agents[{i}].K, or let agent {i} "
                "sense more outputs",
            ) from None
    else:
        K = matrix(cfg.K, f"agents[{i}].K")
        if K.shape != (n_i, s_i):
            raise ConfigError(
                f"agents[{i}].K",
                f"is {K.shape[0]} x {K.shape[1]}; expected n_{i} x s_{i} = {n_i} x {s_i}",
            )
        source = "given"
    poles = np.linalg.eigvals(Abar + K @ Cbar)
    if np.max(poles.real) >= 0:
        raise ConfigError(
            f"agents[{i}].K",
            f"Abar_{i} + K_{i} Cbar_{i} is not stable: its eigenvalues are {format_poles(poles)}",
        )
    Phi, Gamma = sample_observer(Abar, Cbar, K, h, f"agents[{i}].K")

    if cfg.G is None:
        Q = L.T @ np.linalg.inv(L @ L.T)
    else:
        Gw = matrix(cfg.G, f"agents[{i}].G")
        check_G(Gw, L, i)
        Q = L.T @ Gw
    P = np.eye(n) - Q @ L

    w0 = vector(cfg.w0, f"agents[{i}].w0", n_i, f"n_{i}, the rows of L_{i}")
    xhat0 = vector(cfg.xhat0, f"agents[{i}].xhat0", n, "n, the size of system.A")
    return AgentDesign(
        id=i,
        C=C,
        L=L,
        Abar=Abar,
        Cbar=Cbar,
        K=K,
        K_source=source,
        poles=poles,
        Phi=Phi,
        Gamma=Gamma,
        Q=Q,
        P=P,
        w0=w0,
        xhat0=xhat0,
    )


def check_L(L: np.ndarray, basis: np.ndarray, n: int, i: int) -> None:
    """A given ``L_i`` must have ``n`` columns and kernel exactly ``[C_i|A]``."""
    field = f"agents[{i}].L"
    n_i = basis.shape[1]
    if L.shape[1] != n:
        raise ConfigError(field, f"has {L.shape[1]} columns; expected n = {n}")
    if L.shape[0] != n_i:
        raise ConfigError(
            field,
            f"has {L.shape[0]} rows; the unobservable space of (C_{i}, A) has dimension {n - n_i}, "
            f"so L_{i} needs n_{i} = {n_i} rows",
        )
    rows = linalg.observable_basis(L, np.zeros((n, n)))
    if rows.shape[1] != n_i:
        raise ConfigError(field, f"has rank {rows.shape[1]}; its {n_i} rows must be independent")
    angle = linalg.subspace_angle(rows, basis)
    if angle > KERNEL_TOLERANCE:
        raise ConfigError(
            field,
            f"its kernel is not the unobservable space of (C_{i}, A) (they differ by an angle of "
            f"{math.asin(min(angle, 1.0)):.3g} rad; write entries to full precision)",
        )


def check_G(G: np.ndarray, L: np.ndarray, i: int) -> None:
    """``Q_i = L_i' G_i`` needs ``G_i`` symmetric positive definite, ``spec(L_i'G_iL_i)`` in (0, 1]."""
    field = f"agents[{i}].G"
    n_i = L.shape[0]
    if G.shape != (n_i, n_i):
        raise ConfigError(
            field, f"is {G.shape[0]} x {G.shape[1]}; expected n_{i} x n_{i} = {n_i} x {n_i}"
        )
    if not np.allclose(G, G.T, rtol=1e-12, atol=1e-14):
        raise ConfigError(field, "must be symmetric")
    if np.min(np.linalg.eigvalsh(G)) <= 0:
        raise ConfigError(field, "must be positive definite")
    top = float(np.max(np.linalg.eigvalsh(L.T @ G @ L)))
    if top > 1 + 1e-12:
        raise ConfigError(
            field,
            f"the spectrum of L_{i}' G_{i} L_{i} must lie in (0, 1]; its largest eigenvalue is {top:.6g}",
        )


def observer_poles(omega: float, n_i: int) -> np.ndarray:
    """The default local observer spectrum: ``-omega, -1.5 omega, -2 omega, ...`` (slowest at ``-omega``)."""
    return -omega * (1.0 + 0.5 * np.arange(n_i))


def place_observer(Abar: np.ndarray, Cbar: np.ndarray, omega: float) -> tuple[np.ndarray, str]:
    """A gain ``K`` making ``Abar + K Cbar`` decay at rate ``omega``.

    Pole placement at ``observer_poles`` for up to ``PLACE_MAX_STATES`` states; beyond that,
    or where placement is ill-conditioned, a Riccati design for ``Abar + omega I``, which
    puts every pole left of ``-omega`` (placement spreads the poles over ``n_i omega / 2``
    and its iteration takes seconds for a few dozen states). Raises ``LinAlgError`` when
    no gain decaying at ``omega`` can be computed (a pair too weakly observable for float64:
    one output seeing a dozen modes of close frequencies is enough).
    """
    from scipy.linalg import solve_continuous_are

    n_i = Abar.shape[0]
    if n_i <= PLACE_MAX_STATES:
        from scipy.signal import place_poles  # slow to import; rarely needed

        poles = observer_poles(omega, n_i)
        try:
            K = -place_poles(Abar.T, Cbar.T, poles).gain_matrix.T
            achieved = np.linalg.eigvals(Abar + K @ Cbar)
            if np.allclose(np.sort(achieved.real), np.sort(poles), rtol=1e-6) and np.allclose(
                achieved.imag, 0, atol=1e-6 * omega
            ):
                return K, "placed"
        except (ValueError, np.linalg.LinAlgError):
            pass
    shifted = Abar + omega * np.eye(n_i)
    try:
        X = solve_continuous_are(shifted.T, Cbar.T, np.eye(n_i), np.eye(Cbar.shape[0]))
    except ValueError as exc:
        raise np.linalg.LinAlgError(str(exc)) from None
    K = -X @ Cbar.T
    if not np.isfinite(K).all() or linalg.spectral_abscissa(Abar + K @ Cbar) > -omega * (1 - 1e-6):
        raise np.linalg.LinAlgError("the Riccati design does not decay at omega")
    return K, "riccati"


def sample_observer(
    Abar: np.ndarray, Cbar: np.ndarray, K: np.ndarray, h: float, field: str
) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)`` of ``w(t + h) = Phi w(t) - Gamma y(t)``, exact at the samples.

    A zero-order hold of the continuous observer is not exact: ``y`` changes within a sample.
    Instead ``Gamma`` is chosen so that ``Phi = e^{Abar h} + Gamma Cbar`` is *similar* to
    ``E = e^{(Abar + K Cbar) h}``. Then, since ``L x`` itself moves by ``e^{Abar h}`` over a
    sample, the error ``mu = w - L x`` obeys ``mu(t + h) = Phi mu(t)``: it contracts by exactly
    the designed spectrum ``exp(h eig(Abar + K Cbar))``, with the continuous design's eigenvector
    structure. ``T`` solves the Sylvester equation ``E T - T e^{Abar h} = H Cbar`` with
    ``H = int_0^h e^{(Abar + K Cbar) s} ds K`` (so ``T -> I`` and ``Gamma -> h K`` as ``h -> 0``),
    and ``Gamma = T^-1 H`` gives ``T^-1 E T = e^{Abar h} + Gamma Cbar``; it is accepted when
    ``T`` is well conditioned and the similarity holds to rounding (a backward check: comparing
    eigenvalues would fail on the sensitivity of a large non-normal ``E``, not on ``Gamma``).
    Where the two spectra meet (the Sylvester equation is singular) ``Gamma`` is placed
    directly on ``(e^{Abar h}, Cbar)``, for up to ``PLACE_MAX_STATES`` states.
    """
    from scipy.linalg import expm, solve_sylvester

    n_i, s_i = K.shape
    F = Abar + K @ Cbar
    aug = np.zeros((n_i + s_i, n_i + s_i))
    aug[:n_i, :n_i] = F
    aug[:n_i, n_i:] = K
    blocks = expm(aug * h)
    E, H = blocks[:n_i, :n_i], blocks[:n_i, n_i:]
    Ad = expm(Abar * h)
    Gamma = None
    try:
        Tm = solve_sylvester(E, -Ad, H @ Cbar)
        if np.isfinite(Tm).all() and np.linalg.cond(Tm) < 1e8:
            Gamma = np.linalg.solve(Tm, H)
            residual = np.linalg.norm(Tm @ (Ad + Gamma @ Cbar) - E @ Tm)
            if not residual <= 1e-10 * np.linalg.norm(E) * np.linalg.norm(Tm):
                Gamma = None
    except (ValueError, np.linalg.LinAlgError):
        Gamma = None
    if Gamma is None:
        if n_i > PLACE_MAX_STATES:
            raise ConfigError(
                field,
                f"cannot sample this local observer exactly at h: its {n_i} states make the "
                "similarity to e^{(Abar + K Cbar) h} ill-conditioned",
            )
        from scipy.signal import place_poles

        target = np.linalg.eigvals(E)

        try:
            Gamma = -place_poles(Ad.T, Cbar.T, target).gain_matrix.T
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ConfigError(
                field, f"cannot sample this local observer exactly at h: {exc}"
            ) from None
        if not _same_spectrum(Ad + Gamma @ Cbar, target):
            raise ConfigError(
                field, "cannot sample this local observer exactly at h (ill-conditioned)"
            )
    return Ad + Gamma @ Cbar, Gamma


def _same_spectrum(M: np.ndarray, target: np.ndarray, tol: float = 1e-8) -> bool:
    got = list(np.linalg.eigvals(M))
    for lam in target:
        k = int(np.argmin([abs(g - lam) for g in got]))
        if abs(got[k] - lam) > tol * max(1.0, abs(lam)):
            return False
        got.pop(k)
    return True


def format_poles(poles: np.ndarray) -> str:
    """``-2, -3, 0.1±1.9j``: conjugate pairs folded, sorted by real part."""
    out, seen = [], []
    for p in sorted(poles, key=lambda z: (z.real, abs(z.imag))):
        if any(abs(p - s) < 1e-9 for s in seen):
            continue
        if abs(p.imag) > 1e-9:
            out.append(f"{p.real:.4g}±{abs(p.imag):.4g}j")
            seen.append(np.conj(p))
        else:
            out.append(f"{p.real:.4g}")
    return ", ".join(out)
