"""The hybrid estimator's update law (section III of the paper): pure numpy, no I/O, no clock.

Every function takes a leading agent axis, so the reference simulator calls it once for
all ``m`` agents and an agent process calls it for itself (a batch of one); there is no
second copy of the mathematics anywhere.

For event ``t_j = j T`` the parameter estimator runs on ``[t_j - tau, t_j)``::

    z_i(0) = x_i(t_j - tau)
    z_i(k) = zbar_i(k-1) - Q_i (L_i zbar_i(k-1) - w_i(t_j - tau))         k = 1..q
           = P_i zbar_i(k-1) + Q_i w_i(t_j - tau)                  (P_i = I - Q_i L_i)
    x_i(t_j) = e^{A tau} z_i(q)

where ``zbar_i(k-1)`` is the *average* of ``z_s(k-1)`` over ``s in N_i(tau_k)``, ``m_i(k)`` of
them (the paper's formula omits the ``1/m_i(k)``; its analysis uses it), and
``tau_k = t_j - (1 - (k-1)/q) tau``. Between events ``xdot_i = A x_i``.
"""

from __future__ import annotations

import numpy as np

from hobs.core.design import AgentDesign


def iteration_time(j: int, k: int, T: float, tau: float, q: int) -> float:
    """``tau_k`` of event ``j``: when iteration ``k`` (1..q) of its window takes place."""
    return j * T - (1.0 - (k - 1) / q) * tau


def observer_step(Phi: np.ndarray, Gamma: np.ndarray, w: np.ndarray, y: np.ndarray) -> np.ndarray:
    """One sample of the local observers: ``w_i(t + h) = Phi_i w_i(t) - Gamma_i y_i(t)``."""
    return (Phi @ w[..., None] - Gamma @ y[..., None])[..., 0]


def estimator_offset(Q: np.ndarray, w_window: np.ndarray) -> np.ndarray:
    """``Q_i w_i(t_j - tau)``: the constant term of every iteration of the window."""
    return (Q @ w_window[..., None])[..., 0]


def estimator_step(F: np.ndarray, Z: np.ndarray, P: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """One parameter-estimator iteration for the agents of ``F``'s rows.

    ``F`` (rows x senders) holds the averaging weights (row ``i`` is ``1/m_i(k)`` on
    ``N_i(tau_k)``), ``Z`` (senders x n) the ``z_s(k-1)``, ``P`` and ``offset`` the rows' ``P_i``
    and ``Q_i w_i(t_j - tau)``. Returns the rows' ``z_i(k)``.
    """
    zbar = F @ Z
    return (P @ zbar[..., None])[..., 0] + offset


def event_update(expA_tau: np.ndarray, Zq: np.ndarray) -> np.ndarray:
    """``x_i(t_j) = e^{A tau} z_i(q)``."""
    return Zq @ expA_tau.T


def propagator(A: np.ndarray, dt: float) -> np.ndarray:
    """``e^{A dt}`` (``hobs.core.linalg.expm``: numpy only, no scipy import in a running
    process)."""
    from hobs.core.linalg import expm

    return expm(A * dt)


def predict(expA: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``x_i(t + s) = e^{A s} x_i(t)``, given ``expA = e^{A s}``: the estimates between events."""
    return X @ expA.T


class AgentEstimator:
    """Agent ``i``'s private estimator ``E_i``, driven sample by sample and iteration by iteration.

    Per event ``j``: ``observe(y)`` for every sample; ``initial_z()`` any time after event
    ``j - 1`` (``z_i(0)`` depends only on ``x_i(t_{j-1})``, so it can be sent early);
    ``start_window(w)`` with ``w = w_i(t_j - tau)``; ``iterate(...)`` ``q`` times;
    ``close_window()`` at ``t_j``. The agent process and the per-agent reference loop run this.
    """

    def __init__(self, design: AgentDesign, expA_tau: np.ndarray, expA_rest: np.ndarray) -> None:
        self.design = design
        self._expA_tau = expA_tau
        self._expA_rest = expA_rest
        self._Phi = design.Phi[None]
        self._Gamma = design.Gamma[None]
        self._P = design.P[None]
        self.w = design.w0.copy()
        self.estimate = design.xhat0.copy()
        """``x_i`` at the last event (``x_i(0)`` before the first)."""
        self.z: np.ndarray | None = None
        self._offset: np.ndarray | None = None
        self._weights: dict[int, np.ndarray] = {}
        """The averaging row ``1/m_i(k)`` by ``m_i(k)``."""
        self._to_window = expA_rest
        """``e^{A (t_j - tau - s)}``, ``s`` the time of ``estimate``: ``e^{A (T - tau)}`` but after a join."""

    def join(self, to_window: np.ndarray) -> None:
        """Start afresh mid-run: ``x_i = xhat_i(0)`` and ``w_i = w_i(0)`` now, and
        ``to_window = e^{A (t_j - tau - now)}`` carries the estimate to the next window."""
        self.estimate = self.design.xhat0.copy()
        self.w = self.design.w0.copy()
        self._to_window = to_window

    def resume(self, to_window: np.ndarray, samples: int) -> None:
        """Go on mid-run from this estimator's own state after ``samples`` samples it did not
        receive: ``w_i`` is predicted over them (``e^{Abar_i h}`` each, as ``predict_sample``
        does one at a time) and ``to_window = e^{A (t_j - tau - s)}`` carries the estimate,
        ``s`` its time, to the next window."""
        step = self.design.Phi - self.design.Gamma @ self.design.Cbar
        self.w = np.linalg.matrix_power(step, samples) @ self.w
        self.z = None
        self._offset = None
        self._to_window = to_window

    def observe(self, y: np.ndarray) -> None:
        """Advance the local observer over one sample with measurement ``y_i``."""
        self.w = observer_step(self._Phi, self._Gamma, self.w[None], y[None])[0]

    def predict_sample(self) -> None:
        """Advance over a sample that never came: ``w_i <- e^{Abar_i h} w_i`` (no correction)."""
        self.observe(self.design.Cbar @ self.w)

    def initial_z(self) -> np.ndarray:
        """``z_i(0) = x_i(t_j - tau) = e^{A (T - tau)} x_i(t_{j-1})``."""
        return predict(self._to_window, self.estimate[None])[0]

    def start_window(self, w_window: np.ndarray) -> np.ndarray:
        """Open the window with ``w_i(t_j - tau)``; returns ``z_i(0)``."""
        self.z = self.initial_z()
        self._offset = estimator_offset(self.design.Q[None], w_window[None])
        return self.z

    def iterate(self, neighbor_z: np.ndarray) -> np.ndarray:
        """``z_i(k)`` from the ``z_s(k-1)`` of the neighbours in ``N_i(tau_k)`` (rows of ``neighbor_z``)."""
        count = neighbor_z.shape[0]
        weights = self._weights.get(count)
        if weights is None:
            weights = self._weights[count] = np.full((1, count), 1.0 / count)
        self.z = estimator_step(weights, neighbor_z, self._P, self._offset)[0]
        return self.z

    def close_window(self) -> np.ndarray:
        """At ``t_j``: ``x_i(t_j) = e^{A tau} z_i(q)``."""
        self.estimate = event_update(self._expA_tau, self.z[None])[0]
        self.z = None
        self._to_window = self._expA_rest
        return self.estimate
