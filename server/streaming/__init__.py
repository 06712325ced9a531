"""The Zenoh adapter.

Every agent's streams (state, action, plan, traces, costs, stats, status) and its state input, as
a listener on engine agents.

``server`` holds the per-agent publishers and the input subscriber, ``payloads`` the serialised
stream messages.
"""
