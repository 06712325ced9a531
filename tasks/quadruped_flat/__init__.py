"""Quadruped flat: a 12-actuator quadruped walks to a goal that moves around a loop."""
