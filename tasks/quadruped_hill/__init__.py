"""Quadruped hill: a 12-actuator quadruped walks over hills through a sequence of waypoints."""
