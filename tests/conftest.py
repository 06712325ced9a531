"""Shared fixtures: small inline task models."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np
import pytest

# Before anything starts gRPC in this process: its fork handlers can kill a child that
# subprocess forks while a channel or server is open (grpc/grpc#43055), and the tests fork
# ffmpeg and recede processes beside in-process servers (recede's own processes do the same:
# recede.client.channel.without_fork_handlers).
os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "false")

from recede.server.engine.planners import settings_by_prefix  # noqa: E402
from recede.server.engine.spec import load_mjcf, parse_task_spec
from recede.server.engine.task import Task

# A point mass with a mocap goal, userdata and sensors: small enough for exact comparisons.
POINT_XML = """
<mujoco model="point">
  <option timestep="0.01"><flag contact="disable"/></option>
  <size nuserdata="2"/>
  <worldbody>
    <body name="mass" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom type="sphere" size="0.02" mass="0.5"/>
    </body>
    <body name="goal" mocap="true" pos="0.2 0.1 0.1"><geom type="sphere" size="0.01"/></body>
  </worldbody>
  <actuator>
    <motor name="ux" joint="x" ctrlrange="-1 1"/>
    <motor name="uy" joint="y" ctrlrange="-2 2"/>
  </actuator>
  <custom>
    <numeric name="agent_horizon" data="0.5"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="8"/>
    <numeric name="sampling_spline_points" data="4"/>
    <numeric name="sampling_exploration" data="0.3"/>
    {custom}
  </custom>
  <sensor>
    <user name="Position" dim="2" user="0 10 0 100"/>
    <user name="Control" dim="2" user="0 0.1 0 1"/>
    {sensors}
    <framepos name="trace0" objtype="body" objname="mass"/>
    <framepos name="pos" objtype="body" objname="mass"/>
    <framepos name="goalpos" objtype="body" objname="goal"/>
    <velocimeter name="unused" site="s"/>
  </sensor>
  <keyframe><key name="home" qpos="0.05 -0.05"/></keyframe>
</mujoco>
"""


def point_xml(custom: str = "", sensors: str = "") -> str:
    """The point model with extra custom elements or cost-term sensors spliced in."""
    xml = POINT_XML.replace('<velocimeter name="unused" site="s"/>', "")
    return xml.replace("{custom}", custom).replace("{sensors}", sensors)


class PointTask(Task):
    """Position error to the goal (from sensors) and the control."""

    name = "point"

    def __init__(self, model, spec):
        super().__init__(model, spec)
        self._pos = self.sensor("pos")
        self._goal = self.mocap("goal")

    def residual(self, rollout, params):
        B, T = rollout.shape
        r = np.empty((B, T, 4))
        r[..., :2] = rollout.sensor(self._pos)[..., :2] - rollout.mocap_pos[..., self._goal, :2]
        r[..., 2:] = rollout.ctrl
        return r


def fd_gradient(f, x: np.ndarray, step: float) -> np.ndarray:
    """Central finite-difference gradient of a scalar function (the oracle for derivatives)."""
    g = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = step
        g[i] = (f(x + e) - f(x - e)) / (2 * step)
    return g


def make_task(xml: str, cls: type[Task] = PointTask) -> Task:
    """Compiles an XML string into a task of class ``cls``."""
    spec, model = load_mjcf(xml=xml)
    return cls(model, parse_task_spec(spec, model, settings_by_prefix()))


@pytest.fixture
def point_task() -> Task:
    """The point task."""
    return make_task(point_xml())


# -- waiting on a condition ----------------------------------------------------------------------


def wait_until(predicate: Callable[[], object], timeout: float, what: str,
               interval: float = 0.01) -> object:
    """Polls ``predicate`` until it returns something truthy, or fails the test at a deadline.

    Tests wait on a condition with a wall-clock deadline rather than a count of polls: how many
    polls a condition needs depends on the machine's speed, a deadline does not.

    Args:
        predicate: called repeatedly; its first truthy result is returned.
        timeout: seconds before giving up (generous: it guards against hangs, not speed).
        what: the awaited condition, for the failure message.
        interval: seconds between polls.

    Returns:
        The predicate's first truthy result.

    Raises:
        AssertionError: the deadline passed first (naming ``what`` and the last result).
    """
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what} "
                                 f"(last result: {value!r})")
        time.sleep(interval)


def pytest_configure(config):
    # MuJoCo's warnings into the log, as the server does, so test runs leave no MUJOCO_LOG.TXT.
    from recede.server.engine.mujoco_log import route_mujoco_warnings

    route_mujoco_warnings()


def policy_message(policy, iteration: int = 0, published: float = 0.0):
    """The ``recede.v1.Policy`` message of a policy, as the adapters send it (parsed back)."""
    from recede.protocol.messages import policy_bytes
    from recede.v1 import agent_pb2 as pb

    return pb.Policy.FromString(policy_bytes(policy, iteration, published))
