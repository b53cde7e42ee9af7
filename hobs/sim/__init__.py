"""The exact reference simulator (vectorised) and the per-agent reference loop."""
