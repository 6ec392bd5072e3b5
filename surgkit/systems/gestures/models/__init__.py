"""The gesture system's networks."""
