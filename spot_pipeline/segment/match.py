"""Which cluster is which object: size, a quick registration of the mesh, and colour.

A mesh is registered to a cluster with three degrees of freedom (x, y and yaw on the table: a
resting object stands on its base, z up in its frame), from several yaws, by robust
point-to-plane steps; its score is the fraction of the cluster's points that lie on the posed
mesh. Colour compares hue–saturation histograms, which shading changes little.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
import trimesh
from scipy.ndimage import gaussian_filter
from scipy.spatial import cKDTree

from spot_pipeline.camera import project
from spot_pipeline.geometry import make_pose, transform_points
from spot_pipeline.render import raycasting_scene
from spot_pipeline.segment.scene import Cluster

HIST_BINS = (24, 8)
# A white-balance drift or a scan's baked light moves an object's hue and saturation by a bin or two
# between its mesh and a frame: the histograms are blurred by about that much, so that a small shift
# lowers their overlap a little, not to nothing as it does across a hard bin edge.
HUE_BLUR_DEG = 15.0
SAT_BLUR = 0.1  # of full saturation
MIN_COVERAGE = 0.3  # of the posed mesh's visible surface that measured points must cover
BESIDE_WEIGHT = 0.5  # the cost of a cluster's share that lies beside the posed mesh, unexplained


@dataclass
class ObjectTemplate:
    """An object's mesh, prepared for matching: base on z = 0, samples with normals, colours."""

    name: str
    mesh: trimesh.Trimesh  # in the mesh's own frame
    base_z: float  # the mesh frame's z of its lowest point (the table)
    samples: np.ndarray  # (S, 3), base at z = 0
    normals: np.ndarray  # (S, 3)
    tree: cKDTree
    height: float
    radius: float  # of its footprint around the centre of its bounds
    hue_sat: np.ndarray  # (24, 8) normalised histogram
    scene: o3d.t.geometry.RaycastingScene  # of the samples' frame (base on z = 0)

    @classmethod
    def from_mesh(cls, name: str, mesh: trimesh.Trimesh, samples: int = 4000) -> ObjectTemplate:
        """Sample the mesh surface and summarise its size and colours."""
        points, face = trimesh.sample.sample_surface_even(mesh, samples, seed=0)
        base_z = float(mesh.bounds[0, 2])
        points = points - [0.0, 0.0, base_z]
        centre = mesh.bounds.mean(axis=0)[:2]
        visual = mesh.visual.to_color() if hasattr(mesh.visual, "to_color") else mesh.visual
        colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
        hsv = cv2.cvtColor(colors[None], cv2.COLOR_RGB2HSV)[0]
        return cls(
            name,
            mesh,
            base_z,
            points,
            mesh.face_normals[face],
            cKDTree(points),
            float(mesh.extents[2]),
            float(np.linalg.norm(points[:, :2] - centre, axis=1).max()),
            hue_sat_histogram(hsv[:, :2]),
            _raycasting_scene(mesh, base_z),
        )


@dataclass
class Match:
    """A template registered to a cluster: the pose on the table and how well it fits."""

    X_TabO: np.ndarray  # the mesh frame in the table frame
    inliers: np.ndarray  # (M,) bool over the cluster's points
    fit: float  # fraction of the cluster's points on the mesh
    cost: float


def _raycasting_scene(mesh: trimesh.Trimesh, base_z: float) -> o3d.t.geometry.RaycastingScene:
    # In float32 before the shift, as the renderer's scene holds the vertices.
    vertices = np.asarray(mesh.vertices, np.float32) - np.float32([0.0, 0.0, base_z])
    return raycasting_scene(vertices, mesh.faces)


def hue_sat_histogram(hue_sat: np.ndarray) -> np.ndarray:
    """Normalised, blurred 2-D histogram (24 hue × 8 saturation bins) of HSV hue (0–179) and saturation."""
    hist, _, _ = np.histogram2d(hue_sat[:, 0], hue_sat[:, 1], bins=HIST_BINS, range=((0, 180), (0, 256)))
    sigma = (HUE_BLUR_DEG / 360.0 * HIST_BINS[0], SAT_BLUR * HIST_BINS[1])
    hist = gaussian_filter(hist, sigma, mode=("wrap", "nearest"))  # hue is an angle
    return hist / max(hist.sum(), 1e-12)


def register(cluster: Cluster, template: ObjectTemplate, yaws: int = 12) -> Match:
    """The template's best pose on the cluster over `yaws` starting yaws, and its matching cost."""
    inlier_distance = cluster.tolerance
    rng = np.random.default_rng(0)
    points = cluster.points_Tab
    pick = rng.choice(len(points), min(len(points), 1500), replace=False)
    sub = points[pick]
    # The camera sees the near side: the object's centre is up to a radius further away.
    seen_xy = np.median(sub[:, :2], axis=0)
    away = seen_xy - cluster.eye_Tab[:2]
    away /= max(np.linalg.norm(away), 1e-9)
    starts = [
        (yaw, seen_xy + shift * template.radius * away)
        for shift in (0.0, 0.5)
        for yaw in np.linspace(0, 2 * np.pi, yaws, endpoint=False)
    ]
    best = None
    for yaw, centre_xy in starts:
        X = make_pose(_rot_z(yaw), [*centre_xy, 0.0])
        X[:3, 3] -= X[:3, :3] @ np.r_[template.samples[:, :2].mean(axis=0), 0.0]
        X, fit = _icp_on_table(sub, template, X, inlier_distance, max(0.03, 0.3 * template.radius))
        if best is None or fit > best[1]:
            best = (X, fit)
    X_TabO_base, _ = best
    points_O = (points - X_TabO_base[:3, 3]) @ X_TabO_base[:3, :3]
    distance, _ = template.tree.query(points_O)
    inliers = distance < inlier_distance
    # Points in front of the posed mesh (a hand holding it) hide it, and points beside it (their ray
    # misses it: the hand again, or a neighbour it touches) are something else in the cluster; neither
    # is a misfit of the mesh. But what lies beside is left unexplained, and a small mesh fitted to a
    # piece of a larger object (one face of a box) leaves much of it so: that counts, at half weight,
    # as a hand does leave some.
    eye_O = (cluster.eye_Tab - X_TabO_base[:3, 3]) @ X_TabO_base[:3, :3]
    t_hit = _ray_hits(template, eye_O, points_O)
    length = np.linalg.norm(points_O - eye_O, axis=1)
    beside = ~inliers & ~np.isfinite(t_hit)
    hiding = ~inliers & (t_hit > length + inlier_distance)
    fit = float(inliers.sum() / max(len(points) - hiding.sum(), 1))
    unexplained = float(beside.mean())
    X_CO = cluster.X_CTab @ X_TabO_base
    coverage = _coverage(template, eye_O, points_O, 2 * inlier_distance, (cluster.K, X_CO, cluster.size))
    height = float(np.percentile(points[inliers, 2], 98)) if inliers.sum() > 10 else 0.0
    size_error = min(abs(height - template.height) / template.height, 1.0)
    colour = 1.0 - float(np.minimum(hue_sat_histogram(cluster.hue_sat[inliers]), template.hue_sat).sum())
    # Excusing hidden points must not let a mesh hide inside another object: most of what it
    # should show has to be there.
    hidden = 1.0 if coverage < MIN_COVERAGE else 0.0
    cost = (1.0 - fit) + size_error + 0.5 * colour + hidden + BESIDE_WEIGHT * unexplained
    # The mesh frame sits base_z below its base: put that base on the table.
    X_TabO = X_TabO_base @ make_pose(t=[0.0, 0.0, -template.base_z])
    return Match(X_TabO, inliers, fit, cost)


def _ray_hits(template: ObjectTemplate, eye: np.ndarray, points: np.ndarray) -> np.ndarray:
    """How far from the eye the ray through each point (base frame) meets the mesh (inf: it misses)."""
    offset = points - eye
    length = np.linalg.norm(offset, axis=1)
    rays = np.c_[np.broadcast_to(eye, points.shape), offset / length[:, None]].astype(np.float32)
    return template.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()


def _coverage(template: ObjectTemplate, eye: np.ndarray, points: np.ndarray, reach: float, camera) -> float:
    """The share of the mesh surface the camera should see (in its image, facing it, not behind
    another part of the mesh) that has a measured point on it."""
    towards = eye - template.samples
    facing = np.einsum("ij,ij->i", template.normals, towards) > 0
    length = np.linalg.norm(towards, axis=1)
    rays = np.c_[np.broadcast_to(eye, template.samples.shape), -towards / length[:, None]].astype(np.float32)
    t_hit = template.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    K, X_CO, (w, h) = camera
    uv, z = project(K, transform_points(X_CO, template.samples))
    in_image = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    visible = facing & in_image & (t_hit > length - 0.002)
    if not visible.any():
        return 0.0
    distance, _ = cKDTree(points).query(template.samples[visible], distance_upper_bound=reach)
    return float(np.isfinite(distance).mean())


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _icp_on_table(
    points_Tab: np.ndarray,
    template: ObjectTemplate,
    X_TabO: np.ndarray,
    inlier_distance: float,
    first_reach: float,
    steps: int = 14,
) -> tuple[np.ndarray, float]:
    """Robust point-to-plane steps in x, y and yaw, the match radius shrinking from first_reach
    (large objects start far off) to twice the inlier distance; the pose and the inlier fraction."""
    fit = 0.0
    for reach in np.geomspace(first_reach, 2 * inlier_distance, steps):
        p = (points_Tab - X_TabO[:3, 3]) @ X_TabO[:3, :3]  # cluster in the mesh frame
        distance, index = template.tree.query(p, distance_upper_bound=reach)
        ok = np.isfinite(distance)
        fit = float(np.mean(distance < inlier_distance))
        if ok.sum() < 10:
            break
        q, n = template.samples[index[ok]], template.normals[index[ok]]
        p = p[ok]
        residual = np.einsum("ij,ij->i", n, p - q)
        weight = np.minimum(1.0, inlier_distance / np.maximum(np.abs(residual), 1e-9))
        J = np.c_[n[:, 1] * p[:, 0] - n[:, 0] * p[:, 1], n[:, 0], n[:, 1]]  # d/d(yaw, x, y) of the residual
        H = (J * weight[:, None]).T @ J + 1e-6 * np.eye(3)
        delta = -np.linalg.solve(H, (J * weight[:, None]).T @ residual)
        # Moving the points by delta in O is moving the mesh by its inverse in the table frame.
        D = make_pose(_rot_z(delta[0]), [delta[1], delta[2], 0.0])
        X_TabO = X_TabO @ np.linalg.inv(D)
    return X_TabO, fit


def assign(
    clusters: list[Cluster], templates: dict[str, ObjectTemplate], max_cost: float = 1.2, margin: float = 0.15
) -> tuple[dict[str, tuple[int, Match]], str | None]:
    """The candidate (index, match) for each template, none sharing a cluster, and why it is
    unsure (None if sure). Candidates are the clusters and the unions of touching pairs (depth
    edges and a holding hand split one object into pieces)."""
    names = list(templates)
    if len(clusters) < len(names):
        return {}, f"found {len(clusters)} object(s) on the table, expected {len(names)}"
    candidates = _candidates(clusters)
    matches = {
        (c, n): register(candidates[c][1], templates[n]) for c in range(len(candidates)) for n in names
    }
    options = sorted(
        (sum(matches[(c, n)].cost for c, n in zip(combo, names, strict=True)), combo)
        for combo in itertools.permutations(range(len(candidates)), len(names))
        if _disjoint([candidates[c][0] for c in combo])
    )
    total, combo = options[0]
    chosen = {n: (c, matches[(c, n)]) for c, n in zip(combo, names, strict=True)}

    # A different reading puts some object elsewhere: on other clusters, and at another place. Two
    # pieces of one object are the same reading, and so are two unions sharing a piece (a large
    # object split by depth edges registers a little differently on each).
    def elsewhere(c: int, n: str) -> bool:
        shared = candidates[c][0] & candidates[chosen[n][0]][0]
        return not shared and _apart(matches[(c, n)], chosen[n][1])

    rivals = [
        cost for cost, other in options[1:] if any(elsewhere(c, n) for c, n in zip(other, names, strict=True))
    ]
    worst = max(chosen.values(), key=lambda cm: cm[1].cost)
    if worst[1].cost > max_cost:
        name = next(n for n, cm in chosen.items() if cm is worst)
        return chosen, f"no cluster on the table looks like the {name} (best cost {worst[1].cost:.2f})"
    if rivals and rivals[0] - total < margin:
        return chosen, f"two readings of the scene fit almost equally (costs {total:.2f} and {rivals[0]:.2f})"
    return chosen, None


def _candidates(clusters: list[Cluster], touching: float = 0.03) -> list[tuple[frozenset, Cluster]]:
    out = [(frozenset([i]), c) for i, c in enumerate(clusters)]
    trees = [cKDTree(c.points_Tab) for c in clusters]
    for i, j in itertools.combinations(range(len(clusters)), 2):
        gap, _ = trees[i].query(clusters[j].points_Tab, distance_upper_bound=touching)
        if np.isfinite(gap).any():
            out.append((frozenset([i, j]), clusters[i].joined(clusters[j])))
    return out


def _disjoint(members: list[frozenset]) -> bool:
    return sum(len(m) for m in members) == len(frozenset().union(*members))


def _apart(a: Match, b: Match, distance: float = 0.02) -> bool:
    return bool(np.linalg.norm(a.X_TabO[:2, 3] - b.X_TabO[:2, 3]) > distance)
