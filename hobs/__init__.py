"""hobs: the hybrid distributed observer of Wang, Morse, Fullmer and Liu, as a runtime.

The paper: "A Hybrid Observer for a Distributed Linear System with a Changing
Neighbor Graph". ``hobs.core`` holds the mathematics (pure numpy), ``hobs.sim``
the exact reference simulator, ``hobs.report`` the run summary and figures and
``hobs.cli`` the ``hobs`` command.
"""

__version__ = "0.1.0"
