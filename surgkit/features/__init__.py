"""Feature extraction from episodes (per-arm gesture features, ...)."""
