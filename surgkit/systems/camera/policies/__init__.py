"""Rule-based and learned ECM controllers (streaming Policies) of the camera system."""
