"""The 3D arena in viser: the volume, floor and nets, the vehicles, their trails and ghosts.

Handles are created once and updated in place; the caller batches a frame's updates inside
``server.atomic()``. All vehicles are one batched mesh (one message per frame whatever the fleet
size, per-instance phase colors), the ghosts at the onboard estimate another, and all trails one
line-segment node. The meshes have room for more vehicles than are drawn (unused instances wait
below the floor), so a vehicle coming or going only updates them: viser cancels a click on a node
removed and re-added between pointer-down and pointer-up, and a node that lives on keeps every
click. Clicks are also picked on the server from the click's ray (:func:`pick`): the vehicle
nearest the ray within reach, wherever it has flown since the pointer went down.

Lost vehicles (liveliness token gone, see dashboard/state.py) leave the live mesh for a
translucent violet one at their last known pose, labelled "<id> LOST", without trail or ghost: an
operator sees at once that they are gone, and where they were last.
"""

from __future__ import annotations

import math

import numpy as np

from dashboard import state as st

# The arena volume (m): 10 x 10 x 10, floor at z = 0, centred on the origin in x and y.
ARENA_MIN = (-5.0, -5.0, 0.0)
ARENA_MAX = (5.0, 5.0, 10.0)

ARM = 0.17  # m, centre to rotor axis (AscTec Hummingbird, the paper's vehicle)
ROTOR_R = 0.1  # m, propeller radius (8" props, about 0.1 m)
# the initial camera (the test projects vehicles to screen with these to click them)
CAMERA_POSITION = (ARENA_MIN[0] - 4.5, ARENA_MIN[1] - 7.5, 7.0)
CAMERA_LOOK_AT = (0.0, 0.0, 2.5)
CAMERA_FOV_DEG = 75.0  # viser's default vertical field of view
DRAW_SCALE = 2.5  # draw vehicles larger than life (x2.5) so they read in a 10 m room
# m: a click's ray passing this close to a vehicle picks it. Drawn x2.5, a vehicle reaches
# 2.5 (ARM + ROTOR_R) = 0.68 m from its centre, and a click between its arms, which the mesh's own
# raycast misses, must still pick it
PICK_RADIUS = 0.8
PARKED = (0.0, 0.0, -100.0)  # where a mesh's unused instances wait, out of sight
MIN_CAPACITY = 8


def capacity(n: int) -> int:
    """Instances a batched mesh keeps for n vehicles: the next power of two (at least 8)."""
    c = MIN_CAPACITY
    while c < n:
        c *= 2
    return c


def pick(origin, direction, ids: list[str], pos: np.ndarray, radius: float = PICK_RADIUS):
    """The vehicle whose position (``pos[i]`` for ``ids[i]``) lies nearest a click's ray within
    ``radius`` m, the nearest to the camera among those; None if the ray passes none."""
    if not ids:
        return None
    o = np.asarray(origin, dtype=float)
    d = np.asarray(direction, dtype=float)
    d = d / max(float(np.linalg.norm(d)), 1e-12)
    rel = np.asarray(pos, dtype=float) - o
    along = rel @ d
    miss = np.linalg.norm(rel - np.outer(along, d), axis=1)
    ok = (along > 0) & (miss <= radius)
    if not ok.any():
        return None
    i = int(np.flatnonzero(ok)[np.argmin(along[ok])])
    return ids[i]


def _corners(x0, y0, z0, x1, y1, z1) -> np.ndarray:
    """The 8 corners (8, 3) of an axis-aligned box: the bottom face, then the top, both
    counter-clockwise from (x0, y0)."""
    return np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y1, z0],
            [x0, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x1, y1, z1],
            [x0, y1, z1],
        ]
    )


def _box(cx, cy, cz, sx, sy, sz):
    """Vertices (8, 3) and faces (12, 3) of an axis-aligned box."""
    x0, x1 = cx - sx / 2, cx + sx / 2
    y0, y1 = cy - sy / 2, cy + sy / 2
    z0, z1 = cz - sz / 2, cz + sz / 2
    v = _corners(x0, y0, z0, x1, y1, z1)
    f = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ]
    )
    return v, f


def _disc(cx, cy, cz, r, h, n=16):
    """A flat cylinder (a rotor disc): vertices and faces."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)
    bot = np.column_stack([ring, np.full(n, cz - h / 2)])
    top = np.column_stack([ring, np.full(n, cz + h / 2)])
    v = np.vstack([bot, top, [[cx, cy, cz - h / 2], [cx, cy, cz + h / 2]]])
    cb, ct = 2 * n, 2 * n + 1
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + j], [i, n + j, n + i], [cb, j, i], [ct, n + i, n + j]]
    return v, np.array(f)


def quadrocopter_mesh(scale: float = DRAW_SCALE):
    """One quadrocopter in its body frame (x forward, z up): hub, two arms, four rotor discs, and
    a small nose block on the +x arm so the heading reads. Returns (vertices, faces)."""
    L = ARM * scale
    parts = [
        _box(0, 0, 0, 0.08 * scale, 0.08 * scale, 0.04 * scale),
        _box(0, 0, 0, 2 * L, 0.025 * scale, 0.02 * scale),
        _box(0, 0, 0, 0.025 * scale, 2 * L, 0.02 * scale),
        _box(L * 0.55, 0, 0.02 * scale, 0.05 * scale, 0.03 * scale, 0.03 * scale),
    ]
    for dx, dy in ((L, 0), (0, L), (-L, 0), (0, -L)):
        parts.append(_disc(dx, dy, 0.02 * scale, ROTOR_R * scale, 0.008 * scale))
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.vstack(verts).astype(np.float32), np.vstack(faces).astype(np.uint32)


def arena_edges(lo=ARENA_MIN, hi=ARENA_MAX) -> np.ndarray:
    """The 12 edges of the arena volume, (12, 2, 3)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    c = _corners(x0, y0, z0, x1, y1, z1)
    e = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4)]
    e += [(0, 4), (1, 5), (2, 6), (3, 7)]
    return np.array([[c[a], c[b]] for a, b in e], dtype=np.float32)


def net_lines(lo=ARENA_MIN, hi=ARENA_MAX, spacing: float = 1.0) -> np.ndarray:
    """A coarse mesh on the four side walls (the arena's safety nets), (K, 2, 3)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    segs = []
    zs = np.arange(z0 + spacing, z1, spacing)
    for z in zs:  # horizontal strands round the room
        segs += [
            [[x0, y0, z], [x1, y0, z]],
            [[x1, y0, z], [x1, y1, z]],
            [[x1, y1, z], [x0, y1, z]],
            [[x0, y1, z], [x0, y0, z]],
        ]
    for x in np.arange(x0 + spacing, x1, spacing):  # vertical strands
        segs += [[[x, y0, z0], [x, y0, z1]], [[x, y1, z0], [x, y1, z1]]]
    for y in np.arange(y0 + spacing, y1, spacing):
        segs += [[[x0, y, z0], [x0, y, z1]], [[x1, y, z0], [x1, y, z1]]]
    return np.array(segs, dtype=np.float32)


class ArenaScene:
    """Owns every scene handle. Call :meth:`update` from the render loop (inside atomic)."""

    def __init__(self, server, on_select=None):
        self.server = server
        self.on_select = on_select  # callable(vehicle_id) for clicks on a vehicle
        self.ids: list[str] = []
        self.show_ghosts = False
        self.show_trails = True
        self._verts, self._faces = quadrocopter_mesh()
        self._body = None
        self._ghost = None
        self._lost = None  # the translucent markers of lost vehicles
        self.lost_ids: list[str] = []
        self._label_text: dict[str, str] = {}
        self._labels: dict[str, object] = {}
        self._label_pos: dict[str, np.ndarray] = {}
        self._colors = np.zeros((0, 3), dtype=np.uint8)
        self._trail = None
        self._trail_versions: tuple = ()
        self._selected = None
        self._drawn_ids: list[str] = []  # live then lost, as in _drawn_pos
        self._drawn_pos = np.zeros((0, 3), dtype=np.float32)
        self._build_static()

        @server.scene.on_click()
        def _(ev) -> None:
            vid = pick(ev.ray_origin, ev.ray_direction, self._drawn_ids, self._drawn_pos)
            if vid is not None and self.on_select is not None:
                self.on_select(vid)

    def _build_static(self) -> None:
        sc = self.server.scene
        sc.set_up_direction("+z")
        # no shadow passes: a headless or software-rendered browser spends its frames on them
        sc.configure_default_lights(True, cast_shadow=False)
        sc.add_grid(
            "/arena/floor",
            width=ARENA_MAX[0] - ARENA_MIN[0],
            height=ARENA_MAX[1] - ARENA_MIN[1],
            plane="xy",
            cell_size=0.5,
            section_size=1.0,
            shadow_opacity=0.0,
            position=((ARENA_MIN[0] + ARENA_MAX[0]) / 2, (ARENA_MIN[1] + ARENA_MAX[1]) / 2, 0.0),
        )
        sc.add_line_segments(
            "/arena/volume",
            arena_edges(),
            colors=(60, 60, 60),
            thickness=3.0,
            thickness_units="screen",
        )
        sc.add_line_segments(
            "/arena/nets",
            net_lines(),
            colors=(185, 195, 205),
            thickness=1.0,
            thickness_units="screen",
        )
        sc.add_label(
            "/arena/label",
            "ETH Flying Machine Arena (10 x 10 x 10 m)",
            position=(ARENA_MIN[0], ARENA_MIN[1], ARENA_MAX[2] + 0.2),
        )
        cam = self.server.initial_camera
        cam.position = CAMERA_POSITION
        cam.look_at = CAMERA_LOOK_AT
        cam.fov = math.radians(CAMERA_FOV_DEG)
        cam.up = (0.0, 0.0, 1.0)

    # ---- vehicles -----------------------------------------------------------------------------
    def _rebuild(self, ids: list[str], pos, wxyz, colors, gpos, gwxyz) -> None:
        """The fleet outgrew the batched nodes: recreate them with room for more (arrays must
        keep their length), every instance past the fleet parked."""
        sc = self.server.scene
        for h in (self._body, self._ghost):
            if h is not None:
                h.remove()
        n = capacity(len(ids))
        pos, wxyz, colors, gpos, gwxyz = _padded(n, pos, wxyz, colors, gpos, gwxyz)
        self._body = sc.add_batched_meshes_simple(
            "/vehicles/bodies",
            self._verts,
            self._faces,
            batched_wxyzs=wxyz,
            batched_positions=pos,
            batched_colors=colors,
            lod="off",
            flat_shading=True,
            cast_shadow=False,
        )
        self._ghost = sc.add_batched_meshes_simple(
            "/vehicles/ghosts",
            self._verts,
            self._faces,
            batched_wxyzs=gwxyz,
            batched_positions=gpos,
            batched_colors=colors,
            opacity=0.3,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
            visible=self.show_ghosts,
        )
        self._colors = colors.copy()
        self._on_click(self._body, lambda: self.ids)
        self.ids = list(ids)

    def _on_click(self, handle, ids) -> None:
        """Clicks on an instance of ``handle``; ``ids()`` maps instance index to vehicle now."""

        @handle.on_click
        def _(ev) -> None:
            i = ev.instance_index
            now = ids()
            if self.on_select is None:
                return
            if i is not None and 0 <= i < len(now):
                self.on_select(now[i])
            elif i is None and ev.ray_origin is not None and ev.ray_direction is not None:
                # viser 1.1.1's client reports no instance when its hover outline (a child of
                # the mesh, left at the last hovered pose) is the nearest hit: pick from the ray
                vid = pick(ev.ray_origin, ev.ray_direction, self._drawn_ids, self._drawn_pos)
                if vid is not None:
                    self.on_select(vid)

    def _rebuild_lost(self, fleet: st.FleetState, lost: list[str]) -> None:
        """The lost set changed: one translucent batched node at their last known poses, updated
        in place while it has room."""
        self.lost_ids = list(lost)
        n = len(lost)
        pos = np.array([fleet.vehicles[vid].position() for vid in lost], np.float32).reshape(n, 3)
        wxyz = np.array([self._pose(fleet.vehicles[vid])[1] for vid in lost], np.float32)
        wxyz = wxyz.reshape(n, 4)
        if self._lost is not None and n <= len(self._lost.batched_positions):
            cap = len(self._lost.batched_positions)
            p, q = _padded(cap, pos, wxyz)
            self._lost.batched_positions = p
            self._lost.batched_wxyzs = q
            return
        if self._lost is not None:
            self._lost.remove()
        cap = capacity(n)
        pos, wxyz = _padded(cap, pos, wxyz)
        self._lost = self.server.scene.add_batched_meshes_simple(
            "/vehicles/lost",
            self._verts,
            self._faces,
            batched_wxyzs=wxyz,
            batched_positions=pos,
            batched_colors=np.tile(np.array(st.LOST_COLOR, dtype=np.uint8), (cap, 1)),
            opacity=0.5,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )
        self._on_click(self._lost, lambda: self.lost_ids)

    def _sync_labels(self, live: list[str], lost: list[str]) -> None:
        """One label per drawn vehicle: its ID, or "<id> LOST"."""
        sc = self.server.scene
        want = {vid: vid for vid in live} | {vid: f"{vid} LOST" for vid in lost}
        for vid in list(self._labels):
            if vid not in want:
                self._labels.pop(vid).remove()
                self._label_pos.pop(vid, None)
                self._label_text.pop(vid, None)
        for vid, text in want.items():
            if vid not in self._labels:
                self._labels[vid] = sc.add_label(
                    f"/vehicles/labels/{vid}", text, anchor="bottom-center", font_screen_scale=1.1
                )
                self._label_text[vid] = text
            elif self._label_text.get(vid) != text:
                self._labels[vid].text = text
                self._label_text[vid] = text

    @staticmethod
    def _pose(v: st.VehicleState) -> tuple[tuple, tuple]:
        """(position, unit wxyz) of a vehicle: truth if known, else its onboard estimate."""
        tr, tm = v.truth, v.telemetry
        if tr is not None:
            q = np.array((tr.qw, tr.qx, tr.qy, tr.qz))
            nq = float(np.linalg.norm(q))
            return (tr.x, tr.y, tr.z), tuple(q / nq) if nq > 0 else (1.0, 0.0, 0.0, 0.0)
        return (tm.x, tm.y, tm.z), st.roll_pitch_yaw_to_quat(tm.phi, tm.theta, tm.psi)

    def set_ghosts(self, on: bool) -> None:
        self.show_ghosts = bool(on)
        if self._ghost is not None:
            self._ghost.visible = self.show_ghosts

    def set_trails(self, on: bool) -> None:
        self.show_trails = bool(on)
        if self._trail is not None:
            self._trail.visible = self.show_trails

    def update(self, fleet: st.FleetState, now: float, trails: bool = True) -> None:
        """Push the fleet's current poses and colors to the scene; when ``trails``, also the
        trails and the ID labels (the caller sets it at its slower trail rate)."""
        drawn = [vid for vid in fleet.ids() if fleet.vehicles[vid].position() is not None]
        ids = [vid for vid in drawn if not fleet.vehicles[vid].lost]
        lost = [vid for vid in drawn if fleet.vehicles[vid].lost]
        lost_changed = lost != self.lost_ids
        if lost_changed:
            self._rebuild_lost(fleet, lost)
        lost_pos = np.array([fleet.vehicles[vid].position() for vid in lost], np.float32).reshape(
            len(lost), 3
        )
        if not ids:
            self._drawn_ids, self._drawn_pos = list(lost), lost_pos
            if self.ids:  # the last live vehicle went: its meshes stay, every instance parked
                cap = len(self._body.batched_positions)
                self._body.batched_positions = np.tile(np.float32(PARKED), (cap, 1))
                self._ghost.batched_positions = np.tile(np.float32(PARKED), (cap, 1))
                self.ids = []
                self._update_trails(fleet, [], now)
            if lost_changed:
                self._sync_labels([], lost)
                self._place_labels(fleet, lost, np.zeros((0, 3), dtype=np.float32))
            return
        n = len(ids)
        pos = np.zeros((n, 3), dtype=np.float32)
        wxyz = np.zeros((n, 4), dtype=np.float32)
        gpos = np.zeros((n, 3), dtype=np.float32)
        gwxyz = np.zeros((n, 4), dtype=np.float32)
        colors = np.zeros((n, 3), dtype=np.uint8)
        for i, vid in enumerate(ids):
            v = fleet.vehicles[vid]
            tm = v.telemetry
            pos[i], wxyz[i] = self._pose(v)
            if tm is not None:
                gpos[i] = (tm.x, tm.y, tm.z)
                gwxyz[i] = st.roll_pitch_yaw_to_quat(tm.phi, tm.theta, tm.psi)
            else:
                gpos[i], gwxyz[i] = pos[i], wxyz[i]
            colors[i] = st.phase_color(v.phase)
        self._drawn_ids = ids + lost
        self._drawn_pos = np.concatenate([pos, lost_pos])
        rebuilt = ids != self.ids
        if self._body is None or n > len(self._body.batched_positions):
            self._rebuild(ids, pos, wxyz, colors, gpos, gwxyz)
        else:
            self.ids = list(ids)
            cap = len(self._body.batched_positions)
            pos, wxyz, colors, gpos, gwxyz = _padded(cap, pos, wxyz, colors, gpos, gwxyz)
            self._body.batched_positions = pos
            self._body.batched_wxyzs = wxyz
            if not np.array_equal(colors, self._colors):
                self._body.batched_colors = colors
                self._ghost.batched_colors = colors
                self._colors = colors
            if self.show_ghosts or rebuilt:
                self._ghost.batched_positions = gpos
                self._ghost.batched_wxyzs = gwxyz
        if rebuilt or lost_changed:
            self._sync_labels(ids, lost)
        if not trails and not rebuilt and not lost_changed:
            return
        # labels and trails at the slower rate: 50 label moves are the costliest part of a frame
        # (one message each; batched meshes need one message for the whole fleet)
        self._place_labels(fleet, ids + lost, pos)
        self._update_trails(fleet, ids, now)

    def _place_labels(self, fleet: st.FleetState, vids: list[str], pos: np.ndarray) -> None:
        """Move each label above its vehicle; ``pos`` holds the first len(pos) of ``vids``."""
        lift = np.array([0.0, 0.0, 0.25 * DRAW_SCALE], dtype=np.float32)
        for i, vid in enumerate(vids):
            at = pos[i] if i < len(pos) else np.array(fleet.vehicles[vid].position(), np.float32)
            p = at + lift
            old = self._label_pos.get(vid)
            if old is None or float(np.abs(p - old).max()) > 0.01:
                self._labels[vid].position = p
                self._label_pos[vid] = p

    def _update_trails(self, fleet: st.FleetState, ids: list[str], now: float) -> None:
        versions = tuple(fleet.vehicles[vid].trail.version for vid in ids)
        if versions == self._trail_versions:
            return
        self._trail_versions = versions
        pts, cols = [], []
        for vid in ids:
            p, c = fleet.vehicles[vid].trail.segments(now)
            if len(p):
                pts.append(p)
                cols.append(c)
        # a fixed number of segments per fleet (padded with zero-length ones at a trail's head),
        # so the node is only recreated when the fleet changes, never as trails grow and shrink
        cap = sum(fleet.vehicles[vid].trail.capacity - 1 for vid in ids)
        P = np.zeros((cap, 2, 3), dtype=np.float32)
        C = np.zeros((cap, 2, 3), dtype=np.uint8)
        k = 0
        for p, c in zip(pts, cols, strict=True):
            m = min(len(p), cap - k)
            P[k : k + m] = p[:m]
            C[k : k + m] = c[:m]
            k += m
        if not cap:  # no live vehicle: no trail node
            if self._trail is not None:
                self._trail.remove()
                self._trail = None
            return
        if k < cap:
            P[k:] = P[k - 1, 1] if k else (0.0, 0.0, -1.0)
            C[k:] = C[k - 1] if k else 0
        if self._trail is None or len(P) != len(self._trail.points):
            if self._trail is not None:
                self._trail.remove()
            self._trail = self.server.scene.add_line_segments(
                "/vehicles/trails",
                P,
                colors=C,
                thickness=3.0,
                thickness_units="screen",
                visible=self.show_trails,
            )
        else:
            self._trail.points = P
            self._trail.colors = C


def _padded(n: int, pos, wxyz, colors=None, gpos=None, gwxyz=None) -> tuple:
    """The per-instance arrays grown to n rows: the instances past the fleet parked, level."""
    k = len(pos)
    out = []
    for a, fill in ((pos, PARKED), (wxyz, (1.0, 0.0, 0.0, 0.0)), (colors, (0, 0, 0)),
                    (gpos, PARKED), (gwxyz, (1.0, 0.0, 0.0, 0.0))):  # fmt: skip
        if a is None:
            continue
        b = np.empty((n, a.shape[1]), dtype=a.dtype)
        b[:k] = a
        b[k:] = fill
        out.append(b)
    return tuple(out)
