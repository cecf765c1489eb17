"""The embedded default segmenter, no weights: find the support plane, keep what stands on it,
split it into objects (DBSCAN in 3-D, checked against image connectivity)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..frames import RGBDFrame
from ..models.clustering import dbscan_labels
from .clouds import backproject, flying_pixels, voxel_downsample


@dataclass(frozen=True)
class TabletopConfig:
    max_depth_m: float = 2.5
    plane_voxel_m: float = 0.01
    plane_threshold_m: float = 0.008
    # planes tried, largest in the sample first, until few points are left; the table is the
    # one that fills most of the image (a far floor seen through clutter splits into several
    # slabs at the threshold: tabletop_06's took the first three)
    plane_candidates: int = 8
    # RANSAC runs on this many of the voxel centres (drawn at random), the least-squares refit
    # on all of them: 16-19k centres at 640x480 cost 110 ms of RANSAC, 4,000 cost 25 ms
    plane_sample: int = 4000
    min_plane_fraction: float = 0.08
    min_height_m: float = 0.006  # above the plane: an object, not table noise (near the camera)
    # depth noise grows with the square of the distance (stereo): the height threshold too
    noise_per_m2: float = 0.004
    max_height_m: float = 0.45
    table_cell_m: float = 0.02  # grid of the table's extent
    support_margin_m: float = 0.03
    object_reach_m: float = 0.25  # how far beyond the seen table an object may extend
    min_base_points: int = 10  # points of an object's base over the table: it stands there
    voxel_m: float = 0.004
    eps_m: float = 0.012
    min_object_voxels: int = 25
    # an object's lowest seen points are this close to the table (a ball's visible bottom is
    # ~3 cm up: its underside is hidden and its silhouette loses depth at the edge)
    max_base_height_m: float = 0.045
    min_top_height_m: float = 0.011  # and its top rises above the table's noise
    low_object_m: float = 0.02  # objects lower than this must also differ in colour from the table
    min_contrast: float = 25.0  # RGB distance between a low object and the table around it
    split_min_fraction: float = 0.2  # an image-disconnected part this large becomes its own object
    # objects lying flat, found by colour (see flat_objects): their median depth this much
    # above the table around them, and this large
    flat_min_rise_m: float = 0.002  # measured: a marker lying 1 m away, 2.4 mm over its ring
    flat_min_area_m2: float = 0.0004  # 4 cm²
    flat_max_area_m2: float = 0.06
    seed: int = 0


@dataclass
class SupportPlane:
    """n·x + d = 0 with n pointing away from the table towards the camera side ("up")."""

    normal: np.ndarray  # (3,)
    offset: float  # d
    inliers: int

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset


@dataclass
class TabletopSegmentation:
    plane: SupportPlane | None
    labels: np.ndarray  # (H, W) int32, -1 background, k >= 0 object k
    masks: list[np.ndarray]  # per object (H, W) bool


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """Two unit vectors (2, 3) spanning the plane."""
    a = np.eye(3)[np.argmin(np.abs(normal))]
    e1 = np.cross(normal, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(normal, e1)])


def find_support_plane(points: np.ndarray, config: TabletopConfig) -> SupportPlane | None:
    """RANSAC for the table: of the largest planes that face the camera, the one that
    fills most of the image (its voxel centres, each weighted by 1/distance²: big and near);
    None when there is none.

    Two things keep the choice from flipping with the draw (measured on eight D435 frames,
    24 seeds each: 17 of 192 searches took the floor 2.3 m away or a bin's wall before, none
    now): RANSAC's sample is drawn with weight 1/distance² (the voxel centres are spread evenly
    in space, so a far floor, which fills less of the image than the table, held most of the
    sample and took every candidate), and each candidate is refitted and counted on every
    centre, not on what earlier candidates left of the sample."""
    # every other point: a centimetre voxel still holds a dozen or more, and the voxel sort
    # was half the search (measured on the D435 frames, 24 seeds each: 92 ms a search against
    # 128 ms on every point, no choice flipped, the tables within 3.1 mm of the old ones; every
    # third point flipped one search on bin_sequence/002)
    centres, _ = voxel_downsample(points[::2], config.plane_voxel_m)
    if len(centres) < 3:
        return None
    near_weight = 1.0 / np.maximum(np.linalg.norm(centres, axis=1), 0.2) ** 2  # ~ pixels a voxel
    sample = centres
    if len(centres) > config.plane_sample:
        pick = np.random.default_rng(config.seed).choice(
            len(centres), config.plane_sample, replace=False, p=near_weight / near_weight.sum()
        )
        sample = centres[pick]
    best: tuple[float, SupportPlane] | None = None
    for n, d, taken in _ransac_planes(sample, config):
        if taken < config.min_plane_fraction * len(sample):
            continue
        plane = _refine_plane(SupportPlane(n, d, taken), centres, config.plane_threshold_m)
        if plane.offset < 0:  # orient so the camera (origin) is on the positive side
            plane = SupportPlane(-plane.normal, -plane.offset, plane.inliers)
        n = plane.normal
        if not (abs(n[2]) > 0.3 or abs(n[1]) > 0.5):  # a wall seen edge-on
            continue
        members = np.abs(centres @ n + plane.offset) <= config.plane_threshold_m
        score = float(near_weight[members].sum())  # ~ the pixels it fills
        if best is None or score > best[0]:
            best = (score, plane)
    return None if best is None else best[1]


def _ransac_planes(
    sample: np.ndarray, config: TabletopConfig, iterations: int = 500
) -> list[tuple[np.ndarray, float, int]]:
    """Up to ``config.plane_candidates`` RANSAC planes (unit n, d, points taken), the largest in
    ``sample`` first, each one's points removed before the next; seeded by ``config.seed``.

    Our own, not open3d's ``segment_plane``: that one draws from one generator for the whole
    process, on however many threads OpenMP gives it, so two searches at once (replay's worker
    threads) or another thread count (a Ray worker) drew other planes, and a frame's objects
    came out up to 8 mm apart. Here every hypothesis is scored in one (points x hypotheses)
    product: about as fast (4,000 points x 500 hypotheses a candidate)."""
    rng = np.random.default_rng(config.seed)
    out: list[tuple[np.ndarray, float, int]] = []
    remaining = np.arange(len(sample))
    for _ in range(config.plane_candidates):
        if len(remaining) < max(50, config.min_plane_fraction * len(sample)):
            break
        pts = sample[remaining]
        tri = pts[rng.integers(0, len(pts), size=(iterations, 3))]  # (I, 3 points, 3)
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (I, 3)
        length = np.linalg.norm(normals, axis=1)
        keep = length > 1e-9  # three points on a line make no plane
        if not keep.any():
            break
        normals = normals[keep] / length[keep, None]
        offsets = -(normals * tri[keep, 0]).sum(1)
        counts = (np.abs(pts @ normals.T + offsets) <= config.plane_threshold_m).sum(0)  # (I,)
        best = int(np.argmax(counts))
        inl = np.flatnonzero(
            np.abs(pts @ normals[best] + offsets[best]) <= config.plane_threshold_m
        )
        out.append((normals[best], float(offsets[best]), len(inl)))
        remaining = np.delete(remaining, inl)
    return out


def _refine_plane(
    plane: SupportPlane, points: np.ndarray, threshold: float, rounds: int = 10
) -> SupportPlane:
    """Least-squares refit on the inliers (RANSAC's plane passes through 3 noisy points, so it
    is tilted by up to a threshold across the table), repeated until the inliers stop changing
    (at most ``rounds`` times): the plane is then the fit of that set, not of where RANSAC
    started."""
    n, d = plane.normal, plane.offset
    members = np.abs(points @ n + d) <= threshold
    for _ in range(rounds):
        inl = points[members]
        if len(inl) < 3:
            break
        centre = inl.mean(0)
        _, _, vt = np.linalg.svd(inl - centre, full_matrices=False)
        n_new = vt[2] if vt[2] @ n > 0 else -vt[2]
        n, d = n_new, float(-n_new @ centre)
        now = np.abs(points @ n + d) <= threshold
        if np.array_equal(now, members):
            break
        members = now
    return SupportPlane(n, d, int(members.sum()))


def height_noise_floor(z: np.ndarray, config: TabletopConfig) -> np.ndarray:
    """The height above the plane (same shape as ``z``, the points' depth) below which a
    point is the table's noise: stereo depth noise grows with the square of the distance."""
    return np.maximum(
        config.min_height_m, config.min_height_m * 0.25 + 2.0 * config.noise_per_m2 * z**2
    )


def table_region(
    points_2d: np.ndarray, cell: float, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy grid of the table (holes where objects occlude it filled), dilated by margin."""
    lo = points_2d.min(0) - margin - cell
    idx = np.floor((points_2d - lo) / cell).astype(int)
    shape = idx.max(0) + 2
    grid = np.zeros(shape, dtype=bool)
    grid[idx[:, 0], idx[:, 1]] = True
    grid = ndimage.binary_closing(grid, iterations=2)
    comp, n = ndimage.label(grid)
    if n > 1:  # the table is the largest piece; coplanar bits elsewhere (a chair seat) are not
        grid = comp == (np.argmax(np.bincount(comp.ravel())[1:]) + 1)
    grid = ndimage.binary_fill_holes(grid)
    grid = ndimage.binary_dilation(grid, iterations=max(1, round(margin / cell)))
    return grid, lo


def over_grid(
    grid: np.ndarray, lo: np.ndarray, points_2d: np.ndarray, cell: float, reach: float = 0.0
) -> np.ndarray:
    """Which points (P, 2 in the table's plane) lie over the table grid, or within ``reach``
    of it (P,) bool."""
    return over_grids(grid, lo, points_2d, cell, (reach,))[0]


def over_grids(
    grid: np.ndarray,
    lo: np.ndarray,
    points_2d: np.ndarray,
    cell: float,
    reaches: tuple[float, ...],
) -> list[np.ndarray]:
    """:func:`over_grid` for several reaches at once: the points' cells are found once (on a
    frame's 300,000 points that is most of the work)."""
    pad = int(np.ceil(max(reaches) / cell)) if max(reaches) > 0 else 0
    padded = np.pad(grid, pad)
    idx = np.floor((points_2d - (lo - pad * cell)) / cell).astype(int)
    inside = (idx >= 0).all(1) & (idx < padded.shape).all(1)
    rows, cols = idx[inside, 0], idx[inside, 1]
    out = []
    for reach in reaches:
        steps = int(np.ceil(reach / cell)) if reach > 0 else 0
        g = ndimage.binary_dilation(padded, iterations=steps) if steps else padded
        hit = np.zeros(len(points_2d), dtype=bool)
        hit[inside] = g[rows, cols]
        out.append(hit)
    return out


def _masks_from_pixels(
    flat_pix: np.ndarray, h: int, w: int, split_fraction: float
) -> list[np.ndarray]:
    """Full-size masks from an object's pixels: closed and hole-filled (in a crop, for speed),
    and split where the image says the 3-D cluster is really several pieces."""
    v, u = np.divmod(flat_pix, w)
    pad = 3
    v0, v1 = max(0, v.min() - pad), min(h, v.max() + pad + 1)
    u0, u1 = max(0, u.min() - pad), min(w, u.max() + pad + 1)
    crop = np.zeros((v1 - v0, u1 - u0), dtype=bool)
    crop[v - v0, u - u0] = True
    crop = ndimage.binary_fill_holes(ndimage.binary_closing(crop, iterations=2))
    comp, n = ndimage.label(crop)
    pieces = [crop]
    if n > 1:
        sizes = np.bincount(comp.ravel())[1:]
        pieces = [comp == c for c in np.flatnonzero(sizes >= split_fraction * sizes.sum()) + 1]
    out = []
    for piece in pieces:
        full = np.zeros((h, w), dtype=bool)
        full[v0:v1, u0:u1] = piece
        out.append(full)
    return out


def colour_contrast(color: np.ndarray, mask: np.ndarray, ring_px: int = 6) -> float:
    """RGB distance between the median colour inside a mask and in a ring around it."""
    ys, xs = np.nonzero(mask)
    y0, y1 = max(0, ys.min() - ring_px - 1), min(mask.shape[0], ys.max() + ring_px + 2)
    x0, x1 = max(0, xs.min() - ring_px - 1), min(mask.shape[1], xs.max() + ring_px + 2)
    crop = mask[y0:y1, x0:x1]
    ring = ndimage.binary_dilation(crop, iterations=ring_px) & ~ndimage.binary_dilation(
        crop, iterations=2
    )
    c = color[y0:y1, x0:x1].astype(np.float64)
    if not ring.any():
        return float("inf")
    return float(np.linalg.norm(np.median(c[crop], axis=0) - np.median(c[ring], axis=0)))


def base_out_of_view(
    points: np.ndarray, heights: np.ndarray, plane: SupportPlane, frame: RGBDFrame
) -> bool:
    """Is an object's base hidden because it lies outside the image (an object cut by the
    frame's edge), rather than missing because the object floats (a hand, an arm reaching in)?
    The table straight below its lowest seen points projects outside the image."""
    low = points[heights <= np.percentile(heights, 10)]
    feet = low - np.outer(low @ plane.normal + plane.offset, plane.normal)  # (P, 3) on the table
    cam = frame.camera
    z = np.maximum(feet[:, 2], 1e-6)
    u = cam.fx * feet[:, 0] / z + cam.cx
    v = cam.fy * feet[:, 1] / z + cam.cy
    outside = (feet[:, 2] <= 0) | (u < 0) | (u >= cam.width) | (v < 0) | (v >= cam.height)
    return bool(outside.mean() >= 0.5)


def segment_tabletop(
    frame: RGBDFrame, config: TabletopConfig = TabletopConfig()
) -> TabletopSegmentation:
    """Object masks of everything standing (or lying flat) on the support plane."""
    h, w = frame.depth.shape
    depth = frame.depth_m
    depth = np.where(depth <= config.max_depth_m, depth, 0.0)
    pts, pix = backproject(depth, frame.camera)
    labels = np.full(h * w, -1, dtype=np.int32)
    plane = find_support_plane(pts, config) if len(pts) else None
    if plane is None:
        return TabletopSegmentation(None, labels.reshape(h, w), [])
    height = plane.height(pts)
    basis = plane_basis(plane.normal)
    table = np.abs(height) <= config.plane_threshold_m
    grid, lo = table_region(pts[table] @ basis.T, config.table_cell_m, config.support_margin_m)
    above = (height > height_noise_floor(pts[:, 2], config)) & (height < config.max_height_m)
    above &= ~flying_pixels(depth, 0.03).ravel()[pix]
    cand = np.flatnonzero(above)
    # Near the table for clustering; each cluster must then stand on the table (below). A tall
    # object at the far edge of the view hides all the table around and under it, so its own
    # points need not lie over table seen in this frame; its base does.
    planar = pts @ basis.T
    over_table = over_grid(grid, lo, planar, config.table_cell_m)
    cand = cand[over_grid(grid, lo, planar[cand], config.table_cell_m, config.object_reach_m)]
    masks = _standing_objects(frame, pts, pix, height, cand, over_table[cand], plane, config)
    masks += flat_objects(frame, pts, pix, height, over_table, masks, config)
    out = labels.reshape(h, w)
    for i, m in enumerate(masks):
        out[m & (out < 0)] = i
    return TabletopSegmentation(plane, out, masks)


def _standing_objects(
    frame: RGBDFrame,
    pts: np.ndarray,
    pix: np.ndarray,
    height: np.ndarray,
    cand: np.ndarray,
    on_table: np.ndarray,
    plane: SupportPlane,
    config: TabletopConfig,
) -> list[np.ndarray]:
    """Masks of the clusters of candidate points ``cand`` (indices into ``pts``; ``on_table``:
    which of them lie over the table) that stand on the table."""
    if len(cand) == 0:
        return []
    h, w = frame.depth.shape
    centres, inverse = voxel_downsample(pts[cand], config.voxel_m)
    vox_labels = dbscan_labels(centres, config.eps_m, 5)
    point_labels = vox_labels[inverse]
    masks: list[np.ndarray] = []
    counts = (
        np.bincount(vox_labels[vox_labels >= 0]) if (vox_labels >= 0).any() else np.zeros(0, int)
    )
    obj_height = height[cand]
    for k in np.argsort(-counts):
        if counts[k] < config.min_object_voxels:
            continue
        members = point_labels == k
        hk = obj_height[members]
        z = float(np.median(pts[cand[members], 2]))
        # stands on the table (its bottom is near the plane) and rises above the table's noise,
        # which grows with distance
        min_top = max(config.min_top_height_m, 4.0 * config.noise_per_m2 * z * z)
        if np.percentile(hk, 95) < min_top:
            continue
        # its base is near the plane and over the table: a tall object seen from above shows
        # little of its bottom, so a few points suffice (not a percentile of all of them)
        base = hk < config.max_base_height_m
        if np.count_nonzero(
            base & on_table[members]
        ) < config.min_base_points and not base_out_of_view(pts[cand[members]], hk, plane, frame):
            continue  # floating above the table, or standing beside it (but within reach)
        flat_pix = pix[cand[members]]
        for mask in _masks_from_pixels(flat_pix, h, w, config.split_min_fraction):
            # a low, flat patch that looks like the table around it is a depth artefact of the
            # table (dark or shiny spots), not an object lying on it
            if (
                np.percentile(hk, 95) < config.low_object_m
                and colour_contrast(frame.color, mask) < config.min_contrast
            ):
                continue
            masks.append(mask)
    return masks


def flat_objects(
    frame: RGBDFrame,
    pts: np.ndarray,
    pix: np.ndarray,
    height: np.ndarray,
    on_table: np.ndarray,
    found: list[np.ndarray],
    config: TabletopConfig,
) -> list[np.ndarray]:
    """Objects lying flat (a marker, a spoon, a phone): at a metre the depth camera lifts them
    only a few millimetres above the table, inside its noise pixel by pixel. Found by colour
    instead: image regions over the table that differ from the table's local colour, whose
    depth as a whole (the median over the region) stands clear of the table around them.
    Shadows, stains and wood grain differ in colour but not in height."""
    h, w = frame.depth.shape
    color = frame.color.astype(np.float32)
    over = np.zeros(h * w, dtype=bool)
    over[pix[on_table]] = True
    over = over.reshape(h, w)
    hmap = np.full(h * w, np.nan)
    hmap[pix] = height
    hmap = hmap.reshape(h, w)
    table = over & (np.abs(hmap) <= config.plane_threshold_m)
    # the table's local colour: a normalised box filter over table pixels only
    size = max(15, (w // 20) | 1)
    weight = ndimage.uniform_filter(table.astype(np.float32), size)
    local = (
        np.stack([ndimage.uniform_filter(color[..., c] * table, size) for c in range(3)], -1)
        / np.maximum(weight, 1e-6)[..., None]
    )
    differs = (np.linalg.norm(color - local, axis=-1) > config.min_contrast) & (weight > 0.2)
    differs &= over
    if found:  # next to an object found already: its own lower part, or its shadow
        differs &= ~ndimage.binary_dilation(np.logical_or.reduce(found), iterations=8)
    differs = ndimage.binary_opening(differs, iterations=1)
    comp, n = ndimage.label(differs)
    if n == 0:
        return []
    z_img = np.zeros(h * w)
    z_img[pix] = pts[:, 2]
    z_img = z_img.reshape(h, w)
    sizes = np.bincount(comp.ravel())
    out = []
    pad = 8
    for k, box in enumerate(ndimage.find_objects(comp), start=1):
        if box is None or sizes[k] < 30:
            continue
        # everything in the component's padded bounding box (the ring needs the margin)
        ys = slice(max(0, box[0].start - pad), min(h, box[0].stop + pad))
        xs = slice(max(0, box[1].start - pad), min(w, box[1].stop + pad))
        region = comp[ys, xs] == k
        hc, zc, tc = hmap[ys, xs], z_img[ys, xs], table[ys, xs]
        hk = hc[region]
        hk = hk[np.isfinite(hk)]
        if len(hk) < 0.5 * region.sum():
            continue
        z = float(np.median(zc[region][zc[region] > 0]))
        area = region.sum() * (z / frame.camera.fx) * (z / frame.camera.fy)  # m²
        if not config.flat_min_area_m2 <= area <= config.flat_max_area_m2:
            continue
        ring = ndimage.binary_dilation(region, iterations=6) & ~ndimage.binary_dilation(
            region, iterations=2
        )
        around = hc[ring & tc]
        if len(around) < max(20, 0.8 * ring.sum()):
            # not lying on the table but at its edge (the floor beyond, a border, the line
            # where a bin's floor meets its wall). Measured on the real frames, the share of
            # the ring on the table: candidates out on the table 0.83-1.0, bin_sequence/000's
            # floor-wall line 0.72, strips along the table's or the image's border 0.37-0.65
            continue
        rise = float(np.median(hk) - np.median(around))
        if rise >= config.flat_min_rise_m and np.percentile(hk, 95) < config.low_object_m:
            mask = np.zeros((h, w), dtype=bool)
            mask[ys, xs] = ndimage.binary_fill_holes(ndimage.binary_closing(region, iterations=2))
            out.append(mask)
    return out
