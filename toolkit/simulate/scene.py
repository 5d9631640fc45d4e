"""A procedural street as triangle meshes with a class and an instance id per triangle.

Everything here lives in the **street frame**: x along the street (metres from its start), y to
the left of the driving direction, z up, the road surface at z = 0. :mod:`.campaign` maps it to
the manifest's world (UTM-like) coordinates.

Cross-section of one side of the street (mirrored on the other side)::

    |y| 0 .. 3.5    road, two lanes (the van drives in the right lane at y = -1.75)
    |y| 3.5 .. 5.5  road, parking strip (parked cars at |y| = 4.5, cyclists near y = +-3)
    |y| 5.5         curb (0.12 m, part of the sidewalk)
    |y| 5.5 .. 8    sidewalk (poles and signs near the curb, pedestrians)
    |y| 8 .. 11.5+  terrain (front gardens with trees), fences and low walls at |y| = 10.5
    |y| >= 11.5     building facades (with set-back ground floors), walls in the gaps

A :class:`Mesh` is plain arrays (vertices, triangles, per-triangle trainId, instance, albedo,
laser reflectance and a crown flag), so scenes are cheap to rebuild from a seed in any worker.

>>> scene = build_static_scene(StreetLayout(length=40.0), seed=1)
>>> bool((scene.label == 5).any()), bool(scene.crown.any())     # poles and tree crowns exist
(True, True)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Cityscapes trainIds used by the simulator (the label table itself lives in toolkit.labels).
ROAD, SIDEWALK, BUILDING, WALL, FENCE, POLE, LIGHT, SIGN, VEGETATION, TERRAIN, SKY = range(11)
PERSON, RIDER, CAR, BICYCLE = 11, 12, 13, 18

# Base albedo (RGB 0..255) of each class for the photos and laser reflectance (0..1).
ALBEDO = {
    ROAD: (88, 86, 90), SIDEWALK: (160, 152, 146), BUILDING: (186, 160, 128), WALL: (150, 138, 120),
    FENCE: (120, 96, 70), POLE: (110, 112, 118), LIGHT: (40, 40, 36), SIGN: (230, 230, 235),
    VEGETATION: (62, 112, 40), TERRAIN: (120, 160, 70), PERSON: (70, 60, 110), RIDER: (150, 50, 40),
    CAR: (140, 20, 30), BICYCLE: (30, 30, 30),
}
REFLECTANCE = {
    ROAD: 0.18, SIDEWALK: 0.35, BUILDING: 0.45, WALL: 0.40, FENCE: 0.30, POLE: 0.50, LIGHT: 0.25,
    SIGN: 0.95, VEGETATION: 0.30, TERRAIN: 0.38, PERSON: 0.30, RIDER: 0.30, CAR: 0.55, BICYCLE: 0.35,
}


@dataclass
class Mesh:
    """Triangles with per-triangle attributes (street or object frame, float64 vertices)."""

    vertices: np.ndarray                 # (n, 3) float64
    triangles: np.ndarray                # (m, 3) int64
    label: np.ndarray                    # (m,) uint8 trainId
    instance: np.ndarray                 # (m,) uint32 (0 = stuff)
    albedo: np.ndarray                   # (m, 3) uint8
    reflectance: np.ndarray              # (m,) float32
    crown: np.ndarray                    # (m,) bool: porous to the laser (tree crowns)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        centre = 0.5 * (lo + hi)
        return centre, float(np.linalg.norm(self.vertices - centre, axis=1).max())

    def subset(self, mask: np.ndarray) -> "Mesh":
        """The triangles where ``mask`` holds (vertices are kept whole)."""
        return Mesh(self.vertices, self.triangles[mask], self.label[mask], self.instance[mask],
                    self.albedo[mask], self.reflectance[mask], self.crown[mask])

    @staticmethod
    def concatenate(meshes: list["Mesh"]) -> "Mesh":
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(np.concatenate([m.vertices for m in meshes]),
                    np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]),
                    np.concatenate([m.label for m in meshes]), np.concatenate([m.instance for m in meshes]),
                    np.concatenate([m.albedo for m in meshes]), np.concatenate([m.reflectance for m in meshes]),
                    np.concatenate([m.crown for m in meshes]))


class MeshBuilder:
    """Collects primitives; :meth:`build` returns one :class:`Mesh`."""

    def __init__(self):
        self._v, self._f, self._attr = [], [], []
        self._nv = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray, label: int, instance: int = 0,
            albedo=None, crown: bool = False, reflectance: float | None = None) -> None:
        vertices = np.asarray(vertices, dtype=np.float64)
        triangles = np.asarray(triangles, dtype=np.int64)
        self._v.append(vertices)
        self._f.append(triangles + self._nv)
        self._nv += len(vertices)
        alb = ALBEDO.get(label, (128, 128, 128)) if albedo is None else albedo
        refl = REFLECTANCE.get(label, 0.3) if reflectance is None else reflectance
        self._attr.append((len(triangles), label, instance, tuple(int(c) for c in alb), refl, crown))

    def box(self, centre, size, label, instance=0, yaw=0.0, **kw) -> None:
        """An oriented box: ``size`` = (length along its x, width, height), rotated by ``yaw``."""
        sx, sy, sz = (0.5 * np.asarray(size, dtype=np.float64))
        corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
        self.add(_yaw(corners, yaw) + np.asarray(centre, dtype=np.float64), _BOX_FACES, label, instance, **kw)

    def quad(self, corners, label, instance=0, **kw) -> None:
        """A planar quad from 4 corners given in order around it."""
        self.add(np.asarray(corners, dtype=np.float64), [[0, 1, 2], [0, 2, 3]], label, instance, **kw)

    def rect_z(self, x0, x1, y0, y1, z, label, instance=0, **kw) -> None:
        """A horizontal rectangle at height z."""
        self.quad([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], label, instance, **kw)

    def cylinder(self, base, radius, height, label, instance=0, segments=8, **kw) -> None:
        a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(segments)], axis=1)
        v = np.concatenate([ring, ring + [0, 0, height], [[0, 0, 0], [0, 0, height]]]) + np.asarray(base, float)
        i = np.arange(segments)
        j = (i + 1) % segments
        side = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
        caps = np.concatenate([np.stack([np.full(segments, 2 * segments), j, i], 1),
                               np.stack([np.full(segments, 2 * segments + 1), i + segments, j + segments], 1)])
        self.add(v, np.concatenate([side, caps]), label, instance, **kw)

    def ellipsoid(self, centre, radii, label, instance=0, rings=6, segments=10, rng=None, **kw) -> None:
        """A closed low-poly ellipsoid; ``rng`` jitters its radius per vertex (lumpy crowns)."""
        th = np.linspace(0.0, np.pi, rings + 1)[1:-1]
        ph = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
        T, P = np.meshgrid(th, ph, indexing="ij")
        unit = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
        unit = np.concatenate([unit, [[0, 0, 1], [0, 0, -1]]])
        scale = 1.0 if rng is None else rng.uniform(0.85, 1.1, size=(len(unit), 1))
        v = unit * scale * np.asarray(radii, float) + np.asarray(centre, float)
        faces = []
        nr = rings - 1
        for r in range(nr - 1):
            for s in range(segments):
                a, b = r * segments + s, r * segments + (s + 1) % segments
                c, d = a + segments, b + segments
                faces += [[a, b, d], [a, d, c]]
        top, bottom = nr * segments, nr * segments + 1
        for s in range(segments):
            faces.append([top, (s + 1) % segments, s])
            faces.append([bottom, (nr - 1) * segments + s, (nr - 1) * segments + (s + 1) % segments])
        self.add(v, np.asarray(faces), label, instance, **kw)

    def build(self) -> Mesh:
        if not self._v:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.uint8),
                        np.zeros(0, np.uint32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32),
                        np.zeros(0, bool))
        counts = np.array([a[0] for a in self._attr])
        rep = lambda k, dt: np.repeat(np.array([a[k] for a in self._attr], dtype=dt), counts, axis=0)
        return Mesh(np.concatenate(self._v), np.concatenate(self._f), rep(1, np.uint8), rep(2, np.uint32),
                    rep(3, np.uint8), rep(4, np.float32), rep(5, bool))


_BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                       [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def _yaw(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T


# -- the static street -------------------------------------------------------------------------

ROAD_HALF = 5.5
LANE = 1.75
PARKING = 4.5
CURB = 0.12
SIDEWALK_OUT = 8.0
GARDEN_EDGE = 10.5
FACADE = 11.5
SIDE_ROAD_LENGTH = 40.0


@dataclass(frozen=True)
class StreetLayout:
    """Shape of the street: length, crossings and how densely it is furnished."""

    length: float = 200.0            # m
    crossings: tuple = ()            # x positions of side streets (7 m wide), e.g. (100.0,)
    tree_spacing: float = 14.0       # m between trees (per side, jittered)
    pole_spacing: float = 25.0       # m between street lamps
    sign_spacing: float = 45.0       # m between traffic signs
    fence_fraction: float = 0.4      # share of garden edges with a fence (the rest: walls or open)
    fence_lattice: bool = False      # fences are see-through lattices: the laser passes them like a
                                     # crown (label_policy), cameras see them solid and label what
                                     # lies behind "fence" (few true fence returns, many false ones)
    fence_height: float = 1.2        # m
    fence_slat_pitch: float = 0.0    # m; > 0: picket fences of slats (a third of it wide), 0: boards
    wall_height: float = 0.8         # m (low garden walls)
    margin: float = 30.0             # extra road beyond both ends (the van starts inside the street)
    # Detail that real streets have and the plain presets lack (all off by default, so the presets'
    # scenes stay as they are; each draws from its own random stream). See :func:`realistic`.
    facade_detail: bool = False      # pilasters, window sills, balconies, cornices, shop awnings, door steps
    furniture: float = 0.0           # street furniture groups per 100 m and side: bollard rows, sign posts
                                     # of several kinds (one or two plates, several heights and sizes)
    hedges: float = 0.0              # share of the open garden edges with a hedge; bushes in the gardens
    terrain_roughness: float = 0.0   # m: amplitude of bumps of the gardens' ground (a 1 m heightfield)
    road_roughness: float = 0.0      # m: bumps of the road surface and a camber of that size to the gutters
    road_crossfall: float = 0.0      # share (0.025 = 2.5 %, the usual design value): the road falls by this
                                     # much per metre from the crown to the gutters (on top of the camber above)
    foliage: float = 0.0             # > 0: hedges and bushes are opaque foliage surfaces with relief at several
                                     # scales and irregular tops (:func:`_foliage_hedge`) instead of porous
                                     # boxes and ellipsoids, and this share of the sidewalk's outer edge is
                                     # lined by such a hedge (the front hedges of a residential street)
    kerb_follows_road: bool = False  # the kerb stands CURB above the (cambered) gutter, not above z = 0, and the
                                     # sidewalk rises 2 % away from it: sidewalk and road crown about level
    verges: float = 0.0              # share of the street (runs of 5-30 m) with a grass verge (terrain, 1-2.2 m
                                     # wide) between the kerb and the footway (with kerb_follows_road)
    terrain_relief: float = 0.0      # m: unevenness of the gardens' ground at the scale of metres (slopes,
                                     # mounds, hollows; may lie below the sidewalk), on top of terrain_roughness

    def occupied(self, x: np.ndarray, half: float = 7.0) -> np.ndarray:
        """True where x lies within ``half`` metres of a crossing's centre line."""
        x = np.asarray(x, dtype=np.float64)
        out = np.zeros(x.shape, bool)
        for xc in self.crossings:
            out |= np.abs(x - xc) < half
        return out


def _intervals(x0: float, x1: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """[x0, x1] minus the given (a, b) intervals."""
    parts = [(x0, x1)]
    for a, b in cuts:
        nxt = []
        for p, q in parts:
            if b <= p or a >= q:
                nxt.append((p, q))
                continue
            if a > p:
                nxt.append((p, a))
            if b < q:
                nxt.append((b, q))
        parts = nxt
    return [(p, q) for p, q in parts if q - p > 1e-6]


class _Ids:
    def __init__(self, start: int):
        self.next = start

    def __call__(self) -> int:
        self.next += 1
        return self.next


def build_static_scene(layout: StreetLayout, seed: int) -> Mesh:
    """The part of the street that is the same in every campaign (deterministic in ``seed``)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5CE7E]))
    b = MeshBuilder()
    ids = _Ids(0)
    x0, x1 = -layout.margin, layout.length + layout.margin
    cross_cut = [(xc - ROAD_HALF, xc + ROAD_HALF) for xc in layout.crossings]
    corner_cut = [(xc - ROAD_HALF - 2.5, xc + ROAD_HALF + 2.5) for xc in layout.crossings]
    # Road (with faint lane markings painted in the photos, see cameras.py).
    camber = road_camber(layout)
    if layout.road_roughness > 0:
        _rough_ground(b, _detail_rng(seed, 5, 1.0), x0, x1, -ROAD_HALF, ROAD_HALF, 0.0, layout.road_roughness,
                      label=ROAD, camber=camber, floor=-3.0 * layout.road_roughness)
    else:
        b.rect_z(x0, x1, -ROAD_HALF, ROAD_HALF, 0.0, ROAD)
    for side in (-1.0, 1.0):
        for p, q in _intervals(x0, x1, cross_cut):
            yi, yo = side * ROAD_HALF, side * SIDEWALK_OUT
            # Curb face (sidewalk class, as in Cityscapes) and the sidewalk surface.
            zb = -camber if camber else 0.0
            if layout.kerb_follows_road:
                # The kerb stands CURB above the gutter; the sidewalk rises 2 % away from it.
                zi, zo = sidewalk_z(layout, ROAD_HALF), sidewalk_z(layout, SIDEWALK_OUT)
                b.quad([[p, yi, zb], [q, yi, zb], [q, yi, zi], [p, yi, zi]], SIDEWALK)
                verges = _verges(_detail_rng(seed, 9, side), layout, p, q) if layout.verges > 0 else []
                for a, c in _intervals(p, q, [(u, w) for u, w, _ in verges]):
                    b.quad([[a, yi, zi], [c, yi, zi], [c, yo, zo], [a, yo, zo]], SIDEWALK)
                for a, c, wv in verges:
                    # A grass verge between the kerb and the footway (a little below the kerb's top).
                    ym = side * (ROAD_HALF + wv)
                    zm = float(sidewalk_z(layout, ROAD_HALF + wv))
                    _rough_ground(b, _detail_rng(seed, 10, side * (1 + a)), a, c, min(yi, ym), max(yi, ym),
                                  0.0, 0.03, step=0.5, floor=-0.05, slope=(zi - 0.04, zm - 0.04, yi, ym))
                    b.quad([[a, ym, zm], [c, ym, zm], [c, yo, zo], [a, yo, zo]], SIDEWALK)
            else:
                b.quad([[p, yi, zb], [q, yi, zb], [q, yi, CURB], [p, yi, CURB]], SIDEWALK)
                b.rect_z(p, q, min(yi, yo), max(yi, yo), CURB, SIDEWALK)
        for p, q in _intervals(x0, x1, corner_cut):
            yi, yo = side * SIDEWALK_OUT, side * (FACADE + 6.0)
            zg = sidewalk_z(layout, SIDEWALK_OUT) - 0.02 if layout.kerb_follows_road else 0.10
            if layout.terrain_roughness > 0 or layout.terrain_relief > 0:
                _rough_ground(b, _detail_rng(seed, 1, side), p, q, min(yi, yo), max(yi, yo), zg,
                              layout.terrain_roughness, relief=layout.terrain_relief,
                              relief_rng=_detail_rng(seed, 8, side) if layout.terrain_relief > 0 else None)
            else:
                b.rect_z(p, q, min(yi, yo), max(yi, yo), 0.10, TERRAIN)
        for xc in layout.crossings:
            # Side road and its sidewalks, running away from the main street.
            ya, yb = side * ROAD_HALF, side * SIDE_ROAD_LENGTH
            b.rect_z(xc - ROAD_HALF, xc + ROAD_HALF, min(ya, yb), max(ya, yb), 0.0, ROAD)
            for s0, s1 in ((xc - ROAD_HALF - 2.5, xc - ROAD_HALF), (xc + ROAD_HALF, xc + ROAD_HALF + 2.5)):
                ys = side * SIDEWALK_OUT
                b.rect_z(s0, s1, min(ya, yb), max(ya, yb), CURB, SIDEWALK)
                xe = s1 if s1 <= xc else s0
                b.quad([[xe, ys, 0.0], [xe, yb, 0.0], [xe, yb, CURB], [xe, ys, CURB]], SIDEWALK)
            # Traffic lights at the corners.
            for xl in (xc - ROAD_HALF - 0.6, xc + ROAD_HALF + 0.6):
                inst = ids()
                zs = min(float(sidewalk_z(layout, ROAD_HALF + 0.6)), CURB)
                base = [xl, side * (ROAD_HALF + 0.6), zs]
                b.cylinder(base, 0.07, 3.4 + (CURB - zs), POLE, inst)
                b.box([xl, side * (ROAD_HALF + 0.6) - side * 0.0, CURB + 3.0], [0.3, 0.3, 0.9], LIGHT, ids())
        _buildings(b, ids, rng, layout, side, x0, x1, _detail_rng(seed, 2, side) if layout.facade_detail else None)
        frng = _detail_rng(seed, 6, side) if layout.foliage > 0 else None
        _garden_edges(b, ids, rng, layout, side, x0, x1, _detail_rng(seed, 3, side) if layout.hedges > 0 else None,
                      frng)
        if frng is not None:
            _front_hedges(b, ids, _detail_rng(seed, 7, side), frng, layout, side, x0, x1)
        _trees(b, ids, rng, layout, side)
        _poles_and_signs(b, ids, rng, layout, side)
        if layout.furniture > 0:
            _furniture(b, ids, _detail_rng(seed, 4, side), layout, side)
    return b.build()


def _detail_rng(seed: int, what: int, side: float) -> np.random.Generator:
    """The random stream of one kind of detail on one side (independent of the plain scene's)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0xDE7A, what, int(side > 0)]))


SIDEWALK_SLOPE = 0.02                # the sidewalk's rise away from the kerb (kerb_follows_road)


def road_camber(layout: "StreetLayout") -> float:
    """How far the road's gutters lie below its crown (m; 0 for a flat road)."""
    return layout.road_roughness + layout.road_crossfall * ROAD_HALF if layout.road_roughness > 0 else 0.0


def sidewalk_z(layout: "StreetLayout", y) -> np.ndarray:
    """Height of the sidewalk's surface at lateral distance |y| from the centre line."""
    y = np.abs(np.asarray(y, dtype=np.float64))
    if not layout.kerb_follows_road:
        return np.full(y.shape, CURB)
    return CURB - road_camber(layout) + SIDEWALK_SLOPE * (y - ROAD_HALF)


def _rough_ground(b, rng, x0, x1, y0, y1, z, amp, step: float = 1.0, label: int = TERRAIN, camber: float = 0.0,
                  floor: float = -0.05, relief: float = 0.0, relief_rng=None, slope=None):
    """Ground as a triangulated heightfield: smooth bumps of about ``amp`` metres (never below
    ``z + floor``), lowered by ``camber`` towards |y| = max(|y0|, |y1|); ``relief``: a further
    smooth unevenness of that standard deviation over about 8 m (drawn from ``relief_rng``; it
    may go 2.5 ``relief`` below ``z``)."""
    nx, ny = max(2, int(np.ceil((x1 - x0) / step)) + 1), max(2, int(np.ceil((y1 - y0) / step)) + 1)
    xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
    coarse = rng.normal(0.0, 1.0, (nx // 4 + 2, ny // 4 + 2))
    from scipy.ndimage import zoom
    field = zoom(coarse, ((nx + 3) / coarse.shape[0], (ny + 3) / coarse.shape[1]), order=1)[:nx, :ny]
    h = z + amp * (0.7 * field + 0.3 * rng.normal(0.0, 1.0, (nx, ny)))
    h = np.maximum(h, z + floor)
    if relief > 0:
        h = np.maximum(h + _field(relief_rng, (nx, ny), (8.0 / step,), (relief,)), z - 2.5 * relief)
    if slope is not None:
        # A ground that runs from height za at y = ya to zb at y = yb (linear across).
        za, zb, ya, yb = slope
        h = h + (za + (zb - za) * (ys[None, :] - ya) / (yb - ya))
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    if camber:
        h = h - camber * np.abs(Y) / max(abs(y0), abs(y1))
    v = np.stack([X.ravel(), Y.ravel(), h.ravel()], axis=1)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    tri = np.concatenate([np.stack([a, a + ny, a + ny + 1], 1), np.stack([a, a + ny + 1, a + 1], 1)])
    b.add(v, tri, label)


def _field(rng, shape, cells, amps) -> np.ndarray:
    """A random relief on a grid of ``shape``: the sum of smooth fields, each of about ``cells``
    grid cells per bump (bilinearly upsampled normal noise; 1 or less: noise per vertex) and
    standard deviation ``amp``."""
    from scipy.ndimage import zoom
    out = np.zeros(shape)
    for cell, amp in zip(cells, amps):
        if cell <= 1:
            out += amp * rng.normal(0.0, 1.0, shape)
            continue
        coarse = rng.normal(0.0, 1.0, tuple(max(2, int(np.ceil(n / cell)) + 2) for n in shape))
        f = zoom(coarse, tuple((n + 2 * cell) / c for n, c in zip(shape, coarse.shape)), order=1)
        out += amp * f[:shape[0], :shape[1]] / max(float(f.std()), 1e-9)
    return out


def _grid_triangles(nx: int, nu: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(nu - 1), indexing="ij")
    a = (i * nu + j).ravel()
    return np.concatenate([np.stack([a, a + nu, a + nu + 1], 1), np.stack([a, a + nu + 1, a + 1], 1)])


FOLIAGE_STEP = 0.15                  # m: grid of the foliage surfaces (finer than the 10 cm thinning's neighbourhoods)
FOLIAGE_RELIEF = ((8.0, 0.15), (2.5, 0.10), (1.0, 0.05))   # (grid cells per bump, m): the relief's scales


def _foliage_hedge(b, frng, p, q, w0, hw, hh, side, inst, ground: float = 0.1):
    """An opaque hedge along x in [p, q]: its street face at |y| = ``w0``, ``hw`` deep, about ``hh``
    high with a top that rises and falls along it; front, rounded top and back carry a relief of
    several scales (leaf clusters, gaps, twigs) along their normals. All vegetation."""
    r = min(0.25, 0.4 * hw, 0.4 * hh)
    a = np.linspace(0.0, np.pi / 2, 4)
    # Cross-section (w into the hedge, z up) and its outward normals: up the front, over the top, down the back.
    prof = np.concatenate([[[0.0, 0.0]], np.stack([r - r * np.cos(a), hh - r + r * np.sin(a)], 1),
                           np.stack([hw - r + r * np.sin(a), hh - r + r * np.cos(a)], 1), [[hw, 0.0]]])
    seg = np.linalg.norm(np.diff(prof, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0.0, s[-1], max(4, int(np.ceil(s[-1] / FOLIAGE_STEP)) + 1))
    w, z = np.interp(u, s, prof[:, 0]), np.interp(u, s, prof[:, 1])
    tw, tz = np.gradient(w), np.gradient(z)
    nw, nz = -tz, tw                                       # the tangent turned outwards (front: -w)
    norm = np.maximum(np.hypot(nw, nz), 1e-9)
    nw, nz = nw / norm, nz / norm
    xs = np.linspace(p, q, max(2, int(np.ceil((q - p) / FOLIAGE_STEP)) + 1))
    top = 1.0 + _field(frng, (len(xs), 1), (20.0,), (0.15,))[:, 0]      # the top rises and falls (15 %)
    rel = _field(frng, (len(xs), len(u)), *zip(*FOLIAGE_RELIEF))
    W = w[None, :] + nw[None, :] * rel
    Z = z[None, :] * np.clip(top, 0.6, 1.4)[:, None] + nz[None, :] * rel
    X = np.broadcast_to(xs[:, None], W.shape)
    v = np.stack([X.ravel(), side * (w0 + W.ravel()), ground + np.maximum(Z.ravel(), -0.05)], axis=1)
    b.add(v, _grid_triangles(len(xs), len(u)), VEGETATION, inst)


def _foliage_bush(b, frng, centre, radii, inst):
    """An opaque bush: an ellipsoid of ``radii`` whose radius carries a relief of several scales."""
    rings, segments = 12, 20
    th = np.linspace(0.0, np.pi, rings + 1)
    ph = np.linspace(0.0, 2 * np.pi, segments + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    scale = 1.0 + _field(frng, T.shape, (4.0, 1.0), (0.12, 0.05))
    scale[:, -1] = scale[:, 0]                              # closed along the seam
    unit = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1)
    v = (unit * np.clip(scale, 0.6, 1.4)[..., None] * np.asarray(radii, float)).reshape(-1, 3) + np.asarray(centre)
    b.add(v, _grid_triangles(rings + 1, segments + 1), VEGETATION, inst)


def _verges(vrng, layout, p, q) -> list[tuple[float, float, float]]:
    """(start, end, width) of the grass verges along the sidewalk interval [p, q]."""
    out, x = [], p
    while x < q:
        run = vrng.uniform(5.0, 30.0)
        width = vrng.uniform(1.0, 2.2)
        if vrng.random() < layout.verges and min(x + run, q) - x > 1.0:
            out.append((x, min(x + run, q), width))
        x += run + vrng.uniform(0.0, 2.0)
    return out


def _front_hedges(b, ids, hrng, frng, layout, side, x0, x1):
    """Hedges along the sidewalk's outer edge (a share ``layout.foliage`` of it, in runs of 4-25 m);
    of the other runs the same share gets a loose row of bushes in the front yard."""
    cut = [(xc - ROAD_HALF - 2.5, xc + ROAD_HALF + 2.5) for xc in layout.crossings]
    x = x0
    while x < x1:
        run = hrng.uniform(4.0, 25.0)
        hedge = hrng.random() < layout.foliage
        hh, hw = hrng.uniform(0.8, 2.2), hrng.uniform(0.5, 1.3)
        for p, q in _intervals(x, min(x + run, x1), cut):
            if hedge and q - p > 1.0:
                _foliage_hedge(b, frng, p, q, SIDEWALK_OUT + hrng.uniform(0.0, 0.3), hw, hh, side, ids())
            elif not hedge and hrng.random() < layout.foliage:
                # Shrubs instead: a loose row of bushes in the front yard.
                for xb in np.arange(p + hrng.uniform(0.3, 1.5), q - 0.3, hrng.uniform(1.2, 3.0)):
                    r = hrng.uniform(0.4, 1.1)
                    _foliage_bush(b, frng, [xb, side * (SIDEWALK_OUT + r + hrng.uniform(0.1, 1.0)), 0.1 + 0.5 * r],
                                  [r, r * hrng.uniform(0.7, 1.2), 0.8 * r], ids())
        x += run + hrng.uniform(0.0, 3.0)


def _facade_detail(b, drng, p, q, yf, side, height, ground, inst, albedo):
    """Things that stand out of a façade: pilasters, sills under windows, balconies with railings,
    a cornice, a shop awning or door steps on the ground floor (all building, as in Cityscapes)."""
    out = lambda d: yf - side * d / 2          # centre y of something ``d`` deep on the street side
    floors = np.arange(max(ground, 3.2) + 0.9, height - 1.0, 3.0)
    for x in np.arange(p + drng.uniform(0.5, 2.0), q - 0.3, drng.uniform(3.5, 6.0)):
        b.box([x, out(0.15), height / 2], [0.35, 0.15, height], BUILDING, inst, albedo=albedo)
    pitch = drng.uniform(1.8, 2.8)
    for z in floors:
        for x in np.arange(p + pitch / 2, q - 0.6, pitch):
            b.box([x, out(0.12), z], [1.1, 0.12, 0.08], BUILDING, inst, albedo=albedo)
    if len(floors) and drng.random() < 0.5:
        for z in floors[1::2]:
            w = min(q - p - 1.0, drng.uniform(2.5, 4.5))
            if w < 1.5:
                continue
            xc = drng.uniform(p + w / 2 + 0.3, q - w / 2 - 0.3) if q - p > w + 0.6 else (p + q) / 2
            depth = drng.uniform(0.8, 1.4)
            b.box([xc, out(depth), z - 0.85], [w, depth, 0.15], BUILDING, inst, albedo=albedo)
            b.box([xc, yf - side * (depth - 0.03), z - 0.3], [w, 0.05, 1.0], BUILDING, inst, albedo=albedo)
    b.box([(p + q) / 2, out(0.45), height - 0.25], [q - p, 0.45, 0.5], BUILDING, inst, albedo=albedo)
    if drng.random() < 0.4:
        w = min(q - p - 0.5, drng.uniform(3.0, 8.0))
        if w > 1.0:
            b.box([(p + q) / 2, out(1.4), 2.9], [w, 1.4, 0.08], BUILDING, inst, albedo=albedo)
    for x in drng.uniform(p + 0.8, max(p + 0.9, q - 0.8), int(drng.integers(0, 3))):
        b.box([x, out(0.6), 0.08], [1.4, 0.6, 0.16], BUILDING, inst, albedo=albedo)


def _furniture(b, ids, drng, layout, side):
    """Bollard rows near the curb and sign posts of several kinds (heights, plate sizes, one or two
    plates, some at the building side of the sidewalk)."""
    n = drng.poisson(layout.furniture * layout.length / 100.0)
    for x in np.sort(drng.uniform(0.0, layout.length, n)):
        if layout.occupied(np.array([x]), ROAD_HALF + 2.5)[0]:
            continue
        if drng.random() < 0.45:
            r, h = drng.uniform(0.06, 0.12), drng.uniform(0.7, 1.1)
            y = side * (ROAD_HALF + drng.uniform(0.25, 0.5))
            for k in range(int(drng.integers(2, 7))):
                zs = float(sidewalk_z(layout, y))
                b.cylinder([x + 1.3 * k, y, zs], r, h, POLE, ids(), segments=8)
        else:
            y = side * drng.choice([ROAD_HALF + drng.uniform(0.3, 0.7), SIDEWALK_OUT - drng.uniform(0.2, 0.5)])
            h = drng.uniform(1.9, 3.3)
            zs = min(float(sidewalk_z(layout, y)), CURB)
            b.cylinder([x, y, zs], drng.uniform(0.03, 0.06), h + (CURB - zs), POLE, ids(), segments=6)
            for k in range(int(drng.integers(1, 3))):
                size = drng.uniform(0.35, 0.9)
                tall = size * drng.choice([0.5, 1.0, 1.4])
                b.box([x, y, CURB + h - k * (tall + 0.1) - tall / 2 + 0.1], [0.03, size, tall], SIGN, ids(),
                      yaw=drng.choice([0.0, np.pi / 2, np.pi]) + drng.uniform(-0.2, 0.2))


def _buildings(b, ids, rng, layout, side, x0, x1, drng=None):
    x = x0
    keep_out = [(xc - ROAD_HALF - 3.0, xc + ROAD_HALF + 3.0) for xc in layout.crossings]
    while x < x1:
        width = rng.uniform(9.0, 22.0)
        gap = rng.choice([0.0, 0.0, rng.uniform(2.0, 6.0)])
        parts = _intervals(x, min(x + width, x1), keep_out)
        for p, q in parts:
            inst = ids()
            recess = rng.choice([0.0, 0.0, rng.uniform(0.3, 1.5)])
            height = rng.uniform(8.0, 20.0)
            depth = 10.0
            yf = side * (FACADE + recess)
            albedo = tuple(int(c) for c in np.clip(np.array(ALBEDO[BUILDING]) + rng.integers(-40, 40, 3), 20, 240))
            arcade = rng.random() < 0.3
            ground = 3.2 if arcade else 0.0
            if arcade:
                # Set-back ground floor (an arcade / shop front recess).
                b.box([(p + q) / 2, yf + side * (depth / 2 + 1.2), ground / 2], [q - p, depth, ground],
                      BUILDING, inst, albedo=albedo)
            b.box([(p + q) / 2, yf + side * depth / 2, ground + (height - ground) / 2],
                  [q - p, depth, height - ground], BUILDING, inst, albedo=albedo)
            if drng is not None and q - p > 2.0:
                _facade_detail(b, drng, p, q, yf, side, height, ground, inst, albedo)
        x += width
        if gap > 0 and x < x1 and not layout.occupied(np.array([x + gap / 2]), ROAD_HALF + 3.0 + gap)[0]:
            # A garden wall closes the gap between two buildings.
            b.box([x + gap / 2, side * (FACADE + 0.15), 1.0], [gap, 0.3, 2.0], WALL, ids())
        x += gap


def _garden_edges(b, ids, rng, layout, side, x0, x1, drng=None, frng=None):
    x = x0
    corner_cut = [(xc - ROAD_HALF - 3.0, xc + ROAD_HALF + 3.0) for xc in layout.crossings]
    while x < x1:
        run = rng.uniform(6.0, 20.0)
        kind = rng.random()
        for p, q in _intervals(x, min(x + run, x1), corner_cut):
            if kind < layout.fence_fraction:
                fh = layout.fence_height
                if layout.fence_slat_pitch > 0:
                    # Picket fence: slats a third of the pitch wide. Pulses pass the gaps; the
                    # cameras barely resolve them, so the segmenter smears fence over the gaps.
                    inst = ids()
                    pitch = layout.fence_slat_pitch
                    for xs in np.arange(p + pitch / 2, q, pitch):
                        b.box([xs, side * GARDEN_EDGE, 0.1 + fh / 2], [pitch / 3, 0.03, fh], FENCE, inst,
                              crown=layout.fence_lattice)
                else:
                    b.box([(p + q) / 2, side * GARDEN_EDGE, 0.1 + fh / 2], [q - p, 0.05, fh], FENCE, ids(),
                          crown=layout.fence_lattice)
            elif kind < layout.fence_fraction + 0.2:
                wh = layout.wall_height
                b.box([(p + q) / 2, side * GARDEN_EDGE, 0.1 + wh / 2], [q - p, 0.25, wh], WALL, ids())
            elif drng is not None and drng.random() < layout.hedges:
                # A hedge: a porous block of foliage (the laser enters it like a crown), or with
                # ``foliage`` an opaque one with relief.
                hh, hw = drng.uniform(0.8, 1.8), drng.uniform(0.6, 1.2)
                if frng is not None:
                    _foliage_hedge(b, frng, p, q, GARDEN_EDGE + 0.2 - hw, hw, hh, side, ids())
                else:
                    b.box([(p + q) / 2, side * (GARDEN_EDGE - hw / 2 + 0.2), 0.1 + hh / 2], [q - p, hw, hh],
                          VEGETATION, ids(), crown=True)
            if drng is not None and drng.random() < layout.hedges:
                for xb in drng.uniform(p, q, int(drng.integers(1, 4))):
                    r = drng.uniform(0.4, 1.0)
                    centre = [xb, side * drng.uniform(GARDEN_EDGE + 0.6, FACADE - 0.4), 0.1 + 0.6 * r]
                    radii = [r, r * drng.uniform(0.7, 1.2), 0.7 * r]
                    if frng is not None:
                        _foliage_bush(b, frng, centre, radii, ids())
                    else:
                        b.ellipsoid(centre, radii, VEGETATION, ids(), rng=drng, crown=True)
        x += run + rng.uniform(1.0, 4.0)


def _trees(b, ids, rng, layout, side):
    x = rng.uniform(0.0, layout.tree_spacing)
    while x < layout.length:
        if not layout.occupied(np.array([x]), ROAD_HALF + 4.0)[0]:
            y = side * rng.uniform(8.5, 9.0)
            stem_h = rng.uniform(2.6, 3.6)
            r = rng.uniform(1.8, 2.4)
            inst = ids()
            b.cylinder([x, y, 0.1], rng.uniform(0.12, 0.2), stem_h + 0.6 * r, VEGETATION, inst, segments=7)
            b.ellipsoid([x, y, 0.1 + stem_h + r * 0.9], [r, r, r * 0.9], VEGETATION, inst, rng=rng, crown=True)
        x += layout.tree_spacing * rng.uniform(0.7, 1.3)


def _poles_and_signs(b, ids, rng, layout, side):
    y = side * (ROAD_HALF + 0.45)
    x = rng.uniform(2.0, layout.pole_spacing)
    while x < layout.length:
        if not layout.occupied(np.array([x]), ROAD_HALF + 2.0)[0]:
            inst = ids()
            zs = min(float(sidewalk_z(layout, y)), CURB)
            b.cylinder([x, y, zs], 0.09, 6.5 + (CURB - zs), POLE, inst)
            # Lamp arm reaching over the road (pole class, as in Cityscapes).
            b.box([x, y - side * 0.8, CURB + 6.4], [0.12, 1.6, 0.12], POLE, inst)
        x += layout.pole_spacing * rng.uniform(0.85, 1.15)
    x = rng.uniform(5.0, layout.sign_spacing)
    while x < layout.length:
        if not layout.occupied(np.array([x]), ROAD_HALF + 2.0)[0]:
            zs = min(float(sidewalk_z(layout, y)), CURB)
            b.cylinder([x, y, zs], 0.04, 2.3 + (CURB - zs), POLE, ids(), segments=6)
            facing = rng.choice([0.0, np.pi])
            b.box([x, y, CURB + 2.55], [0.03, 0.65, 0.65], SIGN, ids(), yaw=facing)
        x += layout.sign_spacing * rng.uniform(0.8, 1.2)


# -- objects that differ between campaigns ---------------------------------------------------

def car_mesh(instance: int, rng, length: float | None = None, shaped: bool = False) -> Mesh:
    """A car in its own frame (x forward, origin on the ground below its centre). ``shaped``: a
    side profile with bonnet, sloped windscreen and rear window, tumblehome and ground clearance,
    of several kinds (hatchbacks and saloons 1.40-1.55 m high, one in six a van or estate up to
    2 m; :func:`_shaped_car`) instead of two boxes; it draws the same numbers from ``rng``."""
    b = MeshBuilder()
    L = length or rng.uniform(3.9, 4.9)
    W, H = rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)
    colour = tuple(int(c) for c in rng.integers(20, 230, 3))
    if shaped:
        return _shaped_car(b, instance, np.random.default_rng([int(instance), 0xCA7]), L, W, colour)
    b.box([0, 0, 0.25 + 0.35], [L, W, 0.7], CAR, instance, albedo=colour)
    b.box([-0.1 * L, 0, 0.95 + (H - 0.95) / 2], [0.55 * L, W * 0.92, H - 0.95], CAR, instance, albedo=colour)
    for sx in (-0.32 * L, 0.32 * L):
        for sy in (-W / 2 + 0.1, W / 2 - 0.1):
            b.box([sx, sy, 0.3], [0.6, 0.22, 0.6], CAR, instance, albedo=(25, 25, 25))
    return b.build()


def _shaped_car(b, instance, srng, L, W, colour) -> Mesh:
    van = srng.random() < 1 / 6
    H = srng.uniform(1.75, 2.0) if van else srng.uniform(1.40, 1.55)
    L = srng.uniform(4.5, 5.2) if van else L
    clear, belt = srng.uniform(0.15, 0.22), srng.uniform(0.85, 1.0)
    # Side profile (x, z), front at +x, around the car: bumpers, bonnet, windscreen, roof, rear window.
    if van:
        prof = [(-L / 2, clear), (L / 2, clear), (L / 2, 0.7), (0.42 * L, belt), (0.3 * L, H), (-L / 2 + 0.05, H),
                (-L / 2, belt)]
    else:
        rear = srng.uniform(0.0, 0.15) * L          # 0: a hatchback's steep rear window
        prof = [(-L / 2, clear), (L / 2, clear), (L / 2, 0.65), (0.45 * L, 0.8), (0.22 * L, belt),
                (0.08 * L, H), (-0.25 * L + rear / 2, H), (-0.4 * L + rear, belt), (-L / 2, 0.8)]
    prof = np.asarray(prof)
    n = len(prof)
    half = np.where(prof[:, 1] > belt + 0.05, W / 2 - 0.12, W / 2)     # the glasshouse leans in
    v = np.concatenate([np.stack([prof[:, 0], -half, prof[:, 1]], 1), np.stack([prof[:, 0], half, prof[:, 1]], 1),
                        [[prof[:, 0].mean(), -W / 2, prof[:, 1].mean()], [prof[:, 0].mean(), W / 2, prof[:, 1].mean()]]])
    i = np.arange(n)
    j = (i + 1) % n
    tri = np.concatenate([np.stack([i, j, j + n], 1), np.stack([i, j + n, i + n], 1),       # the skin around
                          np.stack([np.full(n, 2 * n), j, i], 1), np.stack([np.full(n, 2 * n + 1), i + n, j + n], 1)])
    b.add(v, tri, CAR, instance, albedo=colour)
    for sx in (-0.32 * L, 0.32 * L):
        for sy in (-W / 2 + 0.12, W / 2 - 0.12):
            b.box([sx, sy, 0.31], [0.62, 0.22, 0.62], CAR, instance, albedo=(25, 25, 25))
    return b.build()


def person_mesh(instance: int, rng) -> Mesh:
    """A standing person facing +x (legs, torso, arms, head)."""
    b = MeshBuilder()
    h = rng.uniform(1.6, 1.9)
    colour = tuple(int(c) for c in rng.integers(30, 200, 3))
    legs = (60, 60, 80)
    for sy in (-0.1, 0.1):
        b.box([0, sy, 0.24 * h], [0.18, 0.15, 0.48 * h], PERSON, instance, albedo=legs)
    b.box([0, 0, 0.64 * h], [0.25, 0.42, 0.34 * h], PERSON, instance, albedo=colour)
    for sy in (-0.26, 0.26):
        b.box([0, sy, 0.62 * h], [0.12, 0.1, 0.32 * h], PERSON, instance, albedo=colour)
    b.ellipsoid([0, 0, 0.9 * h], [0.11, 0.1, 0.12], PERSON, instance, rings=4, segments=6,
                albedo=(200, 160, 130))
    return b.build()


def _add_bicycle(b: "MeshBuilder", instance: int) -> None:
    for sx in (-0.52, 0.52):
        b.cylinder([sx, 0.0, 0.0], 0.34, 0.04, BICYCLE, instance, segments=10)
    # Frame and wheels (thin, roughly vertical discs modelled as flat boxes).
    for sx in (-0.52, 0.52):
        b.box([sx, 0, 0.34], [0.68, 0.04, 0.68], BICYCLE, instance)
    b.box([0, 0, 0.62], [1.0, 0.05, 0.06], BICYCLE, instance)
    b.box([0.45, 0, 0.85], [0.06, 0.5, 0.04], BICYCLE, instance)


def bicycle_mesh(instance: int) -> Mesh:
    """A bicycle standing on its own (parked), facing +x."""
    b = MeshBuilder()
    _add_bicycle(b, instance)
    return b.build()


def rider_mesh(rider_instance: int, bicycle_instance: int, rng) -> Mesh:
    """A cyclist: bicycle (its own instance) and the rider seated on it, facing +x."""
    b = MeshBuilder()
    _add_bicycle(b, bicycle_instance)
    colour = tuple(int(c) for c in rng.integers(30, 220, 3))
    b.box([-0.15, 0, 1.15], [0.3, 0.4, 0.55], RIDER, rider_instance, albedo=colour)
    for sy in (-0.1, 0.1):
        b.box([0.0, sy, 0.72], [0.45, 0.13, 0.15], RIDER, rider_instance, albedo=(50, 50, 70))
    b.box([0.2, 0, 1.25], [0.45, 0.38, 0.1], RIDER, rider_instance, albedo=colour)
    b.ellipsoid([-0.05, 0, 1.58], [0.11, 0.1, 0.12], RIDER, rider_instance, rings=4, segments=6,
                albedo=(200, 160, 130))
    return b.build()


def place(mesh: Mesh, x: float, y: float, yaw: float, z: float = 0.0) -> Mesh:
    """The mesh moved from its own frame into the street frame."""
    return Mesh(_yaw(mesh.vertices, yaw) + [x, y, z], mesh.triangles, mesh.label, mesh.instance,
                mesh.albedo, mesh.reflectance, mesh.crown)


@dataclass(frozen=True)
class MovingObject:
    """An object moving at constant velocity: pose(t) = (yaw, p0 + v (t - t0)) in the street frame."""

    mesh: Mesh                    # in the object's own frame
    instances: tuple              # instance ids it carries
    p0: tuple                     # street-frame position at time t0
    velocity: tuple               # m/s, street frame
    yaw: float
    t0: float
    kind: str = "car"

    def positions(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return np.asarray(self.p0)[None, :] + (t - self.t0)[:, None] * np.asarray(self.velocity)[None, :]

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class CampaignObjects:
    """What one campaign adds to the static street: parked cars (static in it) and movers."""

    parked: Mesh
    moving: list = field(default_factory=list)
    table: dict = field(default_factory=dict)     # instance id -> {"class", "kind", ...}


@dataclass(frozen=True)
class Traffic:
    """How many campaign-specific objects the street holds (per 100 m of street)."""

    parking_spacing: float = 6.5     # m between parking spots (both sides)
    parked_occupancy: float = 0.6    # share of spots with a car
    parked_kept: float = 0.5         # share of spots that hold the same car as in the first campaign
    oncoming_cars: float = 1.5       # per 100 m
    cars_ahead: float = 0.3          # per 100 m, in the van's lane, driving away from it
    persons: float = 4.0             # per 100 m
    standing_share: float = 0.2      # persons that stand still
    riders: float = 1.0              # per 100 m
    # Cars behind the van in a lane beside it (0 in tiny/small): the rear cameras see them over
    # road the scanners measured when it was empty, and the scanners (whose planes cross the van)
    # hit them only while they pass it, so road points collect car votes (the paper's figure 9:
    # 43 % of the car predictions are road). Faster than the van they come up from behind and
    # overtake (the benchmark); at or below its speed they stay behind and pile up over a long
    # street, hiding that lane from the laser.
    followers: float = 0.0           # per 100 m
    # Racks of bicycles parked across the sidewalk near its outer edge (0 in tiny/small): thin
    # objects over sidewalk, so their votes mix with the sidewalk's (figure 9: bicycle predictions
    # that are sidewalk). Each campaign parks its own.
    bicycle_racks: float = 0.0       # per 100 m, 2-5 bicycles 0.7 m apart each
    car_shapes: bool = False         # cars with a real car's profile and sizes (vans too; car_mesh(shaped=True))
    follower_lanes: tuple = (1.75,)  # street-frame y of their lanes (one drawn per car)
    follower_gap: tuple = (6.0, 14.0)      # m behind the van when it passes a random x (uniform)
    follower_speed: tuple = (0.85, 1.0)    # their speed over the van's mean speed (uniform)


SCENE_INSTANCE_LIMIT = 50_000        # static street: ids 1 .. 49 999
POOL_BASE = 50_000                   # parked cars shared by campaigns: 50 000 + spot
CAMPAIGN_BASE = 100_000              # campaign k: (k + 1) * 100 000 + j


def parking_spots(layout: StreetLayout, traffic: Traffic) -> np.ndarray:
    """(n, 2) street-frame x, y of the parking spots (both sides, none at crossings)."""
    xs = np.arange(4.0, layout.length - 4.0, traffic.parking_spacing)
    xs = xs[~layout.occupied(xs, ROAD_HALF + 6.0)]
    return np.concatenate([np.stack([xs, np.full(len(xs), -PARKING)], 1),
                           np.stack([xs, np.full(len(xs), PARKING)], 1)])


def campaign_objects(layout: StreetLayout, traffic: Traffic, seed: int, campaign: int,
                     meet_time, speed_factor: float) -> CampaignObjects:
    """Parked cars and moving objects of one campaign (deterministic in seed and campaign).

    ``meet_time(x)`` gives the campaign time at which the van passes street position x; movers are
    placed so that they meet the van near a random x (they are in view while it passes).
    ``speed_factor`` scales every mover's speed (0 freezes them: no capture-time difference).
    """
    spots = parking_spots(layout, traffic)
    pool_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA5, 0]))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA5, int(campaign) + 1]))
    table: dict[int, dict] = {}
    parked = []
    base_present = pool_rng.random(len(spots)) < traffic.parked_occupancy
    base_seeds = pool_rng.integers(0, 2**31, len(spots))
    base_flip = pool_rng.random(len(spots)) < 0.5
    base_jitter = pool_rng.uniform(-0.3, 0.3, len(spots))
    keep = rng.random(len(spots)) < traffic.parked_kept
    present = rng.random(len(spots)) < traffic.parked_occupancy
    new_seeds = rng.integers(0, 2**31, len(spots))
    new_flip = rng.random(len(spots)) < 0.5
    new_jitter = rng.uniform(-0.3, 0.3, len(spots))
    j = 0
    for i, (x, y) in enumerate(spots):
        if campaign == 0 or keep[i]:
            if not base_present[i]:
                continue
            inst, car_rng, flip, dx = POOL_BASE + i, np.random.default_rng(int(base_seeds[i])), base_flip[i], base_jitter[i]
            status = "parked (same in every campaign that keeps it)"
        else:
            if not present[i]:
                continue
            j += 1
            inst = (campaign + 1) * CAMPAIGN_BASE + 50_000 + j
            car_rng, flip, dx = np.random.default_rng(int(new_seeds[i])), new_flip[i], new_jitter[i]
            status = "parked (this campaign only)"
        parked.append(place(car_mesh(inst, car_rng, shaped=traffic.car_shapes), x + dx, y + 0.05 * np.sign(y), np.pi if flip else 0.0))
        table[inst] = {"class": "car", "kind": "parked", "note": status}
    moving = []
    next_id = (campaign + 1) * CAMPAIGN_BASE
    length = layout.length

    def count(rate):
        return int(rng.poisson(rate * length / 100.0))

    def add(mesh, instances, classes, x_meet, y, vx, kind, dx=0.0):
        t0 = float(meet_time(x_meet))
        v = (vx * speed_factor, 0.0, 0.0)
        moving.append(MovingObject(mesh, tuple(instances), (float(x_meet + dx), float(y), 0.0), v,
                                   0.0 if vx >= 0 else np.pi, t0, kind))
        for inst, cls in zip(instances, classes):
            table[inst] = {"class": cls, "kind": "moving" if vx * speed_factor != 0 else "standing",
                           "speed": abs(vx * speed_factor), "mover": kind}

    for _ in range(count(traffic.oncoming_cars)):
        next_id += 1
        add(car_mesh(next_id, rng, shaped=traffic.car_shapes), [next_id], ["car"], rng.uniform(0, length), LANE + rng.uniform(-0.3, 0.3),
            -rng.uniform(7.0, 13.0), "car")
    for _ in range(count(traffic.cars_ahead)):
        next_id += 1
        add(car_mesh(next_id, rng, shaped=traffic.car_shapes), [next_id], ["car"], rng.uniform(0, length), -LANE + rng.uniform(-0.2, 0.2),
            rng.uniform(13.0, 16.0), "car")
    for _ in range(count(traffic.persons)):
        next_id += 1
        side = rng.choice([-1.0, 1.0])
        speed = 0.0 if rng.random() < traffic.standing_share else rng.uniform(0.8, 1.7) * rng.choice([-1.0, 1.0])
        add(person_mesh(next_id, rng), [next_id], ["person"], rng.uniform(0, length),
            side * rng.uniform(ROAD_HALF + 0.8, SIDEWALK_OUT - 0.5), speed, "person")
    for _ in range(count(traffic.riders)):
        rider_id, bike_id = next_id + 1, next_id + 2
        next_id += 2
        side = rng.choice([-1.0, 1.0])
        add(rider_mesh(rider_id, bike_id, rng), [rider_id, bike_id], ["rider", "bicycle"], rng.uniform(0, length),
            side * rng.uniform(2.9, 3.2), -side * rng.uniform(3.5, 6.0), "rider")
    if traffic.followers > 0:
        # Drawn after everything else, so presets without followers keep their exact scenes.
        t_a, t_b = float(meet_time(0.0)), float(meet_time(length))
        van_speed = length / max(t_b - t_a, 1e-6)
        for _ in range(count(traffic.followers)):
            next_id += 1
            lane = float(traffic.follower_lanes[int(rng.integers(len(traffic.follower_lanes)))])
            add(car_mesh(next_id, rng, shaped=traffic.car_shapes), [next_id], ["car"], rng.uniform(0, length), lane + rng.uniform(-0.2, 0.2),
                van_speed * rng.uniform(*traffic.follower_speed), "follower", dx=-rng.uniform(*traffic.follower_gap))
    if traffic.bicycle_racks > 0:
        # Drawn last, so presets without racks keep their exact scenes.
        for _ in range(count(traffic.bicycle_racks)):
            x0, side = rng.uniform(0, length), rng.choice([-1.0, 1.0])
            if layout.occupied(np.array([x0]), 6.0)[0]:
                continue
            for k in range(int(rng.integers(2, 6))):
                next_id += 1
                parked.append(place(bicycle_mesh(next_id), x0 + 0.7 * k, side * (SIDEWALK_OUT - 1.0),
                                    np.pi / 2 + rng.uniform(-0.1, 0.1), z=CURB))
                table[next_id] = {"class": "bicycle", "kind": "parked", "note": "parked (this campaign only)"}
    parked_mesh = Mesh.concatenate(parked) if parked else MeshBuilder().build()
    return CampaignObjects(parked_mesh, moving, table)


def static_instance_table(scene: Mesh) -> dict[int, dict]:
    """instance id -> class for the static street's objects."""
    from ..labels import CITYSCAPES

    ids, first = np.unique(scene.instance, return_index=True)
    out = {}
    for inst, i in zip(ids.tolist(), first.tolist()):
        if inst == 0:
            continue
        labels = np.unique(scene.label[scene.instance == inst])
        out[inst] = {"class": CITYSCAPES.names[int(labels[0])] if len(labels) == 1 else
                     "+".join(CITYSCAPES.names[int(l)] for l in labels), "kind": "static"}
    return out
