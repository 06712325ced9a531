"""Humanoid walk: a 21-joint 3D humanoid walks at a commanded speed and heading."""
