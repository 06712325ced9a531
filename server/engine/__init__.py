"""The planning engine: everything that plans, and nothing that talks to a network.

``spec``, ``settings`` and ``parameters`` read a task's MJCF into frozen configuration; ``task``
and ``registry`` hold and find tasks; ``rollout``, ``cost``, ``norms``, ``derivatives``,
``riccati``, ``tangent`` and ``spline`` are the numerics (quaternions are
:mod:`recede.protocol.quat`, shared with clients); ``planners`` the planner
family; ``agent`` the in-process agent (a task, a planner and a plant state) that both network
adapters sit on. Nothing here imports gRPC, Zenoh, protobuf or another ``recede.server``
subpackage.
"""
