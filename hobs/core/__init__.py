"""The mathematics of the hybrid observer, pure numpy: no I/O, no clock, no networking.

- ``design``: from a config to every agent's matrices (``L_i, Abar_i, Cbar_i, K_i, ...``)
- ``estimator``: the update law, shared by the simulator and the agent processes
- ``theory``: the paper's constants and the certified contraction
- ``graph``: neighbour graphs and schedules; ``plant``: exact sampling; ``linalg``: helpers
"""
