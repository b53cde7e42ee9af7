"""Run summaries and figures, shared by the simulator and the recorded swarm runs."""
