"""The plant process: the true system, sampled exactly, streaming every agent's measurements."""
