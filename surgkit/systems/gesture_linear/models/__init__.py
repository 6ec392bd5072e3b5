"""The gesture_linear model."""
