"""Humanoid stand: a 21-joint 3D humanoid holds itself upright."""
