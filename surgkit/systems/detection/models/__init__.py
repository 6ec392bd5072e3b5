"""The detection system's networks: seed 004's Faster R-CNN, small enough for 128 px on a CPU."""
