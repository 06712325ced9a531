"""Quadrotor: fly through a sequence of goal poses."""
