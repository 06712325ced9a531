"""Videos of closed-loop runs: the plant rendered offscreen, with the plan's trace paths drawn.

``recede demo TASK --video FILE.mp4`` records one frame every ``1 / fps`` seconds of simulated
time, so the video plays at real-time speed whatever the machine's speed:
:func:`frame_count` frames for a run of ``duration`` seconds. Each frame shows the plant's state
at that instant (goals included: the mocap bodies come with the state), seen by
:func:`default_camera` (the model framed, following its free-floating body if it has one), and
the latest plan's trace paths (the task's ``trace*`` sensors along the best trajectory) drawn as
coloured lines.

Rendering is MuJoCo's own OpenGL renderer without a window, on an EGL context (Mesa's or a GPU
driver's), or on OSMesa where there is no EGL (:func:`gl_backend`). The context is created here,
not by :class:`mujoco.Renderer`: that class takes its backend from ``MUJOCO_GL`` as it was when
``mujoco`` was first imported (GLFW, which needs a display, when unset), and recede has imported
mujoco long before a demo asks for a video. :class:`SceneRenderer` makes the same calls as
:class:`mujoco.Renderer` (``mjv_updateScene``, ``mjr_render``, ``mjr_readPixels``) on a context
of the chosen backend.

Encoding is ffmpeg's, through imageio with imageio-ffmpeg (whose wheel carries an ffmpeg binary):
``pip install 'recede[video]'``. Both are imported only when a video is asked for, so the core
install stays lean.
"""

from __future__ import annotations

import copy
import ctypes.util
import importlib
import math
import os
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from recede.protocol.state import State

# Frames per second of simulated time: a smooth video at a size ffmpeg's defaults handle well.
DEFAULT_FPS = 30
# 640 x 480 is MuJoCo's default offscreen buffer, and a multiple of ffmpeg's 16-pixel blocks.
DEFAULT_WIDTH, DEFAULT_HEIGHT = 640, 480
# Trace colours (RGBA), one per trace sensor in order, cycled: bright against MuJoCo's skybox.
TRACE_COLOURS = ((1.0, 0.1, 0.9, 1.0), (0.1, 0.9, 1.0, 1.0), (1.0, 0.85, 0.1, 1.0),
                 (0.3, 1.0, 0.3, 1.0))
# Trace line width (pixels).
TRACE_WIDTH = 3.0
_BACKENDS = ("egl", "osmesa", "glfw")
_INSTALL_HINT = "pip install 'recede[video]'"


class VideoError(RuntimeError):
    """A video cannot be made: no offscreen OpenGL, or imageio / imageio-ffmpeg missing."""


def gl_backend() -> str:
    """The OpenGL backend offscreen rendering uses: ``"egl"``, ``"osmesa"`` (or ``"glfw"``).

    ``MUJOCO_GL`` wins when it names one of these (``glfw`` needs a display). Otherwise EGL when
    its library is on the system, else OSMesa. The choice is made before any OpenGL binding is
    loaded, because PyOpenGL fixes its platform when it is first imported.

    Raises:
        VideoError: neither EGL nor OSMesa is installed, or ``MUJOCO_GL`` names an unusable
            backend.
    """
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested in _BACKENDS:
        return requested
    if requested not in ("", "enable", "enabled", "on", "true", "1"):
        raise VideoError(f"MUJOCO_GL={requested!r} cannot render offscreen; use egl or osmesa")
    # PyOpenGL, once imported, keeps the platform it started with: follow it.
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    if platform in ("egl", "osmesa"):
        return platform
    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(library):
            return backend
    raise VideoError("offscreen rendering needs EGL or OSMesa, and neither is installed "
                     "(Debian: apt-get install libegl1 libgl1-mesa-dri, or libosmesa6)")


def _gl_context(backend: str, width: int, height: int) -> Any:
    """A current OpenGL context of ``backend`` (``mujoco.egl``'s, ``mujoco.osmesa``'s, ...)."""
    try:
        module = importlib.import_module(f"mujoco.{backend}")
        context = module.GLContext(width, height)
        context.make_current()
    except Exception as e:  # each backend fails in its own way (ImportError, RuntimeError, ...)
        other = "MUJOCO_GL=osmesa (apt-get install libosmesa6)" if backend != "osmesa" else (
            "MUJOCO_GL=egl (apt-get install libegl1 libgl1-mesa-dri)")
        raise VideoError(f"cannot create an offscreen OpenGL context with {backend}: {e}; "
                         f"try {other}") from e
    return context


# Geom groups MuJoCo shows by default (mjvOption's geomgroup): the ones a frame must hold.
_VISIBLE_GROUPS = 3
# A followed body's view spans 1.5 times its own size, and at least this radius (m), so goals
# and terrain near a small robot (a quadrotor) stay in the picture.
_FOLLOW_MARGIN, _FOLLOW_MIN_RADIUS = 1.5, 0.5


def _subtree(model: mujoco.MjModel, body: int) -> np.ndarray:
    """``(nbody,)`` bool: the bodies in ``body``'s subtree (itself included)."""
    inside = np.zeros(model.nbody, dtype=bool)
    inside[body] = True
    for b in range(body + 1, model.nbody):  # a parent's id is always below its children's
        inside[b] = inside[model.body_parentid[b]]
    return inside


def _actuated_bodies(model: mujoco.MjModel) -> set[int]:
    """Bodies an actuator acts on directly: its joint's, its site's or its body."""
    t = mujoco.mjtTrn
    joint, site, body = {int(t.mjTRN_JOINT), int(t.mjTRN_JOINTINPARENT)}, int(t.mjTRN_SITE), int(
        t.mjTRN_BODY)
    bodies = set()
    for a in range(model.nu):
        # Plain ints: a numpy integer never equals a mjtTrn member in a tuple test.
        kind, target = int(model.actuator_trntype[a]), int(model.actuator_trnid[a, 0])
        if kind in joint:
            bodies.add(int(model.jnt_bodyid[target]))
        elif kind == site:
            bodies.add(int(model.site_bodyid[target]))
        elif kind == body:
            bodies.add(target)
    return bodies


def free_body(model: mujoco.MjModel) -> int | None:
    """The free-floating body a camera should follow, or None.

    The heaviest body with a free joint whose subtree an actuator acts on: a humanoid's torso,
    a quadruped's trunk, a quadrotor. A free object the robot only handles (the hand's cube,
    the arm's box) is not followed: the robot, fixed in place, is framed instead.
    """
    actuated = _actuated_bodies(model)
    bodies = [int(model.jnt_bodyid[j]) for j in range(model.njnt)
              if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    robots = [b for b in bodies if any(_subtree(model, b)[list(actuated)])] if actuated else []
    if not robots:
        return None
    return max(robots, key=lambda b: (model.body_subtreemass[b], -b))


def _bounding_sphere(model: mujoco.MjModel, data: mujoco.MjData,
                     bodies: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius (m) of the visible geoms of ``bodies`` (planes left out: unbounded)."""
    geoms = [g for g in range(model.ngeom)
             if bodies[model.geom_bodyid[g]] and model.geom_group[g] < _VISIBLE_GROUPS
             and model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE and model.geom_rbound[g] > 0]
    if not geoms:
        return np.array(model.stat.center), float(model.stat.extent)
    pos, r = data.geom_xpos[geoms], model.geom_rbound[geoms][:, None]
    centre = 0.5 * ((pos - r).min(axis=0) + (pos + r).max(axis=0))
    return centre, float(np.max(np.linalg.norm(pos - centre, axis=1) + r[:, 0]))


def default_camera(model: mujoco.MjModel, state: State | None = None) -> mujoco.MjvCamera:
    """A camera that frames the model in ``state``, following its free-floating body if any.

    The camera looks from the model's ``visual/global`` azimuth and elevation. Without a body
    to follow (:func:`free_body`) it looks at the centre of the model's visible geoms (floors
    left out) from far enough that their bounding sphere fills the picture's height. With one
    it tracks that body's centre of mass (MuJoCo's tracking camera), from far enough to show
    the body and some of its surroundings, so the body stays in the middle of every frame.

    Args:
        model: the model.
        state: the state to frame (default: ``qpos0``).
    """
    data = mujoco.MjData(model)
    if state is not None:
        state.to_data(data)
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, camera)  # azimuth and elevation from the model
    body = free_body(model)
    everything = np.ones(model.nbody, dtype=bool)
    if body is None:
        centre, radius = _bounding_sphere(model, data, everything)
        camera.lookat[:] = centre
    else:
        _, radius = _bounding_sphere(model, data, _subtree(model, body))
        radius = max(_FOLLOW_MARGIN * radius, _FOLLOW_MIN_RADIUS)
        camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        camera.trackbodyid = body
    camera.distance = radius / math.sin(math.radians(model.vis.global_.fovy) / 2)
    return camera


class SceneRenderer:
    """Renders states of one model offscreen, as RGB images, with trace paths drawn over them.

    Args:
        model: the model (copied when its offscreen buffer is smaller than the image).
        width: image width (pixels).
        height: image height (pixels).
        camera: the camera (default: :func:`default_camera`).
        backend: the OpenGL backend (default: :func:`gl_backend`).

    Raises:
        VideoError: no offscreen OpenGL context could be made.
    """

    def __init__(self, model: mujoco.MjModel, width: int = DEFAULT_WIDTH,
                 height: int = DEFAULT_HEIGHT, camera: mujoco.MjvCamera | None = None,
                 backend: str | None = None):
        if width < 1 or height < 1:
            raise ValueError(f"image size must be positive, got {width} x {height}")
        glob = model.vis.global_
        if width > glob.offwidth or height > glob.offheight:
            # MjrContext sizes its framebuffer from the model; the caller's model stays as it is.
            model = copy.copy(model)
            model.vis.global_.offwidth = max(width, glob.offwidth)
            model.vis.global_.offheight = max(height, glob.offheight)
        self.model, self.width, self.height = model, width, height
        self.camera = camera if camera is not None else default_camera(model)
        self.backend = backend or gl_backend()
        self._data = mujoco.MjData(model)
        self._option = mujoco.MjvOption()
        # Room for the model's own geoms plus the trace lines.
        self._scene = mujoco.MjvScene(model, maxgeom=max(10000, 4 * model.ngeom))
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._gl = _gl_context(self.backend, width, height)
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)

    def render(self, state: State, traces: np.ndarray | None = None) -> np.ndarray:
        """The image of ``state``, with ``traces`` drawn as lines.

        Args:
            state: the plant's state (mocap bodies included).
            traces: ``(T, ntrace, 3)`` trace positions (m) along the plan, or None.

        Returns:
            ``(height, width, 3)`` uint8 RGB, top row first.
        """
        if self._context is None:
            raise RuntimeError("render after close")
        state.to_data(self._data)
        mujoco.mj_forward(self.model, self._data)
        mujoco.mjv_updateScene(self.model, self._data, self._option, None, self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        if traces is not None and np.ndim(traces) == 3:
            self._add_traces(np.asarray(traces, dtype=float))
        self._gl.make_current()
        mujoco.mjr_render(self._rect, self._scene, self._context)
        image = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(image, None, self._rect, self._context)
        return np.flipud(image)  # OpenGL's rows run bottom to top

    def _add_traces(self, traces: np.ndarray) -> None:
        """Appends each trace's path, as line segments between knots, to the scene."""
        scene = self._scene
        identity = np.eye(3).ravel()
        for k in range(traces.shape[1]):
            rgba = np.array(TRACE_COLOURS[k % len(TRACE_COLOURS)], dtype=np.float32)
            path = traces[:, k]
            for a, b in zip(path[:-1], path[1:]):
                if scene.ngeom >= scene.maxgeom:
                    return  # a full scene keeps the model's geoms, drops the rest of the paths
                geom = scene.geoms[scene.ngeom]
                mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3),
                                    identity, rgba)
                mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, TRACE_WIDTH, a, b)
                scene.ngeom += 1

    def close(self) -> None:
        """Frees the OpenGL resources (the context current while MuJoCo's are freed)."""
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
            self._gl.free()

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def frame_count(duration: float, fps: float) -> int:
    """Frames in a video of ``duration`` simulated s: one at each ``k / fps`` before the end."""
    return max(1, math.ceil(duration * fps - 1e-9))


def _video_writer(path: str, fps: float) -> Any:
    """The ffmpeg writer (imageio's) for ``path``: H.264 in yuv420p, which every player reads."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):  # ffmpeg would only say so at the first frame, after planning
        raise VideoError(f"--video {path}: no such folder {folder}")
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (imageio finds ffmpeg through it)
    except ImportError:
        raise VideoError(f"--video needs imageio and imageio-ffmpeg: {_INSTALL_HINT}") from None
    return imageio.get_writer(path, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                              pixelformat="yuv420p", ffmpeg_log_level="error")


class DemoVideo:
    """Records a closed loop as it runs: call it after each physics step (``on_step``).

    Frame ``k`` shows the plant when its simulated time first reaches ``start + k / fps``
    (within half a physics step), and the trace paths of the plan it was then following. A
    physics step longer than a frame repeats the frame, so the video keeps real-time speed.

    Args:
        plant: what :func:`recede.server.tools.demo.run_closed_loop` runs: an
            :class:`~recede.server.engine.agent.Agent` (traces from its ``best_trajectory()``)
            or a local plant under a remote agent (its ``client``'s ``best_trajectory()``, one
            ``GetBestTrajectory`` call per frame).
        path: the video file (``.mp4``).
        duration: simulated seconds to record (the run's).
        fps: frames per second of simulated time.
        width: frame width (pixels).
        height: frame height (pixels).

    Raises:
        VideoError: no offscreen OpenGL, or imageio / imageio-ffmpeg missing.
    """

    def __init__(self, plant: Any, path: str, duration: float, fps: float = DEFAULT_FPS,
                 width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT):
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be > 0, got {fps}")
        self.plant, self.path, self.fps = plant, path, fps
        self.frames_total = frame_count(duration, fps)
        self.frames = 0
        self.renders = 0  # images rendered (a frame repeated for a long physics step is one)
        self.render_seconds = 0.0  # wall time spent rendering them (not encoding)
        client = getattr(plant, "client", None)
        self._plan = client.best_trajectory if client is not None else plant.best_trajectory
        self._tolerance = 0.5 * plant.model.opt.timestep
        self._start = plant.state.time
        self._writer = _video_writer(path, fps)  # first: a missing extra fails before OpenGL
        try:
            camera = default_camera(plant.model, plant.state)  # framed as the run starts
            self._renderer = SceneRenderer(plant.model, width, height, camera=camera)
        except BaseException:
            self._writer.close()
            raise

    def __call__(self) -> None:
        """Writes the frames whose time the plant has reached."""
        state = self.plant.state
        image = None
        while (self.frames < self.frames_total
               and state.time >= self._start + self.frames / self.fps - self._tolerance):
            if image is None:
                t0 = time.perf_counter()
                plan = self._plan()
                image = self._renderer.render(state, None if plan is None else plan.traces)
                self.render_seconds += time.perf_counter() - t0
                self.renders += 1
            self._writer.append_data(image)
            self.frames += 1

    def summary(self) -> str:
        """One line: the file, its frames and the rendering time per frame."""
        rendered = max(1, self.renders)
        return (f"video: {self.path}, {self.frames} frames at {self.fps:g} frames/s "
                f"({self._renderer.width} x {self._renderer.height}, {self._renderer.backend}; "
                f"{1e3 * self.render_seconds / rendered:.1f} ms rendering per frame)")

    def close(self) -> None:
        """Finishes the file and frees the renderer."""
        self._renderer.close()
        self._writer.close()

    def __enter__(self) -> Callable[[], None]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
