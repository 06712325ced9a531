"""Swimmer: a six-link planar swimmer in a viscous fluid swims its nose to a target."""
