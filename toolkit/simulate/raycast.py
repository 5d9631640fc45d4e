"""Exact ray casting against a street with moving objects (Open3D RaycastingScene).

One scene holds the static world (street + this campaign's parked cars); every moving object has
its own scene in its own frame. A ray cast at time t is transformed into each object's frame at
that time (vectorised: one pose per ray), and the nearest hit wins. Only rays that meet an
object's bounding sphere at their own time are cast against it, so many movers cost little.

Tree crowns are porous to the laser: a ray that enters a crown passes it with probability p and
is cast again beyond; cameras see crowns as solid.

>>> from .scene import MeshBuilder, VEGETATION, BUILDING
>>> b = MeshBuilder(); b.box([10, 0, 0], [1, 4, 4], BUILDING, 1)
>>> b.ellipsoid([5, 0, 0], [1, 1, 1], VEGETATION, 2, crown=True)
>>> world = World(b.build(), [])
>>> o, d = np.zeros((1000, 3)), np.tile([1.0, 0, 0], (1000, 1))
>>> h = world.cast(o, d, np.zeros(1000), porosity=1.0)
>>> sorted(set(h.label.tolist())), round(float(h.t.min()), 3)     # every ray passed the crown
([2], 9.5)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import Mesh, MovingObject, SKY

INVALID = np.uint32(0xFFFFFFFF)


def _o3d():
    from ..errors import MissingDependencyError
    try:
        import open3d as o3d
    except ImportError:
        raise MissingDependencyError("open3d", "the simulator's ray casting", "open3d") from None
    return o3d


def _scene(mesh: Mesh):
    o3d = _o3d()
    scene = o3d.t.geometry.RaycastingScene()
    if mesh.n_triangles:
        scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                            o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene


@dataclass
class Hits:
    """Per-ray result: distance (inf = no hit), class (sky where nothing), instance, attributes."""

    t: np.ndarray             # float64
    label: np.ndarray         # uint8 trainId (SKY where no hit)
    instance: np.ndarray      # uint32
    normal: np.ndarray        # (n, 3) float32, street frame, facing the ray origin
    albedo: np.ndarray        # (n, 3) uint8
    reflectance: np.ndarray   # float32
    crown: np.ndarray         # bool: the hit surface is a crown
    passed_crown: np.ndarray  # bool: the ray went through at least one crown before its hit
    mover: np.ndarray         # int32: index of the moving object hit, -1 = static

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


def _dot(v: np.ndarray, u: np.ndarray) -> np.ndarray:
    return v[:, 0] * u[0] + v[:, 1] * u[1] + v[:, 2] * u[2]


def _times_matrix(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Row vectors times M (v @ M), elementwise: the same bits for a ray whatever batch it is in
    (a BLAS product may round differently for different batch sizes)."""
    return v[:, 0:1] * M[0] + v[:, 1:2] * M[1] + v[:, 2:3] * M[2]


def _sphere_candidates(oc: np.ndarray, d: np.ndarray, radius: float, t: np.ndarray) -> np.ndarray:
    """Indices of unit rays (origin - centre = oc) that meet the sphere before their current hit t."""
    b = np.einsum("ij,ij->i", oc, d)
    c = np.einsum("ij,ij->i", oc, oc) - radius * radius
    disc = b * b - c
    root = np.sqrt(np.maximum(disc, 0.0))
    return np.flatnonzero((disc > 0) & (root - b > 0) & (-b - root < t))


def _cast(scene, o: np.ndarray, d: np.ndarray):
    o3d = _o3d()
    rays = np.empty((len(o), 6), dtype=np.float32)
    rays[:, :3] = o
    rays[:, 3:] = d
    out = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    return (out["t_hit"].numpy().astype(np.float64), out["primitive_ids"].numpy(),
            out["primitive_normals"].numpy())


class World:
    """The street of one campaign at any time: static meshes + moving objects."""

    def __init__(self, static: Mesh, movers: list[MovingObject]):
        self.static = static
        self.movers = list(movers)
        self._full = _scene(static)
        self._has_crowns = bool(static.crown.any())
        self._solid_mesh = static.subset(~static.crown) if self._has_crowns else static
        self._solid_index = np.flatnonzero(~static.crown) if self._has_crowns else None
        self._solid = None
        self._mover_scenes = [_scene(m.mesh) for m in self.movers]
        self._spheres = [m.mesh.bounding_sphere() for m in self.movers]

    def _solid_scene(self):
        if self._solid is None:
            self._solid = _scene(self._solid_mesh)
        return self._solid

    # ------------------------------------------------------------------------------------------
    def cast(self, origins: np.ndarray, dirs: np.ndarray, times: np.ndarray, *,
             porosity: float = 0.0, rng: np.random.Generator | None = None,
             crown_transparent: np.ndarray | None = None, max_range: float = np.inf) -> Hits:
        """Cast unit-direction rays (street frame) each at its own time.

        ``porosity``: probability that a ray entering a crown passes it (drawn per crown with
        ``rng``; 0 = solid crowns, as cameras see them). ``crown_transparent`` (bool per ray):
        crowns do not exist for those rays. Returns :class:`Hits`.
        """
        o = np.asarray(origins, dtype=np.float64)
        d = np.asarray(dirs, dtype=np.float64)
        n = len(o)
        t = np.full(n, np.inf)
        prim = np.full(n, -1, dtype=np.int64)
        nrm = np.zeros((n, 3), dtype=np.float32)
        passed = np.zeros(n, dtype=bool)
        if n == 0:
            return self._hits(t, prim, nrm, passed, np.full(0, -1, np.int32), np.zeros(0, np.int64), d)
        times = np.broadcast_to(np.asarray(times, dtype=np.float64), (n,))
        transparent = (np.zeros(n, bool) if crown_transparent is None or not self._has_crowns
                       else np.asarray(crown_transparent, bool))
        # Rays for which crowns do not exist: the solid-only scene.
        if transparent.any():
            idx = np.flatnonzero(transparent)
            th, pid, pn = _cast(self._solid_scene(), o[idx], d[idx])
            ok = pid != INVALID
            t[idx[ok]] = th[ok]
            prim[idx[ok]] = self._solid_index[pid[ok].astype(np.int64)]
            nrm[idx[ok]] = pn[ok]
        idx = np.flatnonzero(~transparent)
        if len(idx):
            self._cast_porous(o, d, idx, porosity, rng, t, prim, nrm, passed)
        mover = np.full(n, -1, dtype=np.int32)
        mprim = np.zeros(n, dtype=np.int64)
        # Per block of rays, the box they stay in (origins +- their reach) and their time span,
        # to skip objects far from a block's rays.
        box = None
        if self.movers and not (times[0] == times[-1] and (times == times[0]).all()):
            reach = np.where(np.isfinite(t), t, max_range if np.isfinite(max_range) else 1e4)[:, None]
            starts = np.arange(0, n, 4096)
            box = (starts, np.minimum.reduceat(o - reach, starts), np.maximum.reduceat(o + reach, starts),
                   np.minimum.reduceat(times, starts), np.maximum.reduceat(times, starts))
        cone = None
        one_origin = o.strides[0] == 0 or ((o[0] == o[-1]).all() and (o == o[0]).all())
        if self.movers and one_origin:
            # All rays from one point (a camera): the cone that holds their directions.
            axis = d.mean(axis=0)
            axis /= np.linalg.norm(axis)
            cone = (axis, float((d @ axis).min()))
        for k, m in enumerate(self.movers):
            self._cast_mover(k, m, o, d, times, t, nrm, mover, mprim, box, cone)
        t[t > max_range] = np.inf
        return self._hits(t, prim, nrm, passed, mover, mprim, d)

    def _cast_porous(self, o, d, idx, porosity, rng, t, prim, nrm, passed):
        if porosity <= 0:
            # Solid crowns: one cast (no gathering when it is every ray, as for a camera).
            sel = slice(None) if len(idx) == len(o) else idx
            th, pid, pn = _cast(self._full, o[sel], d[sel])
            ok = pid != INVALID
            t[sel] = np.where(ok, th, np.inf)
            prim[sel] = np.where(ok, pid.astype(np.int64), -1)
            nrm[sel] = pn
            return
        travelled = np.zeros(len(idx))
        cur_o = o[idx].copy()
        cur_d = d[idx]
        last_crown = np.full(len(idx), -1, dtype=np.int64)
        active = np.arange(len(idx))
        if porosity > 0 and porosity < 1 and rng is None:
            raise ValueError("a porosity between 0 and 1 needs an rng")
        for _ in range(16):
            th, pid, pn = _cast(self._full, cur_o[active], cur_d[active])
            ok = pid != INVALID
            pid64 = np.where(ok, pid, 0).astype(np.int64)
            is_crown = ok & self.static.crown[pid64]
            if porosity <= 0:
                go = np.zeros(len(active), bool)
            else:
                inst = self.static.instance[pid64]
                chance = np.ones(len(active), bool) if porosity >= 1 else rng.random(len(active)) < porosity
                # Entering a crown: pass with the drawn chance; leaving the crown just passed: always.
                go = is_crown & (chance | (inst == last_crown[active]))
            stop = ~go
            a_stop = active[stop]
            hit_stop = ok[stop]
            g = idx[a_stop]
            t[g] = np.where(hit_stop, travelled[a_stop] + th[stop], np.inf)
            prim[g] = np.where(hit_stop, pid64[stop], -1)
            nrm[g] = pn[stop]
            a_go = active[go]
            if not len(a_go):
                break
            step = th[go] + 1e-3
            cur_o[a_go] += cur_d[a_go] * step[:, None]
            travelled[a_go] += step
            entering = self.static.instance[pid64[go]] != last_crown[a_go]
            last_crown[a_go] = np.where(entering, self.static.instance[pid64[go]], -1)
            passed[idx[a_go]] = True
            active = a_go
        else:  # pragma: no cover - a ray through more than 16 crown surfaces: stop it at the last one
            g = idx[active]
            t[g] = travelled[active]

    def _cast_mover(self, k, m: MovingObject, o, d, times, t, nrm, mover, mprim, box, cone=None):
        """Nearest hits of the rays with moving object k (updates t, nrm, mover, mprim in place)."""
        centre_local, radius = self._spheres[k]
        R = m.rotation
        c_off = R @ centre_local
        if box is None:
            # One time for every ray (a camera exposure): one object pose.
            pos = m.positions(times[:1])[0]
            if cone is not None:
                # One origin too: skip objects outside the rays' cone, keep rays in the sphere's cone.
                u = pos + c_off - o[0]
                dist = float(np.linalg.norm(u))
                if dist > radius:
                    ang_sphere = np.arcsin(radius / dist)
                    axis, cos_half = cone
                    if np.arccos(np.clip(float(u @ axis) / dist, -1.0, 1.0)) - ang_sphere > np.arccos(cos_half):
                        return
                    cand = np.flatnonzero((_dot(d, u / dist) > np.cos(ang_sphere)) & (t > dist - radius))
                else:
                    cand = np.flatnonzero(t > 0)
            else:
                cand = _sphere_candidates(o - (pos + c_off), d, radius, t)
            if not len(cand):
                return
            o_obj = _times_matrix(o[cand] - pos, R)
        else:
            # Rays at their own times: per block of rays, the object's path over the block's time
            # span against the box the block's rays can reach; only rays of overlapping blocks
            # get the exact sphere test at their own time.
            starts, o_lo, o_hi, t_lo, t_hi = box
            p_a, p_b = m.positions(t_lo), m.positions(t_hi)
            lo = np.minimum(p_a, p_b) + c_off - radius
            hi = np.maximum(p_a, p_b) + c_off + radius
            near_blocks = np.flatnonzero(~((lo > o_hi) | (hi < o_lo)).any(axis=1))
            if not len(near_blocks):
                return
            ends = np.append(starts[1:], len(o))
            rays = np.concatenate([np.arange(starts[j], ends[j]) for j in near_blocks])
            pos_r = m.positions(times[rays])
            sub = _sphere_candidates(o[rays] - (pos_r + c_off), d[rays], radius, t[rays])
            if not len(sub):
                return
            cand = rays[sub]
            o_obj = _times_matrix(o[cand] - pos_r[sub], R)
        d_obj = _times_matrix(d[cand], R)
        th, pid, pn = _cast(self._mover_scenes[k], o_obj, d_obj)
        better = (pid != INVALID) & (th < t[cand])
        sel = cand[better]
        t[sel] = th[better]
        nrm[sel] = _times_matrix(pn[better].astype(np.float64), R.T).astype(np.float32)
        mover[sel] = k
        mprim[sel] = pid[better].astype(np.int64)

    def _hits(self, t, prim, nrm, passed, mover, mprim, d) -> Hits:
        n = len(t)
        label = np.full(n, SKY, dtype=np.uint8)
        instance = np.zeros(n, dtype=np.uint32)
        albedo = np.zeros((n, 3), dtype=np.uint8)
        refl = np.zeros(n, dtype=np.float32)
        crown = np.zeros(n, dtype=bool)
        st = np.isfinite(t) & (mover < 0)
        p = prim[st]
        label[st] = self.static.label[p]
        instance[st] = self.static.instance[p]
        albedo[st] = self.static.albedo[p]
        refl[st] = self.static.reflectance[p]
        crown[st] = self.static.crown[p]
        on_mover = np.flatnonzero(np.isfinite(t) & (mover >= 0))
        for k in np.unique(mover[on_mover]).tolist():
            sel = on_mover[mover[on_mover] == k]
            m = self.movers[k]
            q = mprim[sel]
            label[sel] = m.mesh.label[q]
            instance[sel] = m.mesh.instance[q]
            albedo[sel] = m.mesh.albedo[q]
            refl[sel] = m.mesh.reflectance[q]
        # Normals facing the ray's origin (Open3D's follow the triangle winding).
        flip = (nrm[:, 0] * d[:, 0] + nrm[:, 1] * d[:, 1] + nrm[:, 2] * d[:, 2]) > 0
        nrm[flip] *= -1
        return Hits(t, label, instance, nrm, albedo, refl, crown, passed & np.isfinite(t), mover)
