"""The paper's constants (section IV, Proposition 1, Lemma 1) and a tighter certificate.

- ``zeta``: the largest eigenvalue of ``(A + A')/2``, so ``|e^{At}|_2 <= e^{zeta t}``.
- ``rho = max |P_j1 ... P_jL|_2`` over products in which every ``P_i`` occurs, and
  ``gamma = 1 - (m-1)(1-rho)/m^((m-1)^2)`` (Proposition 1, with ``L = (m-1)^2``).
- the bound ``q > (1 + zeta T / ln(1/gamma)) ((m-1)^2 + 1)`` (eq. "q"), ``r = q // ((m-1)^2+1)``,
  ``lambda = (r/T) ln(1/gamma) - zeta`` (eq. "lambda") and condition (eq. "omega").

The paper's ``gamma`` holds for every strongly connected graph sequence and is very
conservative (``m^((m-1)^2)`` in its denominator). The *certified contraction* is the
mixed-matrix norm (eq. "mmn") of the actual product ``P(F(q) x I) ... P(F(1) x I)`` of this
config's graphs, worst over the first events; with ``e^{zeta T}`` it bounds the per-event
factor ``||Omega_j||`` of the error recursion (eq. "big1").
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from hobs.core.design import Design
from hobs.core.estimator import iteration_time
from hobs.core.graph import flocking_matrix
from hobs.core.linalg import mixed_norm

RHO_NODE_BUDGET = 20_000
"""Branch-and-bound nodes for ``rho`` before settling for a certified upper bound."""
RHO_FLOP_BUDGET = 1e10
"""Work allowed for ``rho`` (a node is a product and a 2-norm, about ``12 n^3``): for a large
``n`` fewer nodes than ``RHO_NODE_BUDGET``, and the bound says so."""
PRODUCT_FLOP_BUDGET = 2e10
"""Work allowed for the certified products and their mixed norms; larger configs skip them."""
TRANSIENT_FLOP_BUDGET = 2e9
"""Work allowed per agent for ``g_1`` (``400`` powers of ``Phi_i``); a large ``n_i`` samples fewer."""
RANDOM_EVENTS_CHECKED = 20


@dataclass(frozen=True)
class Constants:
    """What ``hobs design`` reports; ``None`` where a quantity is undefined or was skipped."""

    n: int
    m: int
    q: int
    T: float
    tau: float
    zeta: float
    rho: float
    rho_method: str
    gamma: float
    log_inv_gamma: float
    q_bound: float
    """Theorem 1's bound on q; ``inf`` where no float holds it (see ``q_bound_log10``)."""
    q_bound_log10: float | None
    """``log10`` of the bound where it is finite but beyond a float: for m = 30,
    ``1 - gamma`` is about ``30^-841``, and the bound about ``10^1244``. None otherwise."""
    r: int
    lambda_: float | None
    omega: float
    observer_rate: float
    omega_satisfied: bool
    contraction: float | None
    contraction_events: int
    event_factor: float | None
    certified_rate: float | None
    q_certified_min: int | None
    contraction_method: str
    g1: float
    theta: float | None
    g: float | None
    notes: list[str] = field(default_factory=list)
    cautions: list[tuple[str, str]] = field(default_factory=list)
    """``(kind, message)``: what in the design keeps a run from converging as one expects
    (``slow_observers``, ``large_gain``); a run's summary carries them as warnings."""

    @property
    def q_satisfied(self) -> bool:
        return self.q > self.q_bound

    @property
    def q_bound_text(self) -> str:
        """The bound as a person reads it: ``44.998``, ``10^1242.0``, or why it is infinite."""
        if self.q_bound_log10 is not None:
            return f"10^{self.q_bound_log10:.1f}"
        if self.q_bound == math.inf:
            return f"inf (rho = {self.rho:.6g}: no q is certified)"
        return f"{self.q_bound:.6g}"


def zeta(A: np.ndarray) -> float:
    """The largest eigenvalue of ``(A + A')/2``."""
    return float(np.max(np.linalg.eigvalsh((A + A.T) / 2)))


def rho(Ps: list[np.ndarray], budget: int = RHO_NODE_BUDGET) -> tuple[float, str]:
    """Proposition 1's ``rho``, exactly by branch and bound, or a certified upper bound.

    Products are built left to right; since every ``|P_j|_2 <= 1``, appending a factor never
    raises the norm, so a prefix whose norm is below the best complete product is pruned,
    and once every ``P_i`` occurs further factors cannot help. Agents with the same ``P_i``
    count once (requiring both to occur is requiring one), and a prefix whose product was
    already explored with the same factors covered is skipped. For orthogonal projections
    (``P P = P``) repeats in a row are dropped and shorter products count (padding with a
    repeat changes nothing); the product length is ``max((m-1)^2, m)`` (for ``m = 2`` the
    paper's ``(m-1)^2 = 1`` cannot contain both). If the node budget runs out, the largest
    norm among unexplored prefixes, or the largest norm of two different factors side by side,
    bounds ``rho`` from above; for a large ``n`` the budget is ``RHO_FLOP_BUDGET`` worth of
    nodes, a dozen at ``n = 400``.
    """
    m = len(Ps)
    if m == 1:
        return 0.0, "exact (m = 1: P_1 = 0)"
    n = Ps[0].shape[0]
    affordable = int(RHO_FLOP_BUDGET / (12 * n**3))
    why = f", all that n = {n} affords" if affordable < budget else ""
    budget = min(budget, affordable)
    length = max((m - 1) ** 2, m)
    distinct: list[np.ndarray] = []
    for P in Ps:
        if not any(np.allclose(P, D, atol=1e-12) for D in distinct):
            distinct.append(P)
    k = len(distinct)
    idempotent = all(np.allclose(P @ P, P, atol=1e-12) for P in distinct)
    everyone = (1 << k) - 1
    best = 0.0
    seen: dict[tuple[int, int, bytes], int] = {}  # the product by digest: n^2 numbers each
    stack = [(np.linalg.norm(P, 2), P, i, 1 << i, 1) for i, P in enumerate(distinct)]
    nodes = 0
    while stack:
        if nodes >= budget:
            bound = max([best] + [s[0] for s in stack])
            if k * (k - 1) * 12 * n**3 <= RHO_FLOP_BUDGET:
                bound = min(bound, _pair_bound(distinct))
            return min(
                bound, 1.0
            ), f"upper bound (branch and bound stopped after {budget} products{why})"
        norm, X, last, covered, depth = stack.pop()
        nodes += 1
        if norm <= best:
            continue
        if covered == everyone and (idempotent or depth == length):
            best = norm
            continue
        missing = k - bin(covered).count("1")
        if depth + max(missing, 1) > length:
            continue
        key = (covered, last, hashlib.blake2b(np.round(X, 12).tobytes(), digest_size=16).digest())
        if idempotent and seen.get(key, length + 1) <= depth:
            continue
        seen[key] = depth
        children = []
        for j, P in enumerate(distinct):
            if idempotent and j == last:
                continue
            Y = X @ P
            children.append((np.linalg.norm(Y, 2), Y, j, covered | (1 << j), depth + 1))
        children.sort(key=lambda c: c[0])
        stack.extend(children)
    return best, "exact (branch and bound over all products)"


def _pair_bound(Ps: list[np.ndarray]) -> float:
    """``max_{a != b} |P_a P_b|_2``: every product in which two different factors occur has
    two of them side by side, and the other factors have norm at most 1."""
    return max(
        float(np.linalg.norm(P @ Q, 2))
        for a, P in enumerate(Ps)
        for b, Q in enumerate(Ps)
        if a != b
    )


def gamma_of(m: int, rho_value: float) -> tuple[float, float]:
    """``(gamma, ln(1/gamma))``, the logarithm computed without cancellation."""
    if m == 1:
        return 0.0, math.inf
    if rho_value >= 1.0:
        return 1.0, 0.0
    x = math.exp(math.log(m - 1) + math.log1p(-rho_value) - (m - 1) ** 2 * math.log(m))
    return 1.0 - x, -math.log1p(-x)


def q_bound_log10_of(m: int, rho_value: float, z: float, T: float) -> float:
    """``log10`` of Theorem 1's bound ``(1 + zeta T / ln(1/gamma))((m-1)^2+1)`` when
    ``1 - gamma = (m-1)(1-rho)/m^((m-1)^2)`` is too small for a float (``zeta > 0``,
    ``rho < 1``): there ``ln(1/gamma) = 1 - gamma`` and the 1 is negligible."""
    ln_x = math.log(m - 1) + math.log1p(-rho_value) - (m - 1) ** 2 * math.log(m)
    return (math.log(z * T) - ln_x + math.log((m - 1) ** 2 + 1)) / math.log(10)


def analyze(design: Design) -> Constants:
    """Every constant of the paper for ``design``, plus the certified contraction."""
    m, n, q, T, tau = design.m, design.n, design.q, design.T, design.tau
    notes: list[str] = []
    z = zeta(design.A)
    Ps = [a.P for a in design.agents]
    rho_value, rho_method = rho(Ps)
    if not all(np.allclose(P @ P, P, atol=1e-12) for P in Ps):
        notes.append(
            "some G_i are given: the P_i are not orthogonal projections, as Proposition 1 assumes"
        )
    gam, log_inv = gamma_of(m, rho_value)
    block = (m - 1) ** 2 + 1
    q_bound_log10 = None
    if log_inv == math.inf:
        q_bound = 0.0
    elif log_inv == 0.0:
        q_bound = math.inf if z > 0 else 0.0
        if z > 0 and rho_value < 1.0:  # 1 - gamma underflowed: finite, beyond a float
            q_bound_log10 = q_bound_log10_of(m, rho_value, z, T)
    else:
        q_bound = max((1 + z * T / log_inv) * block, 0.0)
    r = q // block
    lam = None if log_inv == math.inf else (r / T) * log_inv - z
    rate = min(a.rate for a in design.agents)
    omega_ok = True if log_inv == math.inf else rate + z > (r / T) * log_inv

    cert = certify(design, z)
    transients = [_transient(a.Phi, rate, design.h) for a in design.agents]
    g1 = max(g for g, _ in transients)
    fewest = min(k for _, k in transients)
    if fewest < 400:
        biggest = max(a.n_i for a in design.agents)
        notes.append(f"g_1 is sampled at {fewest} instants, not 400 (n_i up to {biggest})")
    g = None
    if cert.theta_norm is not None and lam is not None:
        beta = _exp(z * T) * gam**r
        alpha = math.exp(-rate * T)
        if alpha < beta < math.inf:
            g = g1 * cert.theta_norm * alpha ** ((T + tau) / tau) / (beta - alpha)
    return Constants(
        n=n,
        m=m,
        q=q,
        T=T,
        tau=tau,
        zeta=z,
        rho=rho_value,
        rho_method=rho_method,
        gamma=gam,
        log_inv_gamma=log_inv,
        q_bound=q_bound,
        q_bound_log10=q_bound_log10,
        r=r,
        lambda_=lam,
        omega=design.omega,
        observer_rate=rate,
        omega_satisfied=omega_ok,
        contraction=cert.contraction,
        contraction_events=cert.events,
        event_factor=cert.factor,
        certified_rate=cert.rate,
        q_certified_min=cert.q_min,
        contraction_method=cert.method,
        g1=g1,
        theta=cert.theta_norm,
        g=g,
        notes=notes + cert.notes,
        cautions=cautions(design, rate),
    )


LARGE_GAIN = 1e8
"""Entries of a ``K_i`` beyond this amplify rounding in ``w_i`` as much: the error settles on
a floor far above machine precision (an ``(C_i, A)`` barely observable at ``omega``)."""


def cautions(design: Design, rate: float) -> list[tuple[str, str]]:
    """What keeps this design's runs from converging as one would expect: local observers
    too slow for the run's length, gains large enough to lose precision."""
    out: list[tuple[str, str]] = []
    shrink = rate * design.duration
    if shrink < math.log(10):
        slowest = min(design.agents, key=lambda a: a.rate).id
        out.append(
            (
                "slow_observers",
                f"the slowest local observer (agent {slowest}) decays at {rate:.3g}/s: over "
                f"the run's {design.duration:g} s its error shrinks by a factor of "
                f"{math.exp(shrink):.3g} at most, so the estimates cannot converge within the run",
            )
        )
    for a in design.agents:
        biggest = float(np.abs(a.K).max()) if a.K.size else 0.0
        if biggest > LARGE_GAIN:
            out.append(
                (
                    "large_gain",
                    f"agent {a.id}'s gain K_i has entries up to {biggest:.2g}: (C_i, A) is barely "
                    "observable at this omega, and rounding in its local observer is amplified "
                    "as much (expect an error floor far above machine precision)",
                )
            )
    return out


@dataclass
class Certificate:
    contraction: float | None
    factor: float | None
    rate: float | None
    q_min: int | None
    events: int
    method: str
    theta_norm: float | None
    notes: list[str]


def events_to_check(design: Design) -> int:
    """How many first events the worst case is taken over."""
    runs = max(design.events, 1)
    g = design.graph
    if g.is_fixed:
        return 1
    if g.settles_at is not None:
        settled = math.ceil((g.settles_at + design.tau) / design.T) + 1
        return max(1, min(runs, settled, 200))
    return min(runs, RANDOM_EVENTS_CHECKED)


def _step_cost(m: int, n: int) -> float:
    """Work of one ``P (F x I) X`` with ``X`` of ``mn`` columns."""
    return m**3 * n**2 + 2 * m**2 * n**3


def _norm_cost(m: int, n: int) -> float:
    """Work of one mixed norm of an ``mn x mn`` matrix: ``m^2`` spectral norms of ``n x n``."""
    return 10 * m**2 * n**3


def certify(design: Design, z: float) -> Certificate:
    """The mixed norm of the iteration product per event, worst over the first events."""
    m, n, q, T = design.m, design.n, design.q, design.T
    events = events_to_check(design)
    cost = events * (2 * q * _step_cost(m, n) + 3 * _norm_cost(m, n))
    if cost > PRODUCT_FLOP_BUDGET:
        return Certificate(
            None,
            None,
            None,
            None,
            events,
            f"skipped (m = {m}, n = {n}: the {m * n} x {m * n} products are too large to form)",
            None,
            [],
        )
    worst, theta = 0.0, 0.0
    for j in range(1, events + 1):
        Pi, S = window_product(design, j, q)
        worst = max(worst, mixed_norm(Pi, n, n))
        theta = max(theta, _theta_norm(design, S))
    log_factor = z * T + math.log(worst) if worst > 0 else -math.inf
    factor = _exp(log_factor)
    rate = -log_factor / T
    q_min, notes = smallest_certified_q(design, z, events, max(4 * q, 400))
    return Certificate(
        worst,
        factor,
        rate if math.isfinite(rate) else None,
        q_min,
        events,
        "exact mixed norm of the iteration product"
        + (f", worst of the first {events} events" if events > 1 else ""),
        theta,
        notes,
    )


def window_product(design: Design, j: int, q: int) -> tuple[np.ndarray, np.ndarray]:
    """``Pi = P(F(q) x I) ... P(F(1) x I)`` and ``S = sum_s P(F(q) x I) ... P(F(s) x I) + I``.

    ``F(k)`` is the flocking matrix of ``N(tau_k)`` of event ``j`` with ``q`` iterations.
    """
    m, n = design.m, design.n
    P = np.stack([a.P for a in design.agents])
    Pi = np.eye(m * n)
    S = np.zeros((m * n, m * n))
    cache: dict[int, np.ndarray] = {}
    for k in range(1, q + 1):
        version = design.graph.version_at(iteration_time(j, k, design.T, design.tau, q))
        F = cache.get(version)
        if F is None:
            F = cache[version] = flocking_matrix(design.graph.graph(version))
        Pi = _apply(F, P, Pi)
        S = _apply(F, P, S) + np.eye(m * n)
    return Pi, S


def _apply(F: np.ndarray, P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``P (F x I) X`` using the block structure."""
    m, n = P.shape[0], P.shape[1]
    Y = np.einsum("ij,jab->iab", F, X.reshape(m, n, -1))
    return (P @ Y).reshape(m * n, -1)


def _theta_norm(design: Design, S: np.ndarray) -> float:
    """``||Theta_j|| = ||e^{Abar tau} S Q||`` (eq. "big2"), blocks ``n x n_i``."""
    m, n = design.m, design.n
    Q = np.zeros((m * n, sum(a.n_i for a in design.agents)))
    c = 0
    for k, a in enumerate(design.agents):
        Q[k * n : (k + 1) * n, c : c + a.n_i] = a.Q
        c += a.n_i
    ES = (design.expA_tau @ S.reshape(m, n, -1)).reshape(m * n, -1)  # (I x e^{A tau}) S
    return mixed_norm(ES @ Q, n, [a.n_i for a in design.agents])


def smallest_certified_q(
    design: Design, z: float, events: int, cap: int
) -> tuple[int | None, list[str]]:
    """The smallest ``q`` with ``e^{zeta T} max_j ||P(F(q) x I) ... P(F(1) x I)|| < 1``."""
    m, n, T = design.m, design.n, design.T
    limit = _exp(-z * T)
    P = np.stack([a.P for a in design.agents])
    step, norm = _step_cost(m, n), _norm_cost(m, n)
    spent = 0.0
    if design.graph.is_fixed:
        F = flocking_matrix(design.graph.graph(0))
        Pi = np.eye(m * n)
        for q in range(1, cap + 1):
            spent += step + norm
            if spent > PRODUCT_FLOP_BUDGET:
                return None, [
                    f"search for the smallest certified q stopped at q = {q - 1} (work budget)"
                ]
            Pi = _apply(F, P, Pi)
            if mixed_norm(Pi, n, n) < limit:
                return q, []
        return None, [f"no q up to {cap} is certified"]
    for q in range(1, cap + 1):
        spent += events * (2 * q * step + norm)
        if spent > PRODUCT_FLOP_BUDGET:
            return None, [
                f"search for the smallest certified q stopped at q = {q - 1} (work budget)"
            ]
        if all(
            mixed_norm(window_product(design, j, q)[0], n, n) < limit for j in range(1, events + 1)
        ):
            return q, []
    return None, [f"no q up to {cap} is certified"]


def _exp(x: float) -> float:
    """``e^x``, infinite instead of an overflow error."""
    return math.exp(x) if x < 709.0 else math.inf


def _transient(Phi: np.ndarray, rate: float, h: float) -> tuple[float, int]:
    """``(g_1, instants)``: ``g_1 = max_k |Phi^k|_2 e^{rate k h}``, the overshoot of a sampled
    local observer, and how many instants it was taken over.

    Taken over 400 instants up to ``20/rate`` seconds (numerically, not a proof); a large
    ``n_i`` gets fewer, down to 8, within ``TRANSIENT_FLOP_BUDGET``.
    """
    instants = int(min(400, max(8, TRANSIENT_FLOP_BUDGET // (12 * Phi.shape[0] ** 3))))
    samples = max(1, round(20.0 / max(rate, 1e-9) / h / instants))
    step = np.linalg.matrix_power(Phi, samples)
    M = np.eye(Phi.shape[0])
    worst = 1.0
    for k in range(1, instants + 1):
        M = step @ M
        worst = max(worst, float(np.linalg.norm(M, 2)) * _exp(rate * k * samples * h))
    return worst, instants


def initial_errors(design: Design) -> tuple[float, float]:
    """``(delta_x, max_i |mu_i(0)|)``: the largest initial estimate and local observer errors."""
    dx = max(float(np.linalg.norm(a.xhat0 - design.x0)) for a in design.agents)
    dmu = max(float(np.linalg.norm(a.w0 - a.L @ design.x0)) for a in design.agents)
    return dx, dmu


def theorem_envelope(design: Design, c: Constants, t: np.ndarray) -> np.ndarray | None:
    """Theorem 1's bound ``e^{-lambda t}(delta_x + g max_i |mu_i(0)|)``, with the proof's ``g``."""
    if c.g is None or c.lambda_ is None:
        return None
    dx, dmu = initial_errors(design)
    return np.exp(-c.lambda_ * t) * (dx + c.g * dmu)


def certified_bound(design: Design, c: Constants, t: np.ndarray) -> np.ndarray | None:
    """An upper bound on ``max_i |x_i(t) - x(t)|_2`` from the certified per-event factor.

    At events ``e_j <= beta e_{j-1} + ||Theta|| g_1 max_i|mu_i(0)| e^{-omega (t_j - tau)}`` (eq.
    "errordynamic" in the mixed norm, ``beta`` the event factor, ``omega`` the local observers'
    rate); between events ``e(t) <= e^{zeta (t - t_j)} e_j``. It holds without disturbance or noise,
    for the graphs the contraction was taken over.
    """
    if c.event_factor is None or c.theta is None:
        return None
    dx, dmu = initial_errors(design)
    j_of_t = np.floor(t / c.T + 1e-9).astype(int)
    bounds = [dx]
    for j in range(1, int(j_of_t.max()) + 1):
        forcing = c.theta * c.g1 * dmu * math.exp(-c.observer_rate * (j * c.T - c.tau))
        bounds.append(c.event_factor * bounds[-1] + forcing)
    e_j = np.array(bounds)[j_of_t]
    return e_j * np.exp(c.zeta * (t - j_of_t * c.T))
