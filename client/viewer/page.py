"""The one module that speaks viser: a small page API that the viewer builds on.

viser's API has changed under its users more than once (Judo followed it through several
releases), so the viewer never touches it directly: it calls :class:`Page` for scene nodes
(frames, meshes, line segments, a floor grid, lights, transform gizmos) and GUI controls
(sliders, dropdowns, checkboxes, buttons, markdown, uPlot charts). A new viser release is
adapted here only. The pinned version is the ``view`` extra in ``pyproject.toml``.

Two rules hold whatever viser does by default:

* the page binds loopback (``127.0.0.1``) unless the caller asks otherwise, and
* viser's public share link (a tunnel through a relay on the internet) is never requested.

Control callbacks fire for changes a person makes on the page only; setting a control's value
from code (:meth:`Control.set`, to show a change made elsewhere) calls nothing.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

Rgb = tuple[int, int, int]


def _rgb(rgba: Sequence[float]) -> Rgb:
    """0..255 integers of an RGB(A) colour given in [0, 1]."""
    return tuple(int(round(255 * float(np.clip(c, 0.0, 1.0)))) for c in rgba[:3])  # type: ignore


class Node:
    """A scene node: a frame, a mesh, line segments or a gizmo."""

    def __init__(self, handle: Any):
        self._handle = handle

    def pose(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """Moves the node (relative to its parent): ``position`` (3,) m, ``wxyz`` (4,)."""
        self._handle.position = np.asarray(position, dtype=float)
        self._handle.wxyz = np.asarray(wxyz, dtype=float)

    @property
    def position(self) -> np.ndarray:
        """(3,) m, relative to the parent."""
        return np.asarray(self._handle.position, dtype=float)

    @property
    def wxyz(self) -> np.ndarray:
        """(4,) orientation relative to the parent."""
        return np.asarray(self._handle.wxyz, dtype=float)

    def show(self, visible: bool) -> None:
        """Shows or hides the node (and its children)."""
        self._handle.visible = bool(visible)

    def remove(self) -> None:
        """Removes the node and its children."""
        self._handle.remove()


class Lines(Node):
    """Line segments of one colour whose points are replaced as a plan changes.

    The node keeps a fixed number of segments (unused ones collapse onto a point), so that an
    update sends the points only: a page that got new points and colours of another count in
    two messages drew a stale plan.
    """

    def __init__(self, handle: Any, rgb: Rgb, make: Callable[[int], Any]):
        super().__init__(handle)
        self._rgb = np.asarray(rgb, dtype=np.uint8)
        self._make = make
        self._capacity = 1

    def set(self, segments: np.ndarray) -> None:
        """New segments: ``(N, 2, 3)`` m (N may change; an empty array hides them)."""
        segments = np.asarray(segments, dtype=np.float32).reshape(-1, 2, 3)
        if not len(segments):
            self._handle.visible = False
            return
        if len(segments) > self._capacity:  # a new node, sized for it
            self._handle.remove()
            self._capacity = len(segments)
            self._handle = self._make(self._capacity)
        padded = np.empty((self._capacity, 2, 3), dtype=np.float32)
        padded[:len(segments)] = segments
        padded[len(segments):] = segments[-1, 1]
        self._handle.points = padded
        self._handle.visible = True


class Control:
    """A GUI input: its value, and a way to show a value set elsewhere without echoing it."""

    def __init__(self, handle: Any):
        self._handle = handle

    @property
    def value(self) -> Any:
        """The value shown."""
        return self._handle.value

    def set(self, value: Any) -> None:
        """Shows ``value`` (the callback is not called: the change did not come from the page)."""
        self._handle.value = value

    def options(self, options: Sequence[str]) -> None:
        """A dropdown's options (the value stays when it is still one of them)."""
        self._handle.options = tuple(options)

    def disable(self, disabled: bool) -> None:
        """Greys the control out (or back)."""
        self._handle.disabled = bool(disabled)

    def remove(self) -> None:
        """Removes the control from the page."""
        self._handle.remove()


class Plot:
    """A uPlot chart of a few series against one x axis."""

    def __init__(self, handle: Any):
        self._handle = handle

    def set(self, x: np.ndarray, ys: Sequence[np.ndarray]) -> None:
        """New data: ``x`` (N,) and one (N,) array per series."""
        self._handle.data = (np.asarray(x, dtype=float),
                             *(np.asarray(y, dtype=float) for y in ys))

    def remove(self) -> None:
        """Removes the chart."""
        self._handle.remove()


# Series colours of the charts, picked to stay distinct against viser's light theme.
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf")


def _user(callback: Callable[[Any], None]) -> Callable[[Any], None]:
    """A viser callback that runs ``callback(value)`` only for a change made on the page.

    viser calls update callbacks for assignments from code too (``event.client`` is None then);
    those show changes made elsewhere and must not be sent back to the server.
    """

    def on_update(event: Any) -> None:
        if event.client is not None:
            callback(event.target.value)

    return on_update


def _no_share_link(*args: Any, **kwargs: Any) -> None:
    """Stands in for ``ViserServer.request_share_url``: recede never opens a share link."""
    return None


class Page:
    """A web page with a 3D scene (z up) and a control panel, served by viser.

    Args:
        host: address to bind; loopback by default (see the module's rules).
        port: port to serve on (0: a free one). viser moves on to the next free port when it
            is taken: :attr:`port` says which one it got.
        title: the label at the top of the control panel.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, title: str = "recede"):
        import viser

        # viser prints a banner (and "Server stopped") on stdout, where `recede view` prints
        # its own first line, the page's address.
        with contextlib.redirect_stdout(io.StringIO()):
            self._server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        # The share link tunnels the page through a public relay: the page's own share button
        # would ask for one, so the button goes and so does the server's way to make one.
        self._server.gui.configure_theme(show_share_button=False)
        # Docked beside the 3D view rather than floating over it: the camera's centre (where a
        # followed robot is kept) is then the middle of what a person can see.
        self._server.gui.main_panel.dock_right()
        self._server.request_share_url = _no_share_link
        self._server.scene.set_up_direction("+z")
        self._view: tuple | None = None
        self._server.on_client_connect(self._aim)
        self.host = host

    @property
    def port(self) -> int:
        """The port the page is served on."""
        return int(self._server.get_port())

    @property
    def url(self) -> str:
        """``http://HOST:PORT/`` of the page."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def clients(self) -> int:
        """Browsers connected now."""
        return len(self._server.get_clients())

    def flush(self) -> None:
        """Sends queued changes now."""
        self._server.flush()

    def close(self) -> None:
        """Stops serving."""
        with contextlib.redirect_stdout(io.StringIO()):
            self._server.stop()

    # -- scene ----------------------------------------------------------------------------------

    def frame(self, name: str, position=(0.0, 0.0, 0.0), wxyz=(1.0, 0.0, 0.0, 0.0)) -> Node:
        """An invisible frame that moves its children (``name/child``)."""
        return Node(self._server.scene.add_frame(name, show_axes=False, position=position,
                                                 wxyz=wxyz))

    def mesh(self, name: str, vertices: np.ndarray, faces: np.ndarray, rgba: Sequence[float],
             position=(0.0, 0.0, 0.0), wxyz=(1.0, 0.0, 0.0, 0.0), flat: bool = False,
             double_sided: bool = False) -> Node:
        """A triangle mesh: ``vertices`` (V, 3) m, ``faces`` (F, 3), colour RGBA in [0, 1]."""
        opacity = float(rgba[3]) if len(rgba) > 3 and rgba[3] < 1.0 else None
        return Node(self._server.scene.add_mesh_simple(
            name, np.asarray(vertices, dtype=np.float32), np.asarray(faces, dtype=np.uint32),
            color=_rgb(rgba), opacity=opacity, flat_shading=flat,
            side="double" if double_sided else "front", position=position, wxyz=wxyz))

    def lines(self, name: str, rgb: Rgb, thickness: float = 2.0) -> Lines:
        """Line segments of one colour, ``thickness`` screen pixels wide (start hidden)."""
        def make(count: int) -> Any:
            return self._server.scene.add_line_segments(
                name, np.zeros((count, 2, 3), dtype=np.float32),
                np.broadcast_to(np.asarray(rgb, dtype=np.uint8), (count, 2, 3)).copy(),
                thickness=thickness, thickness_units="screen", visible=False)

        return Lines(make(1), rgb, make)

    def floor(self, name: str, size: float, z: float = 0.0) -> Node:
        """A grid on the plane ``z`` (m), ``size`` m across."""
        cell = float(10.0 ** np.floor(np.log10(max(size, 1e-3) / 10)))
        return Node(self._server.scene.add_grid(
            name, width=size, height=size, plane="xy", cell_size=cell, section_size=10 * cell,
            position=(0.0, 0.0, z)))

    def light(self, name: str, position: Sequence[float], directional: bool,
              rgb: Rgb = (255, 255, 255), intensity: float = 1.0) -> Node:
        """A point light at ``position`` m, or a directional one shining from it."""
        scene = self._server.scene
        if directional:
            handle = scene.add_light_directional(name, color=rgb, intensity=intensity,
                                                 position=tuple(map(float, position)))
        else:
            # No fall-off with distance: MuJoCo's default attenuation (1, 0, 0) has none.
            handle = scene.add_light_point(name, color=rgb, intensity=intensity, decay=0.0,
                                           position=tuple(map(float, position)))
        return Node(handle)

    def camera(self, position: Sequence[float], look_at: Sequence[float], fov: float) -> None:
        """Where every open page, and every page opened later, looks from and at (m).

        ``fov`` is the vertical field of view (radians).
        """
        self._view = (tuple(map(float, position)), tuple(map(float, look_at)), float(fov))
        initial = self._server.initial_camera
        initial.position, initial.look_at, initial.fov = self._view
        for client in self._server.get_clients().values():
            self._aim(client)

    def _aim(self, client: Any) -> None:
        # The initial camera alone is not always applied by the page (it keeps viser's own
        # default view), so each page's camera is also set once it has connected.
        if self._view is not None:
            client.camera.position, client.camera.look_at, client.camera.fov = self._view

    def follow(self, target: Sequence[float]) -> None:
        """Slides every open page's camera so that it looks at ``target`` (x, y) m.

        Only the camera's ground position moves: a person's orbit and zoom are kept.
        """
        for client in self._server.get_clients().values():
            camera = client.camera
            with contextlib.suppress(AssertionError, ValueError):  # no camera reported yet
                offset = np.zeros(3)
                offset[:2] = np.asarray(target[:2], dtype=float) - camera.look_at[:2]
                if np.linalg.norm(offset) > 1e-3:
                    camera.position = camera.position + offset  # moves look_at along

    def gizmo(self, name: str, scale: float, on_move: Callable[[np.ndarray, np.ndarray], None],
              position=(0.0, 0.0, 0.0), wxyz=(1.0, 0.0, 0.0, 0.0)) -> Node:
        """A transform gizmo; ``on_move(position, wxyz)`` when a person drags it."""
        handle = self._server.scene.add_transform_controls(name, scale=scale,
                                                           position=position, wxyz=wxyz)

        def moved(event: Any) -> None:
            if event.client is not None:
                on_move(np.asarray(event.target.position), np.asarray(event.target.wxyz))

        handle.on_update(moved)
        return Node(handle)

    # -- controls -------------------------------------------------------------------------------

    @contextlib.contextmanager
    def folder(self, label: str, expanded: bool = True) -> Iterator[Node]:
        """Controls added inside go into a collapsible folder (yields it, to remove later)."""
        with self._server.gui.add_folder(label, expand_by_default=expanded) as folder:
            yield Node(folder)

    def slider(self, label: str, lower: float, upper: float, value: float,
               on_change: Callable[[float], None], step: float | None = None) -> Control:
        """A number within ``[lower, upper]``."""
        step = step or max((upper - lower) / 100.0, 1e-9)
        value = float(np.clip(value, lower, upper))
        handle = self._server.gui.add_slider(label, min=float(lower), max=float(upper),
                                             step=float(step), initial_value=value)
        handle.on_update(_user(on_change))
        return Control(handle)

    def number(self, label: str, value: float, on_change: Callable[[float], None]) -> Control:
        """A number without bounds."""
        handle = self._server.gui.add_number(label, initial_value=float(value))
        handle.on_update(_user(on_change))
        return Control(handle)

    def dropdown(self, label: str, options: Sequence[str], value: str | None,
                 on_change: Callable[[str], None]) -> Control:
        """One of ``options``."""
        options = tuple(options) or ("",)
        handle = self._server.gui.add_dropdown(
            label, options, initial_value=value if value in options else options[0])
        handle.on_update(_user(on_change))
        return Control(handle)

    def checkbox(self, label: str, value: bool, on_change: Callable[[bool], None]) -> Control:
        """On or off."""
        handle = self._server.gui.add_checkbox(label, initial_value=bool(value))
        handle.on_update(_user(on_change))
        return Control(handle)

    def button(self, label: str, on_click: Callable[[], None]) -> Control:
        """A button."""
        handle = self._server.gui.add_button(label)
        handle.on_click(lambda event: on_click())
        return Control(handle)

    def markdown(self, text: str) -> Control:
        """Text (markdown); :meth:`Control.set` replaces it."""
        return _Markdown(self._server.gui.add_markdown(text))

    def plot(self, title: str, labels: Sequence[str], seconds: float,
             height: int = 160) -> Plot:
        """A chart of ``labels`` series against time, the last ``seconds`` s (x in s, <= 0)."""
        from viser import uplot

        series = (uplot.Series(label="t (s)"),) + tuple(
            uplot.Series(label=label, stroke=PALETTE[i % len(PALETTE)], width=1.5)
            for i, label in enumerate(labels))
        empty = tuple(np.zeros(1) for _ in range(len(series)))
        handle = self._server.gui.add_uplot(
            data=empty, series=series, title=title, aspect=2.0, height=height,
            scales={"x": uplot.Scale(time=False, auto=False, range=(-float(seconds), 0.0))})
        return Plot(handle)

    def notify(self, title: str, body: str) -> None:
        """A toast on every open page."""
        self._server.add_notification(title, body, auto_close_seconds=5.0)


class _Markdown(Control):
    """Markdown text: its value is its content."""

    @property
    def value(self) -> str:
        """The text shown."""
        return self._handle.content

    def set(self, value: str) -> None:
        """Replaces the text."""
        if self._handle.content != value:
            self._handle.content = value
