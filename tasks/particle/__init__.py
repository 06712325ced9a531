"""Particle: a planar point mass that moves to a goal (a mocap body)."""
