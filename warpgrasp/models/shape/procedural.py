"""Procedural meshes of household objects, for learning the bundled category models and for
synthetic test scenes.

Every generator takes a ``numpy.random.Generator`` and returns a ``trimesh.Trimesh`` in metres,
z up, its axis of revolution (or bounding-box centre, for boxes) on the z axis and centred at
half height. Size ranges follow real objects (see each docstring). Handles point along +x.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import trimesh

SECTIONS = 32  # facets around an axis of revolution: fine enough for grasping, few vertices


PROFILE_STEP = 0.012  # longest profile segment, metres: warped meshes bend where vertices are


def _resample(profile: np.ndarray, step: float = PROFILE_STEP) -> np.ndarray:
    """Insert points so that no segment of the (radius, z) polyline is longer than ``step``."""
    out = [profile[0]]
    for a, b in itertools.pairwise(profile):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.extend(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    return np.asarray(out)


def _revolve(profile: np.ndarray, sections: int = SECTIONS) -> trimesh.Trimesh:
    """Revolve a closed (radius, z) profile, from the axis round to the axis, about z."""
    profile = _resample(np.asarray(profile, dtype=np.float64))
    mesh = trimesh.creation.revolve(profile, sections=sections)
    mesh.merge_vertices()
    mesh.fix_normals()
    return mesh


def tube(path: np.ndarray, radii: tuple[float, float], sides: int = 8) -> trimesh.Trimesh:
    """A tube of elliptical cross-section (radii along the path's normal and binormal) along a
    polyline path (K, 3) lying in the xz plane; capped at both ends."""
    path = np.asarray(path, dtype=np.float64)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    binormal = np.broadcast_to(np.array([0.0, 1.0, 0.0]), tangent.shape)  # plane normal
    normal = np.cross(binormal, tangent)
    ang = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    ring = (radii[0] * np.cos(ang))[None, :, None] * normal[:, None, :] + (radii[1] * np.sin(ang))[
        None, :, None
    ] * binormal[:, None, :]
    verts = (path[:, None, :] + ring).reshape(-1, 3)  # (K*sides, 3)
    k = path.shape[0]
    i, j = np.meshgrid(np.arange(k - 1), np.arange(sides), indexing="ij")
    a = i * sides + j
    b = i * sides + (j + 1) % sides
    c = a + sides
    d = b + sides
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    # end caps: a centre vertex per end
    centres = np.stack([path[0], path[-1]])
    start, end = len(verts), len(verts) + 1
    verts = np.vstack([verts, centres])
    ring_idx = np.arange(sides)
    cap0 = np.stack([np.full(sides, start), (ring_idx + 1) % sides, ring_idx], -1)
    cap1 = np.stack(
        [np.full(sides, end), (k - 1) * sides + ring_idx, (k - 1) * sides + (ring_idx + 1) % sides],
        -1,
    )
    mesh = trimesh.Trimesh(verts, np.vstack([faces, cap0, cap1]), process=True)
    mesh.fix_normals()
    return mesh


def _centre_height(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = mesh.bounds[:, 2]
    mesh.apply_translation([0.0, 0.0, -(lo + hi) / 2.0])
    return mesh


def _open_vessel_profile(
    r_bottom: float,
    r_top: float,
    height: float,
    wall: float,
    floor: float,
    bulge: float = 0.0,
    n: int = 8,
) -> np.ndarray:
    """Profile of a thin-walled open vessel: outer wall up, rim, inner wall down, floor."""
    z = np.linspace(0.0, height, n)
    frac = z / height
    r_out = r_bottom + (r_top - r_bottom) * frac + bulge * np.sin(np.pi * frac)
    zi = np.linspace(height, floor, n)
    fi = zi / height
    r_in = r_bottom + (r_top - r_bottom) * fi + bulge * np.sin(np.pi * fi) - wall
    outer = np.stack([r_out, z], 1)
    inner = np.stack([r_in, zi], 1)
    return np.vstack([[0.0, 0.0], outer, inner, [0.0, floor]])


def mug(rng: np.random.Generator) -> trimesh.Trimesh:
    """A mug: 7–10 cm wide, 7.5–11 cm tall, a handle of varied reach, height and thickness."""
    diameter = rng.uniform(0.07, 0.10)
    height = rng.uniform(0.075, 0.11)
    r_top = diameter / 2
    r_bottom = r_top * rng.uniform(0.78, 1.0)
    bulge = r_top * rng.uniform(-0.04, 0.08)
    wall = rng.uniform(0.003, 0.006)
    body = _revolve(
        _open_vessel_profile(r_bottom, r_top, height, wall, rng.uniform(0.006, 0.012), bulge)
    )
    # handle: a D-shaped arc in the xz plane on the +x side
    z_top = height * rng.uniform(0.72, 0.88)
    z_bot = height * rng.uniform(0.15, 0.35)
    reach = rng.uniform(0.022, 0.04)
    squareness = rng.uniform(0.0, 0.6)
    t = np.linspace(-np.pi / 2, np.pi / 2, 14)
    zc, zr = (z_top + z_bot) / 2, (z_top - z_bot) / 2
    shape = np.cos(t) ** (1.0 - 0.7 * squareness)
    r_at = lambda z: r_bottom + (r_top - r_bottom) * z / height  # noqa: E731
    x = r_at(zc + zr * np.sin(t)) - 0.004 + reach * shape
    path = np.stack([x, np.zeros_like(x), zc + zr * np.sin(t)], 1)[::-1]
    thick = rng.uniform(0.004, 0.0075)
    handle = tube(path, (thick, thick * rng.uniform(1.0, 1.8)))
    mug_mesh = trimesh.util.concatenate([body, handle])
    assert isinstance(mug_mesh, trimesh.Trimesh)
    return _centre_height(mug_mesh)


def cup(rng: np.random.Generator) -> trimesh.Trimesh:
    """A cup or tumbler without a handle: 6–9 cm at the rim, 8–15 cm tall, often tapered."""
    r_top = rng.uniform(0.03, 0.045)
    height = rng.uniform(0.08, 0.15)
    r_bottom = r_top * rng.uniform(0.62, 0.95)
    wall = rng.uniform(0.0015, 0.004)
    return _centre_height(_revolve(_open_vessel_profile(r_bottom, r_top, height, wall, 0.005)))


def bowl(rng: np.random.Generator) -> trimesh.Trimesh:
    """A bowl: 12–25 cm across, 35–55% as deep as it is wide, with a low foot ring."""
    diameter = rng.uniform(0.12, 0.25)
    r_top = diameter / 2
    height = diameter * rng.uniform(0.35, 0.55) / 1.0 * 0.9
    r_foot = r_top * rng.uniform(0.35, 0.5)
    foot = min(0.006, height * 0.1)
    wall = rng.uniform(0.003, 0.006)
    power = rng.uniform(1.6, 2.6)  # wall curvature
    s = np.linspace(0.0, 1.0, 9)
    z_out = foot + (height - foot) * s
    r_out = r_foot + (r_top - r_foot) * (1.0 - (1.0 - s) ** power)
    r_in = np.clip(r_out - wall, 0.0, None)[::-1]
    z_in = np.maximum(z_out + wall * 0.5, foot + wall)[::-1]
    profile = np.vstack(
        [
            [0.0, foot],
            [r_foot * 0.9, foot],
            [r_foot * 0.95, 0.0],
            [r_foot, 0.0],
            np.stack([r_out, z_out], 1)[1:],
            np.stack([r_in, z_in], 1)[:-1],
            [0.0, foot + wall],
        ]
    )
    return _centre_height(_revolve(profile))


def plate(rng: np.random.Generator) -> trimesh.Trimesh:
    """A plate: 16–28 cm across, 1.5–3 cm tall, a flat well and a sloped rim."""
    r = rng.uniform(0.08, 0.14)
    height = rng.uniform(0.015, 0.03)
    well = r * rng.uniform(0.55, 0.7)
    t = rng.uniform(0.003, 0.005)
    profile = np.array(
        [
            [0.0, 0.0],
            [well * 0.9, 0.0],
            [well, t * 0.5],
            [r, height],
            [r, height + t * 0.5],
            [r - t, height + t * 0.5],
            [well - t * 0.5, t * 1.5],
            [0.0, t * 1.5],
        ]
    )
    return _centre_height(_revolve(profile))


def bottle(rng: np.random.Generator) -> trimesh.Trimesh:
    """A bottle: 15–30 cm tall, 5–9 cm wide, shoulders from round to square, a neck and cap."""
    height = rng.uniform(0.15, 0.30)
    r_body = rng.uniform(0.025, 0.045)
    r_neck = rng.uniform(0.010, 0.017)
    neck_len = height * rng.uniform(0.08, 0.18)
    shoulder_len = height * rng.uniform(0.1, 0.25)
    body_len = height - neck_len - shoulder_len
    roundness = rng.uniform(0.4, 2.5)
    s = np.linspace(0.0, 1.0, 7)[1:]
    shoulder_r = r_neck + (r_body - r_neck) * (1.0 - s**roundness)
    profile = np.vstack(
        [
            [0.0, 0.0],
            [r_body * 0.92, 0.0],
            [r_body, 0.006],
            [r_body, body_len],
            np.stack([shoulder_r, body_len + s * shoulder_len], 1),
            [r_neck, height - 0.01],
            [r_neck * 1.15, height - 0.01],
            [r_neck * 1.15, height],
            [0.0, height],
        ]
    )
    return _centre_height(_revolve(profile))


def can(rng: np.random.Generator) -> trimesh.Trimesh:
    """A drink or food can: 5.3–10 cm wide, 7–16 cm tall, with rims."""
    r = rng.uniform(0.0265, 0.05)
    height = rng.uniform(0.07, 0.16)
    rim = 0.002
    profile = np.array(
        [
            [0.0, 0.003],
            [r * 0.85, 0.0],
            [r - rim, 0.0],
            [r, 0.006],
            [r, height - 0.006],
            [r - rim, height],
            [r * 0.85, height],
            [r * 0.8, height - 0.003],
            [0.0, height - 0.003],
        ]
    )
    return _centre_height(_revolve(profile))


def box(rng: np.random.Generator) -> trimesh.Trimesh:
    """A box: one side 4–8 cm (graspable across it), the others 5–25 cm, centred."""
    short = rng.uniform(0.04, 0.08)
    other = rng.uniform(0.05, 0.25, size=2)
    extents = np.array([other[0], short, other[1]])
    extents[0] = max(extents[0], short)  # x is the long horizontal side
    cube = trimesh.creation.box(extents=extents)
    verts, faces = trimesh.remesh.subdivide_to_size(
        cube.vertices, cube.faces, max_edge=0.03, max_iter=6
    )
    mesh = trimesh.Trimesh(verts, faces)
    mesh.merge_vertices()
    return mesh


def open_box(rng: np.random.Generator) -> trimesh.Trimesh:
    """An open-topped box or tray (a container things stand in): 12-35 cm footprint, 5-15 cm
    tall, walls 3-8 mm thick, centred at half height."""
    lx, ly = np.sort(rng.uniform(0.12, 0.35, size=2))[::-1]
    height = rng.uniform(0.05, 0.15)
    t = rng.uniform(0.003, 0.008)
    parts = [((lx, ly, t), (0.0, 0.0, t / 2))]  # floor
    for sx in (-1, 1):
        parts.append(((t, ly, height), (sx * (lx - t) / 2, 0.0, height / 2)))
    for sy in (-1, 1):
        parts.append(((lx - 2 * t, t, height), (0.0, sy * (ly - t) / 2, height / 2)))
    walls = []
    for extents, centre in parts:
        wall = trimesh.creation.box(extents=extents)
        verts, faces = trimesh.remesh.subdivide_to_size(
            wall.vertices, wall.faces, max_edge=0.03, max_iter=8
        )
        wall = trimesh.Trimesh(verts, faces)
        wall.apply_translation(centre)
        walls.append(wall)
    mesh = trimesh.util.concatenate(walls)
    assert isinstance(mesh, trimesh.Trimesh)
    mesh.merge_vertices()
    return _centre_height(mesh)


def mug_tree(rng: np.random.Generator) -> trimesh.Trimesh:
    """A mug tree (a stand mugs hang on by their handles): a round base 12-18 cm across, a post
    20-35 cm tall and 1.8-3.2 cm thick, and one to three branches 7-12 cm long, 7-11 mm thick,
    rising 15-45 degrees. Branch 0, the highest, points along +x (the one a demonstration uses);
    the others point elsewhere, lower down. Measured on the real tree in ../shared/data/clouds:
    a post about 30 cm tall with one branch at 21 cm reaching about 5 cm past the post."""
    base_r = rng.uniform(0.06, 0.09)
    base_t = rng.uniform(0.01, 0.02)
    post_r = rng.uniform(0.009, 0.016)
    height = rng.uniform(0.20, 0.35)
    parts = [
        trimesh.creation.cylinder(
            radius=base_r, height=base_t, sections=SECTIONS
        ).apply_translation([0.0, 0.0, base_t / 2]),
        trimesh.creation.cylinder(radius=post_r, height=height, sections=12).apply_translation(
            [0.0, 0.0, height / 2]
        ),
    ]
    branches = int(rng.integers(1, 4))
    azimuths = [0.0, *np.sort(rng.uniform(0.6, 2 * np.pi - 0.6, size=branches - 1))]
    for k, azimuth in enumerate(azimuths):
        top = height * (rng.uniform(0.72, 0.9) if k == 0 else rng.uniform(0.45, 0.7))
        rise = np.deg2rad(rng.uniform(15.0, 45.0))
        length = rng.uniform(0.07, 0.12)
        s = np.linspace(0.0, 1.0, 8)[:, None]
        path = np.hstack(
            [s * length * np.cos(rise), np.zeros_like(s), top + s * length * np.sin(rise)]
        )
        radius = rng.uniform(0.0035, 0.0055)
        branch = tube(path, (radius, radius), sides=8)
        branch.apply_transform(trimesh.transformations.rotation_matrix(azimuth, [0.0, 0.0, 1.0]))
        parts.append(branch)
    walls = []
    for part in parts:
        verts, faces = trimesh.remesh.subdivide_to_size(
            part.vertices, part.faces, max_edge=0.02, max_iter=8
        )
        walls.append(trimesh.Trimesh(verts, faces))
    mesh = trimesh.util.concatenate(walls)
    assert isinstance(mesh, trimesh.Trimesh)
    mesh.merge_vertices()
    return _centre_height(mesh)


# What real objects of each category measure standing upright (metres): height, the larger
# horizontal extent (handles included) and, where it separates categories, height / width
# (a bowl is deeper than a plate, a cup or mug deeper than a bowl: a 12 x 4.9 cm bowl was
# named a cup without it; a partial view can halve the width, hence the wide tops).
# Wider than the generators' own ranges: the bundled models carry these as size priors for
# naming, and a fit scales a model to the object. Set from ordinary household objects: the
# annotated real frames' (a 20-22 cm wipes canister and a 10 cm nut can are cans) and the
# household meshes in ../shared/data (a 25 cm bleach bottle 10 cm wide, a 6.6 cm cup, plates
# 2.3-2.7 cm tall at 0.10-0.15 of their width, bowls 0.34-0.41, a mug 0.69 with its handle;
# the widest generated mug 0.52).
SIZE_PRIORS: dict[str, dict[str, tuple[float, float]]] = {
    "mug": {"height": (0.07, 0.12), "width": (0.085, 0.15), "height_to_width": (0.52, 1.6)},
    "cup": {"height": (0.06, 0.16), "width": (0.06, 0.11), "height_to_width": (0.6, 3.0)},
    "bowl": {"height": (0.035, 0.125), "width": (0.10, 0.25), "height_to_width": (0.22, 2.0)},
    "plate": {"height": (0.01, 0.035), "width": (0.14, 0.30), "height_to_width": (0.03, 0.2)},
    "bottle": {"height": (0.12, 0.33), "width": (0.04, 0.11)},
    "can": {"height": (0.04, 0.24), "width": (0.05, 0.13)},
    "box": {"height": (0.03, 0.25), "width": (0.05, 0.30)},
    "open_box": {"height": (0.05, 0.15), "width": (0.12, 0.35)},
    "mug_tree": {"height": (0.18, 0.45), "width": (0.10, 0.30)},
}

GENERATORS: dict[str, Callable[[np.random.Generator], trimesh.Trimesh]] = {
    "mug": mug,
    "cup": cup,
    "bowl": bowl,
    "plate": plate,
    "bottle": bottle,
    "can": can,
    "box": box,
    "open_box": open_box,
    "mug_tree": mug_tree,
}

# Seed ranges: the bundled models learn from seeds [0, TRAIN_SEEDS); tests and benchmarks draw
# held-out instances from HELD_OUT_SEED_START upwards so they never see a training instance.
TRAIN_SEEDS = 16
HELD_OUT_SEED_START = 10_000


def generate(category: str, seed: int) -> trimesh.Trimesh:
    """One instance of ``category`` from an integer seed (the same seed gives the same mesh)."""
    try:
        gen = GENERATORS[category]
    except KeyError:
        raise ValueError(
            f"no procedural generator for category {category!r}; known: {sorted(GENERATORS)}"
        ) from None
    return gen(np.random.default_rng([_cat_id(category), seed]))


def _cat_id(category: str) -> int:
    """A stable small integer per category (Python's hash() is salted per process)."""
    return sum((i + 1) * ord(c) for i, c in enumerate(category))


def partial_view(
    mesh: trimesh.Trimesh,
    count: int,
    rng: np.random.Generator,
    view_dir: np.ndarray | None = None,
    noise_m: float = 0.001,
) -> np.ndarray:
    """What a depth camera looking along ``view_dir`` sees of ``mesh``: ``count`` surface points
    (count, 3) in the mesh's frame with Gaussian noise. Visibility by open3d's hidden point
    removal on a dense surface sample; view_dir defaults to a random direction."""
    import open3d as o3d

    if view_dir is None:
        view_dir = rng.normal(size=3)
    view_dir = np.asarray(view_dir, float) / np.linalg.norm(view_dir)
    dense = np.asarray(
        trimesh.sample.sample_surface(mesh, max(20 * count, 20000), seed=int(rng.integers(2**31)))[
            0
        ]
    )
    centre = mesh.bounds.mean(0)
    dist = 0.6 + np.linalg.norm(mesh.extents)
    camera = centre - view_dir * dist
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dense))
    _, visible = pcd.hidden_point_removal(camera, dist * 200.0)
    seen = dense[np.asarray(visible)]
    pick = rng.choice(len(seen), count, replace=len(seen) < count)
    return seen[pick] + rng.normal(scale=noise_m, size=(count, 3))
