"""Acrobot: a two-link pendulum, actuated at the elbow only, swings its tip up to a goal."""
