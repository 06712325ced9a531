"""The browser viewer: any agent on a server, drawn and steered through the public API only.

A :class:`Viewer` is a client like any other. It reads the agent's model once (``GetModel``),
then follows the agent's Zenoh streams: ``state`` moves the bodies, ``traces`` draws the plans
(the best trajectory's trace paths bright, the candidates' faint), ``costs``, ``action`` and
``stats`` feed the charts. Its controls call the gRPC API (``SetCostWeights``,
``SetTaskParameters``, ``SetMode``, ``SetPlanner``, ``Start/StopPlanning``, ``Reset``, and
``Update`` for mocap goals dragged with a gizmo). Changes made by other clients show up: weights
from the ``costs`` stream, parameters, mode and planner from a once-a-second read.

Frames are drawn by one thread, at most ``fps`` a second, each from the newest state: states
that arrive in between are skipped, so a page never falls behind a fast agent. Agents come and
go through their liveliness tokens (the selector follows them).
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from recede.client.agent import AgentError, RemoteAgent
from recede.client.channel import open_channel
from recede.client.stream import Received, Streams, decode
from recede.client.viewer.page import Page
from recede.client.viewer.scene import Kinematics, extent, geom_meshes
from recede.protocol.streams import ROOT, agent_of
from recede.protocol.zenoh_config import reachable_endpoint
from recede.v1 import agent_pb2 as pb
from recede.v1 import agent_pb2_grpc

#: Seconds of history the charts show.
PLOT_SECONDS = 10.0
#: Candidate paths drawn per plan at most (the rest are skipped: they only add haze).
MAX_CANDIDATES = 32
#: Line segments of candidate paths drawn per plan at most: fewer candidates for tasks with many
#: trace sensors or knots. A quadruped's 32 x 5 paths (5600 segments, 15 times a second) took a
#: browser drawing in software longer than they took to arrive, and the drawn plan fell behind.
MAX_CANDIDATE_SEGMENTS = 1024
# How often the slower parts of the page refresh (s): plans, charts, controls read over gRPC.
_TRACES_PERIOD = 1 / 15
_PLOTS_PERIOD = 0.25
_SYNC_PERIOD = 1.0
# A control a person just moved is not overwritten by the server's older value for this long
# (s): the streamed weights lag a change by an iteration or two.
_HOLD = 1.5
# A bounded integer setting with at most this many steps is a slider (more: a number box).
_SLIDER_MAX_STEPS = 512
_NO_AGENT = "(no agent)"
_BEST_RGB = (255, 96, 0)
_CANDIDATE_RGB = (150, 175, 215)


class ViewerError(RuntimeError):
    """The viewer cannot follow that server (unreachable, or it does not stream)."""


@dataclass
class Counters:
    """What the viewer has done, for tests and benchmarks.

    Attributes:
        states: state samples received.
        frames: frames drawn (at most ``fps`` a second, each from the newest state).
        traces: plans drawn.
        plots: chart refreshes.
    """

    states: int = 0
    frames: int = 0
    traces: int = 0
    plots: int = 0


def server_endpoint(info: pb.GetServerInfoResponse, grpc_address: str) -> str:
    """The server's first Zenoh listener, a wildcard host replaced by the gRPC one.

    Raises:
        ViewerError: the server does not stream, or listens on no Zenoh endpoint.
    """
    if not info.streaming:
        raise ViewerError(f"the server at {grpc_address} does not stream (--no-zenoh); the "
                          "viewer follows agents through their Zenoh streams")
    if not info.zenoh_listen:
        raise ViewerError(f"the server at {grpc_address} listens on no Zenoh endpoint; pass "
                          "--connect ENDPOINT (its router) or --zenoh-config FILE")
    return reachable_endpoint(info.zenoh_listen[0], grpc_address)


class _History:
    """Samples of a few series against wall time, the last :data:`PLOT_SECONDS` s."""

    def __init__(self, width: int):
        self.width = width
        self._rows: collections.deque = collections.deque(maxlen=4096)
        self._lock = threading.Lock()

    def add(self, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=float).ravel()
        if len(values) == self.width:
            with self._lock:
                self._rows.append((time.monotonic(), values))

    def window(self, now: float, points: int = 300) -> tuple[np.ndarray, list[np.ndarray]]:
        """``(t - now (N,) s, one (N,) array per series)``, at most ``points`` samples."""
        with self._lock:
            rows = [r for r in self._rows if r[0] >= now - PLOT_SECONDS]
        if not rows:
            return np.zeros(1), [np.full(1, np.nan) for _ in range(self.width)]
        rows = rows[::max(1, len(rows) // points)]
        t = np.array([r[0] for r in rows]) - now
        values = np.array([r[1] for r in rows])
        return t, [values[:, i] for i in range(self.width)]


class _Slot:
    """The newest value and whether it is new since it was last taken."""

    def __init__(self) -> None:
        self._value = None
        self._fresh = False
        self._lock = threading.Lock()

    def put(self, value: object) -> None:
        with self._lock:
            self._value, self._fresh = value, True

    def take(self) -> object | None:
        """The value if it is new, else None."""
        with self._lock:
            if not self._fresh:
                return None
            self._fresh = False
            return self._value


class AgentView:
    """One agent on the page: its scene, charts and controls, and its stream subscriptions.

    Args:
        viewer: the viewer (page, streams, server address and credentials).
        agent_id: the agent to show.
    """

    def __init__(self, viewer: Viewer, agent_id: str):
        self.viewer = viewer
        self.agent_id = agent_id
        self.client = RemoteAgent(agent_id=agent_id, server_address=viewer.server_address,
                            **viewer.security)
        try:
            self.model = self.client.get_model()
        except BaseException:
            self.client.close()
            raise
        self.description = self.client.description
        self._kinematics = Kinematics(self.model)
        self._nodes: list = []  # scene nodes and GUI containers, removed on close
        self._state = _Slot()
        self._traces = _Slot()
        self._weights = _Slot()
        self._changed: dict[str, float] = {}  # control key -> when a person last changed it
        self._last_sync = self._last_traces = self._last_plots = 0.0
        self._sent: dict[int, np.ndarray] = {}  # body -> the pose last sent (7,)
        self.time = 0.0
        self.iterations_per_second = 0.0
        terms = [t.name for t in self.description.cost_terms]
        self._cost = _History(1 + len(terms))
        self._action = _History(self.description.model.nu)
        self._planner = _History(2)
        self._build_scene()
        self._build_controls(terms)
        streams, key = viewer.streams, agent_id
        self._subscriptions = [
            streams.subscribe(key, "state", callback=self._on_state),
            streams.subscribe(key, "costs", callback=self._on_costs),
            streams.subscribe(key, "action",
                              callback=lambda r: self._action.add(r.message.action)),
            streams.subscribe(key, "stats", callback=self._on_stats),
        ]
        # Plans arrive with every iteration (hundreds a second) but are drawn 15 times a second:
        # their bytes are kept and only the one drawn is decoded.
        self._raw_traces = streams.session.declare_subscriber(
            streams.key(key, "traces"), lambda sample: self._traces.put(sample.payload.to_bytes()))
        with contextlib.suppress(AgentError):  # show the state now, not at the next change
            s = self.client.get_state()
            self._state.put(s)

    # -- stream callbacks (Zenoh threads: store and return) --------------------------------------

    def _on_state(self, received: Received) -> None:
        self._state.put(received.message)
        self.viewer.counters.states += 1
        self.viewer.wake()

    def _on_costs(self, received: Received) -> None:
        costs = received.message
        weighted = costs.weights * (costs.term_values[0] if len(costs.term_values) else 0.0)
        self._cost.add(np.concatenate([[costs.total], np.atleast_1d(weighted)]))
        self._weights.put(dict(zip(costs.terms, costs.weights.tolist())))

    def _on_stats(self, received: Received) -> None:
        stats = received.message
        self.iterations_per_second = stats.iterations_per_second
        self._planner.add([stats.iterations_per_second, 1e3 * stats.iteration_seconds])

    # -- scene -----------------------------------------------------------------------------------

    def _build_scene(self) -> None:
        page, model = self.viewer.page, self.model
        centre, size = extent(model)
        root = f"/agent/{self.agent_id}"
        self._root = page.frame(root)
        self._nodes.append(self._root)
        has_plane = any(int(t) == 0 for t in model.geom_type)
        page.floor(f"{root}/floor", size=max(4.0, 4 * size), z=0.002 if has_plane else 0.0)
        positions, quats = self._kinematics.bodies(None)
        self._bodies = {}
        for b in range(model.nbody):
            self._bodies[b] = page.frame(f"{root}/b{b}", positions[b], quats[b])
        for g in geom_meshes(model):
            page.mesh(f"{root}/b{g.body}/g{g.geom}", g.vertices, g.faces, g.rgba,
                      position=g.position, wxyz=g.wxyz, flat=g.flat,
                      double_sided=g.double_sided)
        self._add_lights(root)
        page.frame(f"{root}/plan")
        self._best = page.lines(f"{root}/plan/best", _BEST_RGB, thickness=3.0)
        self._candidates = page.lines(f"{root}/plan/candidates", _CANDIDATE_RGB, thickness=1.0)
        self._gizmos = {}
        mocap_bodies = list(self.description.model.mocap_bodies)
        for i, name in enumerate(mocap_bodies):
            body = int(np.flatnonzero(model.body_mocapid == i)[0])
            self._gizmos[i] = (name, page.gizmo(
                f"/gizmo/{self.agent_id}/{i}", scale=max(0.15 * size, 0.05),
                on_move=self._mover(name), position=positions[body], wxyz=quats[body]))
            self._nodes.append(self._gizmos[i][1])
        eye = centre + size * np.array([1.5, -3.5, 2.2])  # from the front left, above
        # MuJoCo's own free camera's field of view (45 degrees by default): viser's default of
        # 75 degrees made a quadruped a speck and its plan invisible.
        page.camera(eye, centre, np.deg2rad(model.vis.global_.fovy))
        # A free-floating robot walks out of any fixed view: the camera follows its first
        # free body (the root of a legged robot, a drone) on the ground plane.
        free = [int(model.jnt_bodyid[j]) for j in range(model.njnt)
                if model.jnt_type[j] == 0]  # mjJNT_FREE
        self._followed = free[0] if free else None

    def _add_lights(self, root: str) -> None:
        import mujoco

        model = self.model
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        kinds = getattr(model, "light_type", None)
        for i in range(model.nlight):
            if kinds is not None:
                directional = int(kinds[i]) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
            else:  # MuJoCo before light_type
                directional = bool(model.light_directional[i])
            position = data.light_xpos[i] - (5.0 * data.light_xdir[i] if directional else 0.0)
            self.viewer.page.light(f"{root}/light{i}", position, directional, intensity=0.6)

    def _mover(self, name: str) -> Callable[[np.ndarray, np.ndarray], None]:
        def move(position: np.ndarray, wxyz: np.ndarray) -> None:
            self._changed[f"mocap:{name}"] = time.monotonic()
            self._guard(lambda: self.client.update(
                mocap={name: (position.tolist(), wxyz.tolist())}))

        return move

    def draw(self, now: float) -> bool:
        """Draws what is new; True if a frame (new body poses) was drawn."""
        page = self.viewer.page
        drew = False
        state = self._state.take()
        if state is not None:
            self.time = float(state.time)
            positions, quats = self._kinematics.bodies(state.qpos, state.mocap_pos,
                                                       state.mocap_quat)
            # Not in one atomic group: a page that draws slower than the groups arrive (software
            # WebGL on a busy machine) applied them one per frame and fell seconds behind the
            # plan's traces; loose updates are applied as they come, at worst a frame apart.
            for b, node in self._bodies.items():
                pose = np.concatenate([positions[b], quats[b]])
                last = self._sent.get(b)
                if last is None or np.max(np.abs(last - pose)) > 1e-6:
                    node.pose(positions[b], quats[b])
                    self._sent[b] = pose
            held = now - _HOLD
            for i, (name, gizmo) in self._gizmos.items():
                if self._changed.get(f"mocap:{name}", 0.0) < held and i < len(state.mocap_pos):
                    gizmo.pose(state.mocap_pos[i], state.mocap_quat[i])
            drew = True
        if now - self._last_traces >= _TRACES_PERIOD:
            if self._followed is not None and self._follow.value:
                page.follow(self._bodies[self._followed].position)
            raw = self._traces.take()
            if raw is not None:
                self._last_traces = now
                self._draw_traces(decode("traces", raw))
        if now - self._last_plots >= _PLOTS_PERIOD:
            self._last_plots = now
            self._draw_plots(now)
        weights = self._weights.take()
        if weights is not None:
            self._show_weights(weights, now)
        if now - self._last_sync >= _SYNC_PERIOD:
            self._last_sync = now
            self._sync(now)
        return drew

    def _draw_traces(self, traces) -> None:
        def segments(paths: np.ndarray) -> np.ndarray:  # (P, T, 3) -> (P (T - 1), 2, 3)
            if paths.ndim != 3 or paths.shape[1] < 2:
                return np.zeros((0, 2, 3))
            return np.stack([paths[:, :-1], paths[:, 1:]], axis=2).reshape(-1, 2, 3)

        best = np.asarray(traces.best)
        candidates = np.asarray(traces.candidates)
        self._best.set(segments(best.transpose(1, 0, 2)) if best.ndim == 3
                       else np.zeros((0, 2, 3)))
        if candidates.ndim == 4 and len(candidates):
            per_candidate = max(1, (candidates.shape[1] - 1) * candidates.shape[2])
            most = max(1, min(MAX_CANDIDATES, MAX_CANDIDATE_SEGMENTS // per_candidate))
            step = max(1, len(candidates) // most)
            chosen = candidates[::step][:most]
            self._candidates.set(segments(chosen.transpose(0, 2, 1, 3).reshape(
                -1, chosen.shape[1], 3)))
        else:
            self._candidates.set(np.zeros((0, 2, 3)))
        self.viewer.counters.traces += 1

    def _draw_plots(self, now: float) -> None:
        for plot, history in ((self._cost_plot, self._cost), (self._action_plot, self._action),
                              (self._rate_plot, self._planner)):
            if plot is not None:
                t, ys = history.window(now)
                plot.set(t, ys)
        self.viewer.counters.plots += 1
        d = self.description
        self._header.set(
            f"**{d.task_id}** `{self.agent_id}`  \n"
            f"t = {self.time:.2f} s, {self.iterations_per_second:.0f} iterations/s")

    # -- controls --------------------------------------------------------------------------------

    def _guard(self, call: Callable[[], object]) -> None:
        """Runs a control's RPC; a refusal becomes a toast, not a dead callback thread."""
        try:
            call()
        except AgentError as e:
            self.viewer.page.notify("recede", f"{e.code.name}: {e.details}")

    def _changing(self, key: str, call: Callable[[], object]) -> None:
        self._changed[key] = time.monotonic()
        self._guard(call)

    def _build_controls(self, terms: list[str]) -> None:
        page, d, client = self.viewer.page, self.description, self.client
        with page.folder(f"Agent: {d.task_id}") as folder:
            self._nodes.append(folder)
            self._header = page.markdown(f"**{d.task_id}** `{self.agent_id}`")
            self._planning = page.checkbox(
                "plan in background", False,
                lambda on: self._changing("planning", client.start_planning if on
                                          else client.stop_planning))
            planners = list(self.viewer.planner_settings) or [d.planner]
            self._planner_choice = page.dropdown(
                "planner", planners, d.planner,
                lambda name: self._changing("planner", lambda: client.set_planner(name)))
            self._mode = None
            if len(d.modes) > 1:
                self._mode = page.dropdown(
                    "mode", list(d.modes), None,
                    lambda mode: self._changing("mode", lambda: client.set_mode(mode)))
            page.button("reset", lambda: self._guard(client.reset))
            self._follow = page.checkbox("camera follows", self._followed is not None,
                                         lambda on: None)
        self._weight_sliders = {}
        with page.folder("Cost weights") as folder:
            self._nodes.append(folder)
            for t in d.cost_terms:
                lower, upper = t.weight_lower, t.weight_upper
                if not upper > lower:
                    lower, upper = 0.0, max(1.0, 2 * t.weight)
                self._weight_sliders[t.name] = page.slider(
                    t.name, lower, upper, t.weight, self._weight_setter(t.name))
        self._parameters = {}
        if d.parameters:
            with page.folder("Task parameters") as folder:
                self._nodes.append(folder)
                for p in d.parameters:
                    self._parameters[p.name] = self._parameter_control(p)
        with page.folder("Plots") as folder:
            self._nodes.append(folder)
            self._cost_plot = page.plot("cost (total, weighted terms)",
                                        ["total", *terms], PLOT_SECONDS)
            self._action_plot = None
            if d.model.nu:
                names = list(d.model.actuators) or [f"u{i}" for i in range(d.model.nu)]
                self._action_plot = page.plot("actions", names, PLOT_SECONDS)
            self._rate_plot = page.plot("planner (iterations/s, ms/iteration)",
                                        ["iterations/s", "ms/iteration"], PLOT_SECONDS)
        self._settings_folder = None
        self._build_settings(d.planner)

    def _build_settings(self, planner: str) -> None:
        """The planner's settings panel: one control per setting, as ListPlanners declares it.

        A choice is a dropdown, a switch a checkbox, a bounded integer a slider, anything else
        a number; a setting of several values shows its first. A change sends every setting of
        the panel (SetPlanner starts the plan over from the task's settings otherwise).
        """
        page = self.viewer.page
        if self._settings_folder is not None:
            with contextlib.suppress(Exception):  # already gone with the page
                self._settings_folder.remove()
            self._nodes.remove(self._settings_folder)
        self._settings_planner = planner
        infos = [s for s in self.viewer.planner_settings.get(planner, ()) if s.min_values == 1]
        try:
            current = self.client.get_planner_settings()["settings"]
        except AgentError:
            current = {}
        self._setting_values = {
            s.name: float((current.get(s.name) or tuple(s.default) or (0.0,))[0]) for s in infos}
        with page.folder(f"Planner settings: {planner}", expanded=False) as folder:
            self._settings_folder = folder
            self._nodes.append(folder)
            for info in infos:
                self._setting_control(planner, info, self._setting_values[info.name])

    def _setting_control(self, planner: str, info: pb.SettingInfo, value: float):
        page = self.viewer.page

        def send(new: float) -> None:
            self._setting_values[info.name] = new
            settings = dict(self._setting_values)
            self._changing(f"setting:{info.name}",
                           lambda: self.client.set_planner(planner, **settings))

        if info.choices:
            names = {c.name: c.value for c in info.choices}
            shown = next((c.name for c in info.choices if c.value == int(value)), None)
            return page.dropdown(info.name, list(names), shown, lambda n: send(float(names[n])))
        if info.kind == "bool":
            return page.checkbox(info.name, bool(value), lambda on: send(1.0 if on else 0.0))
        if (info.kind == "int" and info.HasField("lower") and info.HasField("upper")
                and info.upper - info.lower <= _SLIDER_MAX_STEPS):
            return page.slider(info.name, info.lower, info.upper, value,
                               lambda v: send(float(round(v))), step=1.0)
        return page.number(info.name, value, lambda v: send(float(v)))

    def _weight_setter(self, name: str) -> Callable[[float], None]:
        def set_weight(value: float) -> None:
            self._changing(f"weight:{name}",
                           lambda: self.client.set_cost_weights({name: float(value)}))

        return set_weight

    def _parameter_control(self, p: pb.ParameterInfo):
        page = self.viewer.page

        def setter(value: float | str) -> None:
            self._changing(f"parameter:{p.name}",
                           lambda: self.client.set_task_parameter(p.name, value))

        if p.options:
            return page.dropdown(p.name, list(p.options), p.options[p.option_index], setter)
        if np.isfinite(p.lower) and np.isfinite(p.upper) and p.upper > p.lower:
            return page.slider(p.name, p.lower, p.upper, p.value, lambda v: setter(float(v)))
        return page.number(p.name, p.value, lambda v: setter(float(v)))

    def _show_weights(self, weights: dict[str, float], now: float) -> None:
        for name, value in weights.items():
            slider = self._weight_sliders.get(name)
            if slider is not None and self._changed.get(f"weight:{name}", 0.0) < now - _HOLD:
                slider.set(float(value))

    def _sync(self, now: float) -> None:
        """Reads what no stream carries (parameters, mode, planner), to show others' changes."""
        held = now - _HOLD

        def fresh(key: str) -> bool:
            return self._changed.get(key, 0.0) < held

        try:
            info = next((a for a in self.viewer.list_agents() if a.agent_id == self.agent_id),
                        None)
            parameters = self.client.get_task_parameters() if self._parameters else {}
            mode = self.client.get_mode() if self._mode is not None else None
        except AgentError:
            return  # the agent is closing: its liveliness token will say so
        if info is not None:
            if fresh("planner"):
                self._planner_choice.set(info.planner)
                if info.planner != self._settings_planner:  # switched here or elsewhere
                    self._build_settings(info.planner)
            if fresh("planning"):
                self._planning.set(bool(info.planning))
        if mode is not None and fresh("mode"):
            self._mode.set(mode)
        for name, value in parameters.items():
            control = self._parameters.get(name)
            if control is not None and fresh(f"parameter:{name}"):
                control.set(value if isinstance(value, str) else float(value))

    def close(self) -> None:
        """Unsubscribes, removes the agent's nodes and controls, and detaches its client."""
        for sub in self._subscriptions:
            sub.close()
        self._raw_traces.undeclare()
        for node in reversed(self._nodes):
            with contextlib.suppress(Exception):  # already gone with the page
                node.remove()
        self.client.close()


class Viewer:
    """A web page showing the agents of one server (see the module's docstring).

    Args:
        server_address: ``host:port`` of the server's gRPC API.
        agent_id: the agent to show first (default: the first one alive, or the first to appear).
        connect: the server's (or a router's) Zenoh endpoint (default: the server's own).
        zenoh_config: a Zenoh JSON5 config instead of ``connect``.
        host: address the page binds (loopback by default).
        port: its port (0: a free one).
        fps: frames a second at most.
        security: ``RemoteAgent`` keywords for the gRPC connection (``token``,
            ``root_certificates``, ``tls``, ``private_key``, ``certificate_chain``).
        zenoh_security: ``Streams`` keywords for a secured Zenoh router (``tls_ca``, ``user``,
            ``password``).

    Raises:
        ViewerError: the server cannot be reached or does not stream.
    """

    def __init__(self, server_address: str, *, agent_id: str | None = None,
                 connect: str | None = None, zenoh_config: str | None = None,
                 host: str = "127.0.0.1", port: int = 8080, fps: float = 60.0,
                 security: dict | None = None, zenoh_security: dict | None = None):
        self.server_address = server_address
        self.security = {k: v for k, v in (security or {}).items() if v is not None}
        self.counters = Counters()
        self._period = 1.0 / max(float(fps), 1.0)
        self._channel = open_channel(server_address, **self.security)
        self._stub = agent_pb2_grpc.AgentStub(self._channel)
        try:
            info = self._stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=5.0)
            listed = self._stub.ListPlanners(pb.ListPlannersRequest(), timeout=5.0).planners
            #: Each planner (in the server's order) with its settings as the server declares
            #: them (kind, bounds, choices).
            self.planner_settings = {p.name: list(p.settings) for p in listed}
        except Exception as e:  # grpc.RpcError: unreachable, refused token, TLS mismatch
            self._channel.close()
            details = e.details() if hasattr(e, "details") else str(e)
            raise ViewerError(f"no recede server answered at {server_address}: {details}") \
                from None
        self.server_id = info.server_id
        if connect is None and zenoh_config is None:
            connect = server_endpoint(info, server_address)
        self.streams = Streams(connect, config_file=zenoh_config, server=self.server_id,
                               **{k: v for k, v in (zenoh_security or {}).items() if v})
        self.page = Page(host, port, title="recede")
        self._wanted = agent_id
        self._alive: set[str] = set()
        self._pending: str | None = None
        self._view: AgentView | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._options_changed = True  # the selector's options need redrawing
        with self.page.folder("Server"):
            self.page.markdown(f"server `{self.server_id}` at `{server_address}`")
            self._selector = self.page.dropdown("agent", [_NO_AGENT], _NO_AGENT, self.select)
        self._liveliness = self.streams.session.liveliness().declare_subscriber(
            f"{ROOT}/{self.server_id}/*", self._on_liveliness, history=True)
        self._thread = threading.Thread(target=self._run, name="recede-viewer", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The page's address."""
        return self.page.url

    @property
    def agent_id(self) -> str | None:
        """The agent shown (None: none yet)."""
        view = self._view
        return view.agent_id if view is not None else None

    @property
    def agents(self) -> list[str]:
        """The agents the selector offers (alive now, by liveliness)."""
        with self._lock:
            return sorted(self._alive)

    def list_agents(self) -> list[pb.AgentInfo]:
        """The server's agents (``ListAgents``)."""
        try:
            return list(self._stub.ListAgents(pb.ListAgentsRequest(), timeout=5.0).agents)
        except Exception as e:  # grpc.RpcError
            raise AgentError(e.code(), e.details()) from None

    def select(self, agent_id: str) -> None:
        """Shows ``agent_id`` (from the next frame on)."""
        if agent_id and agent_id != _NO_AGENT:
            with self._lock:
                self._pending = agent_id
            self.wake()

    def wake(self) -> None:
        """Asks the drawing thread for a frame (a new state arrived)."""
        self._wake.set()

    def _on_liveliness(self, sample) -> None:
        import zenoh

        try:
            agent = agent_of(str(sample.key_expr))[1]
        except ValueError:  # the server's own token, recede/<server>
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(agent)
                if self._view is None and self._pending is None and (
                        self._wanted in (None, agent)):
                    self._pending = agent
            else:
                self._alive.discard(agent)
                if self._view is not None and self._view.agent_id == agent:
                    self._pending = next(iter(sorted(self._alive)), "")
            self._options_changed = True
        self.wake()

    def _run(self) -> None:
        next_frame = time.monotonic()
        while not self._stop.is_set():
            self._wake.wait(timeout=0.1)
            self._wake.clear()
            now = time.monotonic()
            if now < next_frame:  # too soon for a frame: later states replace this one
                self._stop.wait(next_frame - now)
                now = time.monotonic()
            try:
                self._step(now)
            except Exception as e:  # keep drawing: one bad sample must not end the page
                with contextlib.suppress(Exception):
                    self.page.notify("recede viewer", f"{type(e).__name__}: {e}")
            next_frame = now + self._period

    def _step(self, now: float) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
            options = sorted(self._alive)
            changed, self._options_changed = self._options_changed, False
        if changed:
            self._selector.options(options or [_NO_AGENT])
        if pending is not None:
            self._switch(pending or None)
        view = self._view
        if view is not None and view.draw(now):
            self.counters.frames += 1

    def _switch(self, agent_id: str | None) -> None:
        if self._view is not None and self._view.agent_id == agent_id:
            return
        if self._view is not None:
            self._view.close()
            self._view = None
        if agent_id is None:
            self._selector.set(_NO_AGENT)
            return
        try:
            self._view = AgentView(self, agent_id)
        except AgentError as e:  # closed between its token and our first call
            self.page.notify("recede viewer", f"{agent_id}: {e.code.name}: {e.details}")
            return
        self._selector.set(agent_id)

    def close(self) -> None:
        """Stops drawing, closes the page, the streams and the connection."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)
        if self._view is not None:
            self._view.close()
            self._view = None
        self._liveliness.undeclare()
        self.page.close()
        self.streams.close()
        self._channel.close()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
