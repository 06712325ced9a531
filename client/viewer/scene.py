"""A MuJoCo model as triangle meshes, and its bodies' poses for a state: what the page draws.

Every visible geom becomes one mesh in its body's frame: primitives (sphere, capsule, ellipsoid,
cylinder, box) are tessellated here, planes are quads (an infinite plane is drawn
:data:`INFINITE_PLANE` m across), meshes and height fields come from the model's own arrays.
Colours are the geom's material colour if it has one, else its ``rgba``. Poses come from
``mj_kinematics`` on a local ``MjData``: cheap (microseconds), and it needs only the streamed
state (``qpos`` and the mocap poses), no physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

#: Width (m) an infinite plane (size 0) is drawn with.
INFINITE_PLANE = 20.0
#: Geom groups drawn (MuJoCo's viewer shows groups 0, 1 and 2 by default).
VISIBLE_GROUPS = (0, 1, 2)

_SEGMENTS = 24  # around a sphere, capsule or cylinder


@dataclass(frozen=True)
class GeomMesh:
    """One geom, ready to draw.

    Attributes:
        geom: geom id.
        body: the body whose frame it is drawn in.
        vertices: ``(V, 3)`` m in the geom's frame.
        faces: ``(F, 3)`` vertex indices.
        rgba: colour, in [0, 1].
        position: ``(3,)`` m, the geom's position in its body's frame.
        wxyz: ``(4,)`` its orientation there.
        flat: draw with flat shading (boxes, height fields, planes).
        double_sided: draw both sides (planes).
    """

    geom: int
    body: int
    vertices: np.ndarray
    faces: np.ndarray
    rgba: np.ndarray
    position: np.ndarray
    wxyz: np.ndarray
    flat: bool = False
    double_sided: bool = False


def _sphere(radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere of radii ``(rx, ry, rz)``."""
    n = _SEGMENTS
    theta = np.linspace(0.0, np.pi, n // 2 + 1)[:, None]  # from the north pole
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)[None, :]
    points = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                       np.cos(theta) * np.ones_like(phi)], axis=-1).reshape(-1, 3)
    return _drop_degenerate(points * radius, _grid_faces(n // 2 + 1, n, wrap=True))


def _drop_degenerate(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces with an area (a UV grid's rows at the poles collapse to a point)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return vertices, faces[area > 1e-12 * max(float(np.max(area)), 1e-300)]


def _grid_faces(rows: int, cols: int, wrap: bool) -> np.ndarray:
    """Two triangles per cell of a ``rows x cols`` vertex grid (columns wrapped around)."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols if wrap else cols - 1),
                       indexing="ij")
    a = r * cols + c
    b = r * cols + (c + 1) % cols
    d = (r + 1) * cols + c
    e = (r + 1) * cols + (c + 1) % cols
    return np.concatenate([np.stack([a, d, b], -1), np.stack([b, d, e], -1)]).reshape(-1, 3)


def _capsule(radius: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    """A capsule along z: hemispheres of ``radius`` at ``z = +-half``."""
    vertices, faces = _sphere(np.full(3, radius))
    vertices = vertices.copy()
    vertices[:, 2] += np.where(vertices[:, 2] >= 0, half, -half)  # pull the halves apart
    return vertices, faces


def _cylinder(radius: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder along z, from ``-half`` to ``half``."""
    n = _SEGMENTS
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(phi), radius * np.sin(phi)], -1)
    side = np.concatenate([np.c_[ring, np.full(n, half)], np.c_[ring, np.full(n, -half)]])
    caps = np.array([[0.0, 0.0, half], [0.0, 0.0, -half]])
    # The caps get their own rim vertices, so that the rim edge shades sharp.
    vertices = np.concatenate([side, side, caps])
    faces = list(_grid_faces(2, n, wrap=True))
    top, bottom = 4 * n, 4 * n + 1
    for i in range(n):
        j = (i + 1) % n
        faces.append([top, 2 * n + i, 2 * n + j])
        faces.append([bottom, 3 * n + j, 3 * n + i])
    return vertices, np.asarray(faces)


def _box(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A box of half sizes ``(hx, hy, hz)``, four vertices per face (sharp edges)."""
    vertices, faces = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            u, v = [a for a in range(3) if a != axis]
            quad = np.zeros((4, 3))
            quad[:, axis] = sign
            quad[:, u] = [-1, 1, 1, -1]
            quad[:, v] = [-1, -1, 1, 1]
            if sign * (1 if (v - u) % 3 == 1 else -1) < 0:  # keep the normal pointing out
                quad = quad[::-1]
            k = len(vertices) * 4
            vertices.append(quad)
            faces += [[k, k + 1, k + 2], [k, k + 2, k + 3]]
    return np.concatenate(vertices) * half, np.asarray(faces)


def _plane(half_x: float, half_y: float) -> tuple[np.ndarray, np.ndarray]:
    """A quad in the xy plane."""
    vertices = np.array([[-half_x, -half_y, 0], [half_x, -half_y, 0], [half_x, half_y, 0],
                         [-half_x, half_y, 0]], dtype=float)
    return vertices, np.array([[0, 1, 2], [0, 2, 3]])


def _hfield(model: mujoco.MjModel, h: int) -> tuple[np.ndarray, np.ndarray]:
    """A height field's surface: rows along y, columns along x, heights scaled by size[2]."""
    nrow, ncol = int(model.hfield_nrow[h]), int(model.hfield_ncol[h])
    sx, sy, sz, _ = model.hfield_size[h]
    start = int(model.hfield_adr[h])
    heights = model.hfield_data[start:start + nrow * ncol].reshape(nrow, ncol)
    y, x = np.meshgrid(np.linspace(-sy, sy, nrow), np.linspace(-sx, sx, ncol), indexing="ij")
    vertices = np.stack([x, y, heights * sz], -1).reshape(-1, 3)
    # Rows run along +y and columns along +x, so the grid's triangles face down: turn them.
    return vertices, _grid_faces(nrow, ncol, wrap=False)[:, ::-1]


def _mesh(model: mujoco.MjModel, m: int) -> tuple[np.ndarray, np.ndarray]:
    """A mesh asset's vertices and faces (already in the geom's frame, as MuJoCo stores them)."""
    v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
    f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
    return (np.asarray(model.mesh_vert[v0:v0 + nv], dtype=float),
            np.asarray(model.mesh_face[f0:f0 + nf], dtype=np.int64))


def geom_shape(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``(vertices (V, 3) m, faces (F, 3))`` of geom ``g`` in its own frame (None: not drawn)."""
    kind = int(model.geom_type[g])
    size = model.geom_size[g]
    t = mujoco.mjtGeom
    if kind == t.mjGEOM_PLANE:
        half_x = size[0] if size[0] > 0 else INFINITE_PLANE / 2
        half_y = size[1] if size[1] > 0 else INFINITE_PLANE / 2
        return _plane(half_x, half_y)
    if kind == t.mjGEOM_HFIELD:
        return _hfield(model, int(model.geom_dataid[g]))
    if kind == t.mjGEOM_SPHERE:
        return _sphere(np.full(3, size[0]))
    if kind == t.mjGEOM_CAPSULE:
        return _capsule(size[0], size[1])
    if kind == t.mjGEOM_ELLIPSOID:
        return _sphere(size[:3])
    if kind == t.mjGEOM_CYLINDER:
        return _cylinder(size[0], size[1])
    if kind == t.mjGEOM_BOX:
        return _box(size[:3])
    if kind == t.mjGEOM_MESH and model.geom_dataid[g] >= 0:
        return _mesh(model, int(model.geom_dataid[g]))
    return None  # SDF and others: no surface to draw from the model alone


def geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    """The geom's colour: its material's if it has one (as MuJoCo renders it), else ``rgba``."""
    material = int(model.geom_matid[g])
    return np.array(model.mat_rgba[material] if material >= 0 else model.geom_rgba[g],
                    dtype=float)


def geom_meshes(model: mujoco.MjModel) -> list[GeomMesh]:
    """Every geom the page draws: visible groups, not fully transparent, with a surface."""
    out = []
    for g in range(model.ngeom):
        rgba = geom_rgba(model, g)
        if int(model.geom_group[g]) not in VISIBLE_GROUPS or rgba[3] <= 0.0:
            continue
        shape = geom_shape(model, g)
        if shape is None:
            continue
        kind = int(model.geom_type[g])
        t = mujoco.mjtGeom
        out.append(GeomMesh(
            geom=g, body=int(model.geom_bodyid[g]), vertices=shape[0], faces=shape[1],
            rgba=rgba, position=np.array(model.geom_pos[g]), wxyz=np.array(model.geom_quat[g]),
            flat=kind in (t.mjGEOM_BOX, t.mjGEOM_HFIELD, t.mjGEOM_PLANE),
            double_sided=kind == t.mjGEOM_PLANE))
    return out


class Kinematics:
    """Body poses of a model for a state: ``qpos`` and mocap poses, through ``mj_kinematics``.

    Args:
        model: the agent's model.
    """

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self._data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, self._data)

    def bodies(self, qpos: np.ndarray, mocap_pos: np.ndarray | None = None,
               mocap_quat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(positions (nbody, 3) m, orientations (nbody, 4) wxyz)`` in the world frame.

        Arrays of the wrong size (a state of another model) are ignored, keeping the last.
        """
        m, d = self.model, self._data
        if qpos is not None and len(qpos) == m.nq:
            d.qpos[:] = qpos
        if mocap_pos is not None and np.size(mocap_pos) == 3 * m.nmocap:
            d.mocap_pos[:] = np.reshape(mocap_pos, (-1, 3))
        if mocap_quat is not None and np.size(mocap_quat) == 4 * m.nmocap:
            d.mocap_quat[:] = np.reshape(mocap_quat, (-1, 4))
        mujoco.mj_kinematics(m, d)
        return d.xpos.copy(), d.xquat.copy()


def extent(model: mujoco.MjModel) -> tuple[np.ndarray, float]:
    """``(centre (3,) m, size m)`` of the model at its initial pose, for the camera and floor."""
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    # The robot's geoms bound what the camera frames (a floor, terrain or far goals would make
    # it a speck); a model of world geoms only falls back to them, then to MuJoCo's own
    # statistic.
    moving = (model.geom_bodyid != 0) & (model.body_mocapid[model.geom_bodyid] < 0)
    finite = list(np.flatnonzero(moving)) or [
        g for g in range(model.ngeom) if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE]
    if finite:
        points = data.geom_xpos[finite]
        radius = model.geom_rbound[finite]
        lo, hi = (points - radius[:, None]).min(0), (points + radius[:, None]).max(0)
        return (lo + hi) / 2, float(max(np.max(hi - lo), 0.1))
    return np.asarray(model.stat.center, dtype=float), float(max(model.stat.extent, 0.1))
