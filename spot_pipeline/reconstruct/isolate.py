"""Find the scanned object: the table plane by RANSAC, the object as a cluster above it."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from spot_pipeline.camera import backproject, project
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import invert, make_pose, transform_points


@dataclass
class ObjectRegion:
    """The object's place on the table: a prism over its footprint, in the table frame.

    X_WTab: table frame in the scan's world (z up along the table normal, origin on the plane
    below the footprint's centre). footprint: (M, 2) convex polygon in table x, y; height: top z.
    """

    X_WTab: np.ndarray
    footprint: np.ndarray
    height: float
    points_Tab: np.ndarray  # (N, 3) isolated object points, table frame
    colors: np.ndarray  # (N, 3) uint8


def _frame_points(
    capture: Capture, i: int, X_WC: np.ndarray, max_depth: float
) -> tuple[np.ndarray, np.ndarray]:
    frame = capture.frame(i)
    valid = (frame.depth > 0) & (frame.depth < max_depth)
    return transform_points(X_WC, backproject(frame.K, frame.depth, valid)), frame.rgb[valid]


def orbit_centre(X_WC: np.ndarray) -> np.ndarray:
    """The point closest (least squares) to every camera's optical axis."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for X in X_WC:
        d = X[:3, 2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ X[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def table_frame(plane: np.ndarray, origin_W: np.ndarray, cameras_W: np.ndarray) -> np.ndarray:
    """Table frame X_WTab: z along the plane normal towards the cameras, origin = origin_W on the plane."""
    n = plane[:3] / np.linalg.norm(plane[:3])
    d = plane[3] / np.linalg.norm(plane[:3])
    if np.mean(cameras_W @ n + d) < 0:
        n, d = -n, -d
    origin = origin_W - (origin_W @ n + d) * n
    # x: the world x axis laid onto the plane (any fixed choice works; this one is reproducible)
    x = np.array([1.0, 0, 0]) - n[0] * n
    if np.linalg.norm(x) < 0.3:
        x = np.array([0, 0, 1.0]) - n[2] * n
    x /= np.linalg.norm(x)
    return make_pose(np.stack([x, np.cross(n, x), n], axis=1), origin)


def plane_towards(cloud: o3d.geometry.PointCloud, threshold: float, viewpoint: np.ndarray) -> np.ndarray:
    """The dominant plane (a, b, c, d) by RANSAC, unit normal, oriented so the viewpoint is above it."""
    o3d.utility.random.seed(0)
    plane, _ = cloud.segment_plane(threshold, ransac_n=3, num_iterations=1000)
    plane = np.asarray(plane) / np.linalg.norm(plane[:3])
    return plane if viewpoint @ plane[:3] + plane[3] > 0 else -plane


def isolate_object(
    capture: Capture,
    sample_frames: int = 12,
    max_depth: float = 1.5,
    plane_threshold: float = 0.005,
    min_height: float = 0.008,
    cluster_eps: float = 0.012,
    merge_distance: float = 0.03,
    prompt: dict | None = None,
    X_WC: np.ndarray | None = None,
    use: np.ndarray | None = None,
) -> ObjectRegion:
    """Table plane and the object above it: the prompted cluster, or the largest near the orbit centre.

    Each sampled frame removes its own view of the table plane, so odometry drift between
    frames cannot blur the table into a slab that swallows the object's base. X_WC overrides the
    capture's camera poses (with refined or estimated ones); `use` (N,) bool limits the frames.
    """
    X_WC = capture.X_WC if X_WC is None else X_WC
    usable = np.arange(len(capture)) if use is None else np.nonzero(use)[0]
    picks = usable[np.unique(np.linspace(0, len(usable) - 1, sample_frames).round().astype(int))]
    all_points, above_points, above_colors = [], [], []
    for i in picks:
        points, colors = _frame_points(capture, int(i), X_WC[int(i)], max_depth)
        if len(points) < 500:
            continue
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        plane = plane_towards(cloud, plane_threshold, X_WC[int(i)][:3, 3])
        height = points @ plane[:3] + plane[3]
        above = (height > min_height) & (height < 0.6)
        all_points.append(points[::4])
        above_points.append(points[above])
        above_colors.append(colors[above])
    if not all_points:
        raise InputError(capture.root, "too few depth points to find the table and the object")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(all_points)))
    centre = orbit_centre(X_WC[usable])
    plane = plane_towards(cloud, plane_threshold * 2, X_WC[usable[0]][:3, 3])
    X_WTab = table_frame(plane, centre, X_WC[usable, :3, 3])
    candidates_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(above_points)))
    candidates_cloud.colors = o3d.utility.Vector3dVector(np.concatenate(above_colors) / 255.0)
    candidates_cloud = candidates_cloud.voxel_down_sample(0.003)
    candidates = transform_points(invert(X_WTab), np.asarray(candidates_cloud.points))
    colors = (np.asarray(candidates_cloud.colors) * 255).astype(np.uint8)
    near = np.linalg.norm(candidates[:, :2], axis=1) < 0.5
    candidates, colors = candidates[near], colors[near]
    if len(candidates) < 50:
        raise InputError(capture.root, "found no object above the table plane")
    sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(candidates))
    labels = np.asarray(sub.cluster_dbscan(cluster_eps, min_points=10))
    chosen = _choose_cluster(candidates, labels, capture, X_WC[0], X_WTab, prompt)
    member = _grow_cluster(candidates, labels, chosen, merge_distance)
    object_points = candidates[member]
    object_colors = colors[member]
    hull = cv2.convexHull(object_points[:, :2].astype(np.float32)).reshape(-1, 2).astype(np.float64)
    # Re-centre the table frame under the footprint.
    centre_xy = (object_points[:, :2].min(0) + object_points[:, :2].max(0)) / 2
    shift = make_pose(t=[*centre_xy, 0.0])
    return ObjectRegion(
        X_WTab @ shift,
        hull - centre_xy,
        float(object_points[:, 2].max()),
        object_points - [*centre_xy, 0.0],
        object_colors,
    )


def _grow_cluster(points: np.ndarray, labels: np.ndarray, chosen: int, merge_distance: float) -> np.ndarray:
    """The chosen cluster plus every cluster within merge_distance of it (a spout, leaves, a handle
    that the depth noise split off), grown until nothing more joins."""
    from scipy.spatial import cKDTree

    member = labels == chosen
    while True:
        tree = cKDTree(points[member])
        joined = {
            int(label)
            for label in np.unique(labels[~member])
            if label >= 0
            and np.isfinite(tree.query(points[labels == label], distance_upper_bound=merge_distance)[0]).any()
        }
        if not joined:
            return member
        member |= np.isin(labels, list(joined))


def _choose_cluster(
    points: np.ndarray,
    labels: np.ndarray,
    capture: Capture,
    X_WC0: np.ndarray,
    X_WTab: np.ndarray,
    prompt: dict | None,
) -> int:
    ids = [i for i in np.unique(labels) if i >= 0]
    if not ids:
        raise InputError(capture.root, "found no compact object above the table")
    if prompt:
        frame = capture.frame(0)
        uv, z = project(frame.K, transform_points(invert(X_WC0) @ X_WTab, points))
        if "box" in prompt:
            x0, y0, x1, y1 = scale_prompt(prompt["box"], capture)
            inside = (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0) & (uv[:, 1] <= y1) & (z > 0)
        else:
            u, v = scale_prompt(prompt["point"], capture)
            inside = (np.hypot(uv[:, 0] - u, uv[:, 1] - v) < 6) & (z > 0)
        votes = {i: int(np.sum(inside & (labels == i))) for i in ids}
        best = max(votes, key=votes.get)
        if votes[best] == 0:
            raise InputError(capture.root, "the prompt covers no object above the table in frame 0")
        return best
    scores = {}
    for i in ids:
        member = points[labels == i]
        distance = np.linalg.norm(np.median(member[:, :2], axis=0))
        scores[i] = len(member) / (1.0 + (distance / 0.05) ** 2)  # big and near the orbit centre
    return max(scores, key=scores.get)


def scale_prompt(values: list[float], capture: Capture) -> list[float]:
    """Prompts are in frame-0 RGB pixels; the capture is at its working resolution."""
    rgb_w = capture.meta["rgb_size"][0]
    s = capture.size[0] / rgb_w
    return [(v + 0.5) * s - 0.5 for v in values]


def footprint_raster(region: ObjectRegion, margin: float, cell: float = 0.001):
    """A lookup of the footprint grown by margin: (mask (H, W) bool, xy of cell (0, 0), cell size)."""
    low = region.footprint.min(0) - margin - cell
    high = region.footprint.max(0) + margin + cell
    w, h = np.ceil((high - low) / cell).astype(int) + 1
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round((region.footprint - low) / cell).astype(np.int32)], 1)
    grow = int(np.ceil(margin / cell))
    mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1)))
    return mask.astype(bool), low, cell


def region_mask(
    region: ObjectRegion,
    depth: np.ndarray,
    K: np.ndarray,
    X_WC: np.ndarray,
    margin: float = 0.01,
    min_height: float = 0.004,
    raster=None,
) -> np.ndarray:
    """Pixels whose depth point lies inside the object's prism (above the table, within the footprint)."""
    raster = raster or footprint_raster(region, margin)
    valid = depth > 0
    v, u = np.nonzero(valid)
    p_Tab = transform_points(invert(region.X_WTab) @ X_WC, backproject(K, depth, valid))
    inside = in_raster(p_Tab, raster) & (p_Tab[:, 2] > min_height) & (p_Tab[:, 2] < region.height + margin)
    mask = np.zeros(depth.shape, bool)
    mask[v[inside], u[inside]] = True
    return mask


def in_raster(p_Tab: np.ndarray, raster) -> np.ndarray:
    """Which table-frame points (N, 2+) fall on the raster's footprint."""
    grid, low, cell = raster
    ij = np.round((p_Tab[:, :2] - low) / cell).astype(int)
    within = (ij[:, 0] >= 0) & (ij[:, 0] < grid.shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < grid.shape[0])
    within[within] = grid[ij[within, 1], ij[within, 0]]
    return within
