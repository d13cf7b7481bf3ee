"""Camera pose refinement: a pose graph over keyframes, then frame-to-model alignment.

Odometry drifts by millimetres and fractions of a degree, slowly, and the drift is locally
consistent: frames close in time agree with each other, so aligning each frame to a model fused
from all of them barely moves it. Only where the scan comes back to what it saw before (the
loop closing, the top seen from every side) does the drift show. The pose graph measures those
overlaps between keyframes and spreads the error over the scan; frame-to-model alignment to the
model fused with the graph's poses then polishes each frame.

Both use one regularised point-to-plane Gauss–Newton fit: a rotationally symmetric object on a
plane (a vase, a coaster) leaves some motions unconstrained, so the fit is a MAP estimate with a
robust (Huber) data term and a Gaussian prior of the drift's size, which holds the unconstrained
directions at zero instead of letting noise walk them.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import interpolate_trajectory, invert, make_pose


def _solve_correction(
    points: np.ndarray,
    tree: cKDTree,
    model_points: np.ndarray,
    normals: np.ndarray,
    centre: np.ndarray,
    max_distance: float,
    noise: float,
    prior_rad: float,
    prior_m: float,
    iterations: int = 10,
    point_normals: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Twist (ω, v) (6,) about `centre` that best moves the points onto the model surface, and the
    information (6, 6) the matches hold on a twist about the origin, in open3d's convention (summed
    over the matches, the noise left out): none along a motion that slides the surface along itself."""
    twist = np.zeros(6)
    matches = None  # the last iteration's (points, normals, weights)
    prior = np.diag([1 / prior_rad**2] * 3 + [1 / prior_m**2] * 3)
    for _ in range(iterations):
        R = Rotation.from_rotvec(twist[:3]).as_matrix()
        moved = (points - centre) @ R.T + centre + twist[3:]
        distance, index = tree.query(moved, distance_upper_bound=max_distance)
        ok = np.isfinite(distance)
        if point_normals is not None:  # a point on a side the other view did not see finds a wrong match
            ok[ok] &= np.einsum("ij,ij->i", point_normals[ok] @ R.T, normals[index[ok]]) > 0.8
        if ok.sum() < 50:
            break
        p, q, n = moved[ok], model_points[index[ok]], normals[index[ok]]
        residual = np.einsum("ij,ij->i", n, p - q)
        weight = np.minimum(1.0, 1.5 * noise / np.maximum(np.abs(residual), 1e-12))  # Huber
        matches = (p, n, weight)
        J = np.c_[np.cross(p - centre, n), n]  # (M, 6)
        H = (J * weight[:, None]).T @ J / noise**2 + prior
        g = (J * weight[:, None]).T @ residual / noise**2 + prior @ twist
        step = -np.linalg.solve(H, g)
        twist += step
        if np.linalg.norm(step[:3]) < 1e-6 and np.linalg.norm(step[3:]) < 1e-6:
            break
    information = np.zeros((6, 6))
    if matches is not None:
        p, n, weight = matches
        J_origin = np.c_[np.cross(p, n), n]
        information = (J_origin * weight[:, None]).T @ J_origin
    return twist, information


def _twist_pose(twist: np.ndarray) -> np.ndarray:
    return make_pose(Rotation.from_rotvec(twist[:3]).as_matrix(), twist[3:])


def refine_poses(
    model: trimesh.Trimesh,
    frame_points: list[np.ndarray],
    X_FC: np.ndarray,
    max_distance: float = 0.01,
    noise: float = 0.002,
    prior_deg: float = 1.0,
    prior_m: float = 0.005,
    smooth_frames: float = 3.0,
    max_points: int = 3000,
    anchor: int = 0,
) -> np.ndarray:
    """Corrected camera poses (N, 4, 4); model surface, frame points (M_i, 3) and poses in one frame F."""
    samples, face = trimesh.sample.sample_surface_even(model, 40000, seed=0)
    normals = model.face_normals[face]
    tree = cKDTree(samples)
    centre = model.bounds.mean(axis=0)
    rng = np.random.default_rng(0)
    twists = np.zeros((len(X_FC), 6))
    for i, points in enumerate(frame_points):
        if len(points) < 100:
            continue
        if len(points) > max_points:  # neighbouring depth pixels are not independent measurements
            points = points[rng.choice(len(points), max_points, replace=False)]
        twists[i], _ = _solve_correction(
            points, tree, samples, normals, centre, max_distance, noise, np.radians(prior_deg), prior_m
        )
    if smooth_frames > 0:
        twists = gaussian_filter1d(twists, smooth_frames, axis=0, mode="nearest")
    about_centre = make_pose(t=centre)
    corrections = np.stack([about_centre @ _twist_pose(t) @ invert(about_centre) for t in twists])
    corrections = invert(corrections[anchor]) @ corrections
    return corrections @ X_FC


def refine_poses_graph(
    frame_points: dict[int, np.ndarray],
    X_FC: np.ndarray,
    voxel: float = 0.003,
    max_distance: float = 0.006,
    max_view_angle_deg: float = 45.0,
    prior_deg: float = 1.0,
    prior_m: float = 0.005,
) -> np.ndarray:
    """Corrected camera poses (N, 4, 4) from a pose graph over keyframes (frame index → points in F).

    Edges join every pair of keyframes whose views overlap, each measured by the regularised
    point-to-plane fit between their masked points (matches only between surfaces both views saw,
    by their normals), with the information its matches hold; a prior of the drift's size ties
    every keyframe to the first; open3d's global optimisation (with line-process pruning of the
    bad loop edges) spreads the loop-closure error over the scan, the first keyframe held fixed,
    and the frames in between are interpolated (drift is slow).
    """
    reg = o3d.pipelines.registration
    keys = sorted(k for k, p in frame_points.items() if len(p) >= 200)
    clouds = {}
    for k in keys:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(frame_points[k])).voxel_down_sample(voxel)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=30))
        cloud.orient_normals_towards_camera_location(X_FC[k][:3, 3])
        clouds[k] = cloud
    graph = reg.PoseGraph()
    for _ in keys:
        graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
    trees = {k: cKDTree(np.asarray(c.points)) for k, c in clouds.items()}
    centre = np.median(np.concatenate([np.asarray(c.points) for c in clouds.values()]), axis=0)
    about_centre = make_pose(t=centre)
    for a, i in enumerate(keys):
        for b in range(a + 1, len(keys)):
            j = keys[b]
            cos = X_FC[i][:3, 2] @ X_FC[j][:3, 2]
            if b > a + 1 and cos < np.cos(np.radians(max_view_angle_deg)):
                continue
            source = np.asarray(clouds[i].points)
            twist, information = _solve_correction(
                source,
                trees[j],
                np.asarray(clouds[j].points),
                np.asarray(clouds[j].normals),
                centre,
                max_distance,
                0.002,
                np.radians(prior_deg),
                prior_m,
                iterations=15,
                point_normals=np.asarray(clouds[i].normals),
            )
            T = about_centre @ _twist_pose(twist) @ invert(about_centre)
            moved = source @ T[:3, :3].T + T[:3, 3]
            fitness = np.mean(trees[j].query(moved, distance_upper_bound=max_distance / 3)[0] < np.inf)
            if fitness < 0.3:
                if b == a + 1:  # keep the chain whole: trust the odometry between neighbours
                    graph.edges.append(reg.PoseGraphEdge(a, b, np.eye(4), 1e3 * np.eye(6), uncertain=False))
                continue
            graph.edges.append(reg.PoseGraphEdge(a, b, T, information, uncertain=b > a + 1))
    # The drift's prior on every keyframe, as an edge to the first: where no overlap constrains a
    # motion (a vase turned about its axis slides along itself), the chain of edges would otherwise
    # let it walk, a few tenths of a degree per edge, ten degrees round the scan.
    noise = 0.002
    drift = noise**2 * np.diag([1 / np.radians(prior_deg) ** 2] * 3 + [1 / prior_m**2] * 3)
    for a in range(1, len(keys)):
        graph.edges.append(reg.PoseGraphEdge(0, a, np.eye(4), drift, uncertain=False))
    reg.global_optimization(
        graph,
        reg.GlobalOptimizationLevenbergMarquardt(),
        reg.GlobalOptimizationConvergenceCriteria(),
        reg.GlobalOptimizationOption(
            max_correspondence_distance=max_distance / 3, edge_prune_threshold=0.25, reference_node=0
        ),
    )
    # A node's pose maps its points into the corrected frame: the correction of that camera.
    corrections = np.stack([np.asarray(node.pose) for node in graph.nodes])
    corrections = invert(corrections[0]) @ corrections
    every = interpolate_trajectory(np.array(keys, float), corrections, np.arange(len(X_FC), dtype=float))
    return every @ X_FC
