"""The camera system's networks: the dense net and the GRU (seed 000 §3.4)."""
