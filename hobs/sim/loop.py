"""The straightforward reference: one ``AgentEstimator`` per agent, one sample at a time.

This is the loop a user would write first, and it is exactly what each agent process
runs, fed sample by sample by the plant model the plant process steps
(``hobs.core.plant.Plant``). It serves as the baseline of the simulator benchmark and as a
cross-check of the vectorised simulator (both go through ``hobs.core.estimator``).
"""

from __future__ import annotations

import numpy as np

from hobs.core.design import Design
from hobs.core.estimator import AgentEstimator, iteration_time
from hobs.core.graph import neighbor_lists
from hobs.core.plant import Plant


def simulate_per_agent(
    design: Design, duration: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(event_t, event_x, event_xhat)`` of a run, computed agent by agent."""
    duration = design.duration if duration is None else duration
    total = round(duration / design.h)
    E, Wn = design.event_samples, design.window_samples
    agents = [AgentEstimator(a, design.expA_tau, design.expA_rest) for a in design.agents]
    outputs = np.cumsum([0] + [a.s_i for a in design.agents])
    columns = [slice(outputs[i], outputs[i + 1]) for i in range(design.m)]
    plant = Plant(design)
    ev_t, ev_x, ev_xhat = [], [], []
    for k in range(total):
        if k % E == E - Wn:
            j = k // E + 1
            for est in agents:
                est.start_window(est.w)
            for it in range(1, design.q + 1):
                t = iteration_time(j, it, design.T, design.tau, design.q)
                lists = neighbor_lists(design.graph.at(t))
                previous = np.stack([est.z for est in agents])
                for i, est in enumerate(agents):
                    est.iterate(previous[np.array(lists[i]) - 1])
        if k % E == 0 and k > 0:
            for est in agents:
                est.close_window()
            ev_t.append(k * design.h)
            ev_x.append(plant.x.copy())
            ev_xhat.append(np.stack([est.estimate for est in agents]))
        _, ys = plant.advance(1)  # y(t_k), and the plant goes on to x(t_{k+1})
        for est, rows in zip(agents, columns, strict=True):
            est.observe(ys[0, rows])
    x = plant.x
    if total % E == 0 and total > 0:
        for est in agents:
            est.close_window()
        ev_t.append(total * design.h)
        ev_x.append(x.copy())
        ev_xhat.append(np.stack([est.estimate for est in agents]))
    n, m = design.n, design.m
    return (
        np.array(ev_t),
        np.array(ev_x).reshape(-1, n),
        np.array(ev_xhat).reshape(-1, m, n),
    )
