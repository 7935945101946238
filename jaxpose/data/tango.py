"""The Tango satellite: the paper's 11 landmarks and a Tango-like mesh built on them.

The mesh is built *from* the landmarks (panel top corners, body bottom corners, antenna
tips are mesh vertices), so that a synthetic image rendered from the mesh and the
landmark labels projected from ``TANGO_LANDMARKS`` agree exactly, and landmarks
triangulated from synthetic images can be checked against these points.

The mesh is a union of convex parts (body box, panel plate, three antenna prisms). For
every pair of parts a separating plane is stored: that gives an exact painter's order
(see ``part_order``), which sorting faces by centroid depth does not (a long thin antenna
under the wide panel is the classic failure).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

# Body frame, metres, the authors' order (conventions.md).
TANGO_LANDMARKS: np.ndarray = np.array(
    [
        [0.369404, -0.384573, 0.321748],
        [0.367863, 0.383614, 0.322202],
        [-0.368812, 0.382770, 0.322155],
        [-0.368010, -0.383196, 0.322258],
        [0.368158, -0.262376, 0.000147],
        [0.368594, 0.302547, 0.001741],
        [-0.367175, 0.303800, 0.001749],
        [-0.366391, -0.258689, 0.003033],
        [0.305652, -0.580066, 0.251370],
        [0.542594, 0.488809, 0.254122],
        [-0.544964, 0.487409, 0.253876],
    ]
)
TANGO_LANDMARKS.setflags(write=False)

LANDMARK_NAMES: tuple[str, ...] = (
    *(f"panel_{i}" for i in range(4)),
    *(f"body_{i}" for i in range(4)),
    *(f"antenna_{i}" for i in range(3)),
)

PANEL_CORNERS = (0, 1, 2, 3)
BODY_CORNERS = (4, 5, 6, 7)
ANTENNA_TIPS = (8, 9, 10)

# Where each antenna leaves the body: on the body side facing its tip, just under the
# panel (the body face is given by two body corners; the base is on that face's plane).
_ANTENNA_BASE_XZ = ((0.305652, 0.25), (0.30, 0.25), (-0.30, 0.25))
_ANTENNA_BASE_FACE = ((4, 7), (5, 6), (5, 6))
BODY_TOP_Z = 0.300
PANEL_THICKNESS = 0.020
ANTENNA_RADIUS = 0.008
_ANTENNA_SIDES = 6


def _point_on_body_face(x: float, z: float, face: tuple[int, int]) -> np.ndarray:
    """The point with this x and z on the vertical body face through two bottom corners."""
    a, b = TANGO_LANDMARKS[face[0]], TANGO_LANDMARKS[face[1]]
    s = (x - a[0]) / (b[0] - a[0])
    return np.array([x, a[1] + s * (b[1] - a[1]), z])


ANTENNA_BASES: np.ndarray = np.array(
    [_point_on_body_face(x, z, f) for (x, z), f in zip(_ANTENNA_BASE_XZ, _ANTENNA_BASE_FACE)]
)
ANTENNA_BASES.setflags(write=False)

# Points 0-10 are the landmarks, 11-13 the antenna bases. Edges with both ends < 11 can be
# drawn from 2D landmarks alone; the antenna edges need the 3D bases.
WIREFRAME_POINTS: np.ndarray = np.vstack([TANGO_LANDMARKS, ANTENNA_BASES])
WIREFRAME_POINTS.setflags(write=False)
WIREFRAME_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0),  # panel top
    (4, 5), (5, 6), (6, 7), (7, 4),  # body bottom
    (0, 4), (1, 5), (2, 6), (3, 7),  # verticals
    (8, 11), (9, 12), (10, 13),  # antenna tip to base
)  # fmt: skip

MATERIAL_BODY, MATERIAL_SOLAR, MATERIAL_PANEL, MATERIAL_ANTENNA = 0, 1, 2, 3
PART_BODY, PART_PANEL = 0, 1  # antennas are parts 2, 3, 4


@dataclasses.dataclass(frozen=True)
class Mesh:
    """Convex parts as planar polygons with outward normals.

    ``faces[f]`` lists vertex indices in order around the polygon; ``separators[i, j]`` is a
    plane ``(n, d)`` with part ``i`` on the side ``n . x >= d`` and part ``j`` on the other.
    """

    vertices: np.ndarray  # (V, 3)
    faces: tuple[tuple[int, ...], ...]
    normals: np.ndarray  # (F, 3) outward unit normals
    materials: np.ndarray  # (F,) MATERIAL_*
    parts: np.ndarray  # (F,) part id
    separators: np.ndarray  # (P, P, 4)

    @property
    def n_parts(self) -> int:
        return self.separators.shape[0]

    def part_order(self, camera_in_body: np.ndarray) -> np.ndarray:
        """Part ids back to front, seen from ``camera_in_body`` (body frame, metres).

        Part i can only occlude part j if the camera is on i's side of their separating
        plane; ranking parts by how many others they may occlude is a valid order as long
        as that relation has no cycle (the separators are chosen for that; a test checks it).
        """
        n, d = self.separators[..., :3], self.separators[..., 3]
        in_front = n @ camera_in_body > d
        np.fill_diagonal(in_front, False)
        return np.argsort(in_front.sum(axis=1), kind="stable")


def _newell_normal(points: np.ndarray) -> np.ndarray:
    """Unit normal of a (nearly) planar polygon, robust to slightly non-planar input."""
    nxt = np.roll(points, -1, axis=0)
    n = np.array(
        [
            np.sum((points[:, 1] - nxt[:, 1]) * (points[:, 2] + nxt[:, 2])),
            np.sum((points[:, 2] - nxt[:, 2]) * (points[:, 0] + nxt[:, 0])),
            np.sum((points[:, 0] - nxt[:, 0]) * (points[:, 1] + nxt[:, 1])),
        ]
    )
    return n / np.linalg.norm(n)


def _box_faces(bottom: list[int], top: list[int]) -> list[tuple[list[int], int]]:
    """Faces of a prism from its bottom and top rings (same order); material filled in later."""
    k = len(bottom)
    sides = [[bottom[i], bottom[(i + 1) % k], top[(i + 1) % k], top[i]] for i in range(k)]
    return [bottom, top, *sides]


def _antenna_rings(base: np.ndarray, tip: np.ndarray, face_n: np.ndarray, face_d: float):
    """Base and tip rings of an antenna prism; the base ring lies in the body face plane."""
    axis = (tip - base) / np.linalg.norm(tip - base)
    e1 = np.cross(axis, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = 2 * np.pi * np.arange(_ANTENNA_SIDES) / _ANTENNA_SIDES
    ring = ANTENNA_RADIUS * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    base_ring = base + ring
    # Slide each base vertex along the axis onto the face plane, so the rod meets the body
    # without poking into it (which would break the part separation).
    base_ring += ((face_d - base_ring @ face_n) / (axis @ face_n))[:, None] * axis
    return base_ring, tip + ring


def _body_face_plane(face: tuple[int, int]) -> tuple[np.ndarray, float]:
    """Outward plane (n, d) of the vertical body side through two bottom corners."""
    a, b = TANGO_LANDMARKS[face[0]], TANGO_LANDMARKS[face[1]]
    n = np.cross(b - a, [0.0, 0.0, 1.0])
    n /= np.linalg.norm(n)
    body_centre = TANGO_LANDMARKS[list(BODY_CORNERS)].mean(axis=0)
    if n @ (a - body_centre) < 0:
        n = -n
    return n, float(n @ a)


def _separator(va: np.ndarray, vb: np.ndarray, candidates: np.ndarray, tol: float = 1e-9) -> np.ndarray | None:
    """A plane (n, d) with ``va`` on the n . x >= d side and ``vb`` on the other: the first
    candidate direction that separates them, or None."""
    for n in candidates:
        lo_a, hi_b = np.min(va @ n), np.max(vb @ n)
        if lo_a >= hi_b - tol:
            return np.append(n, 0.5 * (lo_a + hi_b))
        lo_b, hi_a = np.min(vb @ n), np.max(va @ n)
        if lo_b >= hi_a - tol:
            return np.append(-n, -0.5 * (lo_b + hi_a))
    return None


def _assemble(parts: list[tuple[np.ndarray, list[tuple[list[int], int]]]]) -> Mesh:
    """Stack convex parts (local vertices, faces with materials) into one ``Mesh``."""
    vertices, faces, normals, materials, part_ids = [], [], [], [], []
    offset = 0
    for pid, (verts, part_faces) in enumerate(parts):
        centre = verts.mean(axis=0)
        for face, material in part_faces:
            n = _newell_normal(verts[face])
            if n @ (verts[face].mean(axis=0) - centre) < 0:
                face, n = face[::-1], -n
            faces.append(tuple(int(i) + offset for i in face))
            normals.append(n)
            materials.append(material)
            part_ids.append(pid)
        vertices.append(verts)
        offset += len(verts)
    normals = np.array(normals)
    # The body frame's axes first (z: panel above everything; y: antenna 8 | body | antennas
    # 9, 10; x: antenna 9 | 10): planes of a few parallel families keep the "may occlude"
    # relation acyclic, so that it ranks the parts. Face normals only where the axes fail.
    candidates = np.vstack([np.eye(3)[::-1], normals])
    n_parts = len(parts)
    separators = np.zeros((n_parts, n_parts, 4))
    for i, j in itertools.combinations(range(n_parts), 2):
        plane = _separator(vertices[i], vertices[j], candidates)
        if plane is None:
            raise RuntimeError(f"mesh parts {i} and {j} are not separable by a plane")
        separators[i, j] = plane
        separators[j, i] = -plane
    return Mesh(
        vertices=np.vstack(vertices),
        faces=tuple(faces),
        normals=normals,
        materials=np.array(materials),
        parts=np.array(part_ids),
        separators=separators,
    )


def build_tango_mesh() -> Mesh:
    """The Tango-like mesh: body box, solar panel plate, three antenna rods."""
    body_bottom = TANGO_LANDMARKS[list(BODY_CORNERS)]
    body = np.vstack([body_bottom, np.c_[body_bottom[:, :2], np.full(4, BODY_TOP_Z)]])
    body_faces = [(f, MATERIAL_BODY) for f in _box_faces([0, 1, 2, 3], [4, 5, 6, 7])]

    panel_top = TANGO_LANDMARKS[list(PANEL_CORNERS)]
    panel = np.vstack([panel_top - [0.0, 0.0, PANEL_THICKNESS], panel_top])
    bottom, top, *sides = _box_faces([0, 1, 2, 3], [4, 5, 6, 7])
    panel_faces = [(bottom, MATERIAL_PANEL), (top, MATERIAL_SOLAR)]
    panel_faces += [(s, MATERIAL_PANEL) for s in sides]

    parts = [(body, body_faces), (panel, panel_faces)]
    k = _ANTENNA_SIDES
    for tip_index, base, face in zip(ANTENNA_TIPS, ANTENNA_BASES, _ANTENNA_BASE_FACE):
        base_ring, tip_ring = _antenna_rings(base, TANGO_LANDMARKS[tip_index], *_body_face_plane(face))
        faces = _box_faces(list(range(k)), list(range(k, 2 * k)))
        parts.append((np.vstack([base_ring, tip_ring]), [(f, MATERIAL_ANTENNA) for f in faces]))
    return _assemble(parts)


TANGO_MESH: Mesh = build_tango_mesh()
