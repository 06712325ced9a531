"""Panda: a 7-DoF arm with a gripper brings a box to a goal pose."""
