"""Vectorised numpy ray caster and procedural shader for the synthetic world (cameras and LiDAR).

Rays hit the ground plane z = 0 and yaw-oriented boxes. Culling is per box: a bounding-sphere test
against every ray (one matrix product), then an exact slab test on the surviving (ray, box) pairs only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from priormap.geometry import PinholeIntrinsics
from priormap.typing import NDArrayBool, NDArrayF64, NDArrayI64, NDArrayU8
from priormap_apps.world import scene
from priormap_apps.world.city import GroundRaster
from priormap_apps.world.noise import fbm, value_noise
from priormap_apps.world.scene import BoxSet

KIND_NONE = 0
KIND_GROUND = 1
KIND_BOX = 2
GROUND_MAX_RANGE_M = 250.0


@dataclass(frozen=True, eq=False)
class Hits:
    """Nearest surface along each of N rays `origin + t * dirs`.

    Attributes:
        t: (N,) ray parameter of the hit, inf where nothing was hit.
        kind: (N,) `KIND_*`.
        box: (N,) index of the hit box, -1 elsewhere.
        point_city_m: (N, 3) hit points (undefined where nothing was hit).
        point_local_m: (N, 3) hit points in the hit box's frame (zeros elsewhere).
        face_axis: (N,) box axis (0, 1, 2) whose face was hit; 2 for the ground.
        face_sign: (N,) side (+1 / -1) of that face.
    """

    t: NDArrayF64
    kind: NDArrayU8
    box: NDArrayI64
    point_city_m: NDArrayF64
    point_local_m: NDArrayF64
    face_axis: NDArrayI64
    face_sign: NDArrayF64


def tile_order(height: int, width: int, tile: int = 8) -> NDArrayI64:
    """A permutation of row-major (height, width) indices that lists `tile` x `tile` blocks one after another.

    `raycast` culls per group of consecutive rays, so rays ordered this way are culled per image block.
    """
    rows = np.arange(height)[:, None]
    cols = np.arange(width)[None, :]
    key = (
        ((rows // tile) * ((width + tile - 1) // tile) + cols // tile) * (tile * tile)
        + (rows % tile) * tile
        + (cols % tile)
    )
    out: NDArrayI64 = np.argsort(key.ravel(), kind="stable")
    return out


def _cone_candidates(
    dn: NDArrayF64, dist: NDArrayF64, radius: NDArrayF64, v: NDArrayF64, sel: NDArrayI64, group: int
) -> tuple[NDArrayI64, NDArrayI64]:
    """(box, ray) pairs whose group cone meets the box's bounding sphere."""
    n = dn.shape[0]
    num_groups = (n + group - 1) // group
    pad = num_groups * group - n
    dn_pad = np.concatenate([dn, np.repeat(dn[-1:], pad, axis=0)]) if pad else dn
    dg = dn_pad.reshape(num_groups, group, 3)
    axis = dg.sum(axis=1)
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    half = np.arccos(np.clip(np.einsum("gkc,gc->gk", dg, axis).min(axis=1), -1.0, 1.0))  # (G,)
    if sel.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    vs = v[sel] / np.maximum(dist[sel], 1e-9)[:, None]
    sin_r = np.clip(radius[sel] / np.maximum(dist[sel], 1e-9), 0.0, 1.0)
    ang = np.arccos(np.clip(np.einsum("bc,gc->bg", vs, axis), -1.0, 1.0))  # (B', G)
    inside = dist[sel] <= radius[sel]
    meet = (ang <= half[None, :] + np.arcsin(sin_r)[:, None] + 1e-6) | inside[:, None]
    bs, gi = np.nonzero(meet)
    bi = np.repeat(sel[bs], group)
    ri = (gi[:, None] * group + np.arange(group)[None, :]).ravel()
    valid = ri < n
    return bi[valid], ri[valid]


def _expand(box: NDArrayI64, start: NDArrayI64, count: NDArrayI64) -> tuple[NDArrayI64, NDArrayI64]:
    """Pairs (box[k], start[k] + j) for j < count[k]."""
    total = int(count.sum())
    offsets = np.cumsum(count) - count
    ri = np.arange(total, dtype=np.int64) - np.repeat(offsets - start, count)
    return np.repeat(box, count), ri


# Corner index pairs of the 12 edges of a box whose corners are ordered by signs (x, y, z) in {-1, 1}^3.
_BOX_EDGES = np.array(
    [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1], dtype=np.int64
)


@dataclass(frozen=True, eq=False)
class ImageCuller:
    """Culls boxes for the rays of one pinhole camera, ordered by `tile_order(height, width, tile)`.

    Attributes:
        cam_R_city: (3, 3) rotation from the city frame into the camera frame.
        cam_origin_m: (3,) camera centre in the city frame.
        intrinsics: the camera's pinhole intrinsics and image size.
        tile: tile size of the ray order.
    """

    cam_R_city: NDArrayF64
    cam_origin_m: NDArrayF64
    intrinsics: PinholeIntrinsics
    tile: int = 8

    def candidates(self, boxes: BoxSet, sel: NDArrayI64, n: int) -> tuple[NDArrayI64, NDArrayI64]:
        """(box, ray) pairs: every ray of every tile that the box's projected corners' rectangle touches."""
        t = self.tile
        pinhole = self.intrinsics
        width_px, height_px = pinhole.width_px, pinhole.height_px
        ntx = (width_px + t - 1) // t
        nty = (height_px + t - 1) // t
        # Rays per tile in tile order (edge tiles are smaller).
        tw = np.minimum(t, width_px - np.arange(ntx) * t)
        th = np.minimum(t, height_px - np.arange(nty) * t)
        tile_count = (th[:, None] * tw[None, :]).ravel()
        tile_start = np.cumsum(tile_count) - tile_count
        if sel.size == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        signs = np.array(
            [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
        )
        b = sel
        c, s = np.cos(boxes.yaw_rad[b]), np.sin(boxes.yaw_rad[b])
        local = signs[None, :, :] * boxes.half_m[b][:, None, :]  # (B', 8, 3)
        world = (
            np.stack(
                [
                    c[:, None] * local[..., 0] - s[:, None] * local[..., 1],
                    s[:, None] * local[..., 0] + c[:, None] * local[..., 1],
                    local[..., 2],
                ],
                axis=-1,
            )
            + boxes.center_m[b][:, None, :]
        )
        cam = np.einsum("bkc,dc->bkd", world - self.cam_origin_m, self.cam_R_city)  # (B', 8, 3)
        # Clip against the near plane: project the corners in front and the points where box edges
        # cross the plane, so a box beside or behind the camera keeps a tight rectangle.
        near = 0.05
        z = cam[..., 2]
        i0, i1 = _BOX_EDGES[:, 0], _BOX_EDGES[:, 1]
        za, zb = z[:, i0], z[:, i1]  # (B', 12)
        frac = np.clip((near - za) / np.where(np.abs(zb - za) < 1e-12, 1e-12, zb - za), 0.0, 1.0)
        cross_pts = cam[:, i0] + frac[..., None] * (cam[:, i1] - cam[:, i0])  # (B', 12, 3)
        crosses = (za - near) * (zb - near) < 0
        pts = np.concatenate([cam, cross_pts], axis=1)  # (B', 20, 3)
        valid = np.concatenate([z >= near, crosses], axis=1)
        zc = np.maximum(pts[..., 2], near)
        u = pinhole.fx_px * pts[..., 0] / zc + pinhole.cx_px
        v = pinhole.fy_px * pts[..., 1] / zc + pinhole.cy_px
        big = 1e9
        u0 = np.floor(np.where(valid, u, big).min(axis=1))
        u1 = np.ceil(np.where(valid, u, -big).max(axis=1))
        v0 = np.floor(np.where(valid, v, big).min(axis=1))
        v1 = np.ceil(np.where(valid, v, -big).max(axis=1))
        keep = valid.any(axis=1) & (u1 >= 0) & (v1 >= 0) & (u0 <= width_px - 1) & (v0 <= height_px - 1)
        b, u0, u1, v0, v1 = b[keep], u0[keep], u1[keep], v0[keep], v1[keep]
        tx0 = (np.clip(u0, 0, width_px - 1) // t).astype(np.int64)
        tx1 = (np.clip(u1, 0, width_px - 1) // t).astype(np.int64)
        ty0 = (np.clip(v0, 0, height_px - 1) // t).astype(np.int64)
        ty1 = (np.clip(v1, 0, height_px - 1) // t).astype(np.int64)
        wt, ht = tx1 - tx0 + 1, ty1 - ty0 + 1
        nb, k = _expand(np.arange(b.size), np.zeros(b.size, np.int64), wt * ht)
        tiles = (ty0[nb] + k // wt[nb]) * ntx + tx0[nb] + k % wt[nb]
        return _expand(b[nb], tile_start[tiles], tile_count[tiles])


def raycast(
    origin_m: NDArrayF64,
    dirs: NDArrayF64,
    boxes: BoxSet,
    max_range_m: float,
    group: int = 64,
    image: ImageCuller | None = None,
) -> Hits:
    """Cast rays from one origin against the ground plane and `boxes`.

    Rays are culled in groups of `group` consecutive rays: a box is tested against a group's rays only if
    its bounding sphere meets the group's bounding cone. The result does not depend on the ordering; an
    ordering that keeps neighbouring rays together (`tile_order`) only makes it faster.

    Args:
        origin_m: (3,) ray origin in the city frame.
        dirs: (N, 3) ray directions in the city frame (need not be unit length).
        boxes: candidate boxes.
        max_range_m: Euclidean range beyond which boxes are ignored.
        group: rays per culling group.
        image: for camera rays in `tile_order`: cull by each box's projected pixel rectangle instead.

    Returns:
        The nearest hit per ray.
    """
    n = dirs.shape[0]
    norm = np.linalg.norm(dirs, axis=1)
    dn = dirs / norm[:, None]
    kind = np.zeros(n, dtype=np.uint8)
    box_idx = np.full(n, -1, dtype=np.int64)

    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dz < -1e-9, -origin_m[2] / dz, np.inf)
    t_ground[t_ground * norm > GROUND_MAX_RANGE_M] = np.inf
    if origin_m[2] <= 0:
        t_ground[:] = np.inf
    t_best = t_ground.copy()
    kind[np.isfinite(t_ground)] = KIND_GROUND

    if len(boxes) and n:
        v = boxes.center_m - origin_m  # (B, 3)
        dist = np.linalg.norm(v, axis=1)
        radius = np.linalg.norm(boxes.half_m, axis=1)
        sel = np.flatnonzero(dist - radius < max_range_m)
        if image is not None:
            bi, ri = image.candidates(boxes, sel, n)
        else:
            bi, ri = _cone_candidates(dn, dist, radius, v, sel, group)
        if bi.size and image is None:
            # Exact ray / bounding-sphere test (the image culler's rectangles are already tight).
            unit_v = v / np.maximum(dist, 1e-9)[:, None]
            sin_all = np.clip(radius / np.maximum(dist, 1e-9), 0.0, 1.0)
            cos_thr = np.where(dist > radius, np.sqrt(1.0 - sin_all**2), -2.0) - 1e-6
            keep = np.einsum("pc,pc->p", dn[ri], unit_v[bi]) >= cos_thr[bi]
            bi, ri = bi[keep], ri[keep]
        if bi.size:
            # A box whose bounding sphere starts beyond a ray's ground hit is hidden from that ray.
            keep = dist[bi] - radius[bi] < t_ground[ri] * norm[ri]
            bi, ri = bi[keep], ri[keep]
            t_pair, ok = _slab(origin_m, dirs[ri], boxes, bi)
            bi, ri, t_pair = bi[ok], ri[ok], t_pair[ok]
            if bi.size:
                np.minimum.at(t_best, ri, t_pair)
                win = t_pair == t_best[ri]
                # Ties resolve to the last pair in order (deterministic).
                box_idx[ri[win]] = bi[win]
                kind[ri[win]] = KIND_BOX
    hit = np.isfinite(t_best)
    t_safe = np.where(hit, t_best, 0.0)
    point = origin_m + t_safe[:, None] * dirs
    local = np.zeros((n, 3))
    face_axis = np.full(n, 2, dtype=np.int64)
    face_sign = np.ones(n)
    on_box = box_idx >= 0
    if np.any(on_box):
        b = box_idx[on_box]
        rel = point[on_box] - boxes.center_m[b]
        c, s = np.cos(boxes.yaw_rad[b]), np.sin(boxes.yaw_rad[b])
        loc = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
        local[on_box] = loc
        ratio = np.abs(loc) / boxes.half_m[b]
        ax = np.argmax(ratio, axis=1)
        face_axis[on_box] = ax
        face_sign[on_box] = np.sign(loc[np.arange(ax.size), ax])
    return Hits(t_best, kind, box_idx, point, local, face_axis, face_sign)


def _slab(
    origin_m: NDArrayF64, dirs: NDArrayF64, boxes: BoxSet, bi: NDArrayI64
) -> tuple[NDArrayF64, NDArrayBool]:
    """Entry parameter of each (ray, box) pair and whether the ray enters the box in front of it.

    The origin is shared by all rays, so it is moved into each box's frame once per box, not per pair.
    """
    c_box, s_box = np.cos(boxes.yaw_rad), np.sin(boxes.yaw_rad)
    rel = origin_m - boxes.center_m
    o_box = np.stack(
        [c_box * rel[:, 0] + s_box * rel[:, 1], -s_box * rel[:, 0] + c_box * rel[:, 1], rel[:, 2]], 1
    )
    lo_box = (-boxes.half_m - o_box).astype(np.float32)  # (B, 3) slab planes relative to the origin
    hi_box = (boxes.half_m - o_box).astype(np.float32)
    c = c_box.astype(np.float32)[bi]
    s = s_box.astype(np.float32)[bi]
    d = dirs.astype(np.float32)
    d_loc = np.empty((bi.size, 3), dtype=np.float32)
    d_loc[:, 0] = c * d[:, 0] + s * d[:, 1]
    d_loc[:, 1] = c * d[:, 1] - s * d[:, 0]
    d_loc[:, 2] = d[:, 2]
    d_loc[np.abs(d_loc) < 1e-12] = 1e-12
    inv = np.reciprocal(d_loc, out=d_loc)
    t1 = lo_box[bi] * inv
    t2 = hi_box[bi] * inv
    t_near = np.minimum(t1, t2).max(axis=1)
    t_far = np.maximum(t1, t2, out=t1).min(axis=1)
    ok = (t_near <= t_far) & (t_near > 1e-4)
    return t_near.astype(np.float64), ok


@dataclass(frozen=True)
class Lighting:
    """Per-traversal illumination (the logs are driven at different times of day).

    Attributes:
        sun_dir: unit vector towards the sun, city frame.
        sun: diffuse strength.
        ambient: ambient strength.
        tint: RGB multiplier of the light.
    """

    sun_dir: tuple[float, float, float] = (0.4, 0.3, 0.866)
    sun: float = 0.65
    ambient: float = 0.45
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


def _frac(x: NDArrayF64) -> NDArrayF64:
    out: NDArrayF64 = x - np.floor(x)
    return out


def _ground_color(mat: NDArrayU8, x: NDArrayF64, y: NDArrayF64, seed: int) -> NDArrayF64:
    grain = value_noise(x * 9.0, y * 9.0, seed + 11) - 0.5
    blotch = fbm(x * 0.35, y * 0.35, seed + 12, 3) - 0.5
    col = np.empty((mat.size, 3))
    asphalt = 0.33 + 0.10 * blotch + 0.07 * grain
    col[:] = asphalt[:, None]
    m = mat == scene.GM_PAINT_WHITE
    col[m] = (0.86 + 0.05 * grain[m] + 0.05 * blotch[m])[:, None]
    m = mat == scene.GM_CROSSWALK
    col[m] = (0.80 + 0.08 * grain[m] + 0.10 * blotch[m])[:, None]
    m = mat == scene.GM_PAINT_YELLOW
    col[m] = np.array([0.88, 0.72, 0.18]) * (0.95 + 0.1 * grain[m])[:, None]
    m = mat == scene.GM_SIDEWALK
    seam = (_frac(x[m] / 1.5) < 0.03) | (_frac(y[m] / 1.5) < 0.03)
    side = 0.62 + 0.08 * blotch[m] + 0.06 * grain[m] - 0.18 * seam
    col[m] = side[:, None] * np.array([1.0, 0.98, 0.94])
    m = mat == scene.GM_TERRAIN
    g = 0.75 + 0.6 * blotch[m] + 0.3 * grain[m]
    col[m] = np.array([0.24, 0.40, 0.16]) * g[:, None]
    return col


def _box_color(hits: Hits, on: np.ndarray, boxes: BoxSet) -> NDArrayF64:
    b = hits.box[on]
    loc = hits.point_local_m[on]
    ax = hits.face_axis[on]
    half = boxes.half_m[b]
    mat = boxes.material[b]
    seed = boxes.seed[b] + 31 * ax + (hits.face_sign[on] > 0)
    # Face coordinates in metres: horizontal along the face, vertical (or second horizontal on top).
    u = np.where(ax == 0, loc[:, 1], loc[:, 0])
    v = np.where(ax == 2, loc[:, 1], loc[:, 2])
    z_world = loc[:, 2] + boxes.center_m[b, 2]
    base = boxes.color[b].copy()
    detail = fbm(u * 1.3, v * 1.3, seed, 3) - 0.5
    grain = value_noise(u * 11.0, v * 11.0, seed + 5) - 0.5
    shade = 1.0 + 0.25 * detail + 0.08 * grain
    col = base * shade[:, None]

    side = ax != 2
    m = (mat == scene.MAT_FACADE) & side
    if np.any(m):
        uu = u[m] + half[m, 0]  # from the facade's corner
        win = (_frac(uu / 2.6) > 0.22) & (_frac(uu / 2.6) < 0.78)
        win &= (_frac(z_world[m] / 3.2) > 0.3) & (_frac(z_world[m] / 3.2) < 0.82) & (z_world[m] > 3.0)
        glass = (
            np.array([0.16, 0.19, 0.24])
            * (0.8 + 0.6 * fbm(u[m] * 0.2, z_world[m] * 0.2, seed[m] + 3, 2))[:, None]
        )
        col[m] = np.where(win[:, None], glass, col[m])
    m = (mat == scene.MAT_FACADE) & ~side
    col[m] = np.array([0.30, 0.30, 0.31]) * shade[m, None]
    m = mat == scene.MAT_FOLIAGE
    leaf = 0.55 + 0.9 * (fbm(u[m] * 2.5, v[m] * 2.5, seed[m], 3) - 0.2) + 0.25 * grain[m]
    col[m] = base[m] * leaf[:, None]
    m = mat == scene.MAT_BARK
    col[m] = base[m] * (0.8 + 0.5 * (value_noise(u[m] * 14.0, v[m] * 1.5, seed[m]) - 0.5))[:, None]
    m = (mat == scene.MAT_SIGN) & (ax == 0)
    if np.any(m):
        border = (np.abs(u[m]) > 0.8 * half[m, 1]) | (np.abs(v[m]) > 0.8 * half[m, 2])
        col[m] = np.where(border[:, None], np.array([0.92, 0.92, 0.92]), col[m])
    m = (mat == scene.MAT_SIGN) & (ax != 0)
    col[m] = np.array([0.5, 0.5, 0.52])
    m = mat == scene.MAT_CAR_BODY
    low = (loc[:, 2] < -0.55 * half[:, 2]) & m
    col[low] = np.array([0.08, 0.08, 0.09]) * (1.0 + grain[low])[:, None]
    m = (mat == scene.MAT_CAR_CABIN) & side
    if np.any(m):
        frame = (np.abs(u[m]) > np.where(ax[m] == 0, half[m, 1], half[m, 0]) - 0.08) | (
            v[m] < -0.8 * half[m, 2]
        )
        glass = np.array([0.10, 0.12, 0.16]) * (1.0 + 0.6 * detail[m])[:, None]
        col[m] = np.where(frame[:, None], col[m], glass)
    m = (mat == scene.MAT_BUS) & side
    if np.any(m):
        band = (
            (v[m] > 0.05 * half[m, 2])
            & (v[m] < 0.65 * half[m, 2])
            & (_frac((u[m] + half[m, 0]) / 1.6) > 0.08)
        )
        col[m] = np.where(band[:, None], np.array([0.09, 0.11, 0.14]), col[m])
    m = mat == scene.MAT_CLOTH
    col[m] = base[m] * (0.85 + 0.5 * (fbm(u[m] * 6.0, v[m] * 6.0, seed[m], 2) - 0.5))[:, None]
    m = mat == scene.MAT_BOLLARD
    band = m & (loc[:, 2] > 0.15 * half[:, 2]) & (loc[:, 2] < 0.45 * half[:, 2])
    col[band] = np.array([0.9, 0.9, 0.9])
    m = mat == scene.MAT_CONCRETE
    col[m] = base[m] * (1.0 + 0.3 * detail[m] + 0.15 * grain[m])[:, None]
    out: NDArrayF64 = col
    return out


def classify(hits: Hits, boxes: BoxSet, ground: GroundRaster) -> NDArrayU8:
    """Semantic class id of each ray's hit (0 = sky)."""
    sem = np.zeros(hits.t.shape[0], dtype=np.uint8)
    g = hits.kind == KIND_GROUND
    mat = ground.lookup(hits.point_city_m[g, 0], hits.point_city_m[g, 1])
    sem[g] = np.asarray(scene.GROUND_MATERIAL_CLASS, dtype=np.uint8)[mat]
    on = hits.kind == KIND_BOX
    sem[on] = boxes.semantic[hits.box[on]].astype(np.uint8)
    return sem


def shade(
    hits: Hits,
    dirs: NDArrayF64,
    boxes: BoxSet,
    ground: GroundRaster,
    lighting: Lighting,
    world_seed: int,
) -> tuple[NDArrayU8, NDArrayU8]:
    """Colour and semantic class of each ray's hit.

    Args:
        hits: output of `raycast`.
        dirs: the rays' directions (city frame), for the sky gradient.
        boxes: the boxes `hits.box` indexes.
        ground: ground material raster.
        lighting: illumination.
        world_seed: seed of the ground textures.

    Returns:
        (N, 3) uint8 RGB and (N,) uint8 semantic class ids.
    """
    n = hits.t.shape[0]
    rgb = np.zeros((n, 3))
    sem = np.zeros(n, dtype=np.uint8)
    normal = np.zeros((n, 3))
    normal[:, 2] = 1.0

    g = hits.kind == KIND_GROUND
    if np.any(g):
        x, y = hits.point_city_m[g, 0], hits.point_city_m[g, 1]
        mat = ground.lookup(x, y)
        rgb[g] = _ground_color(mat, x, y, world_seed)
        sem[g] = np.asarray(scene.GROUND_MATERIAL_CLASS, dtype=np.uint8)[mat]
    on = hits.kind == KIND_BOX
    if np.any(on):
        b = hits.box[on]
        rgb[on] = _box_color(hits, on, boxes)
        sem[on] = boxes.semantic[b].astype(np.uint8)
        ax = hits.face_axis[on]
        nl = np.zeros((b.size, 3))
        nl[np.arange(b.size), ax] = hits.face_sign[on]
        c, s = np.cos(boxes.yaw_rad[b]), np.sin(boxes.yaw_rad[b])
        normal[on] = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]], axis=1)
    sun = np.asarray(lighting.sun_dir)
    light = lighting.ambient + lighting.sun * np.clip(np.einsum("nc,c->n", normal, sun), 0.0, None)
    rgb *= light[:, None] * np.asarray(lighting.tint)
    sky = hits.kind == KIND_NONE
    if np.any(sky):
        el = np.clip(dirs[sky, 2] / np.linalg.norm(dirs[sky], axis=1), 0.0, 1.0)
        horizon, zenith = np.array([0.78, 0.84, 0.90]), np.array([0.35, 0.52, 0.80])
        rgb[sky] = (horizon + (zenith - horizon) * np.sqrt(el)[:, None]) * np.asarray(lighting.tint)
    out = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return out, sem
