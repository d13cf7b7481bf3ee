"""Camera pose refinement against the fused model (frame-to-model point-to-plane ICP)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from spot_pipeline.geometry import invert, rotation_distance


def refine_poses(
    model_W: trimesh.Trimesh,
    frame_points_W: list[tuple[np.ndarray, np.ndarray]],
    X_WC: np.ndarray,
    max_distance: float,
    anchor: int = 0,
) -> tuple[np.ndarray, dict]:
    """Corrected camera poses (N, 4, 4) and a report of how far they moved.

    Each frame's points (already in the world by its reported pose) are aligned to the model;
    the correction of frame `anchor` is then removed from all, so the world stays where that
    frame put it (ARKit's world is defined by the start of the capture).
    """
    samples, face = trimesh.sample.sample_surface_even(model_W, 40000, seed=0)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(samples))
    target.normals = o3d.utility.Vector3dVector(model_W.face_normals[face])
    face_colors = np.asarray(model_W.visual.vertex_colors)[:, :3][model_W.faces[face]].mean(axis=1)
    target.colors = o3d.utility.Vector3dVector(face_colors / 255.0)
    # Colour keeps the frames from sliding along flat or symmetric surfaces (the table, a disc).
    estimation = o3d.pipelines.registration.TransformationEstimationForColoredICP(
        lambda_geometric=0.9, kernel=o3d.pipelines.registration.TukeyLoss(k=max_distance / 2)
    )
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)
    corrections = np.tile(np.eye(4), (len(X_WC), 1, 1))
    fitness = np.zeros(len(X_WC))
    for i, (points, colors) in enumerate(frame_points_W):
        if len(points) < 100:
            continue
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        source.colors = o3d.utility.Vector3dVector(colors / 255.0)
        source.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.01, max_nn=20))
        result = o3d.pipelines.registration.registration_colored_icp(
            source, target, max_distance, np.eye(4), estimation, criteria
        )
        corrections[i] = result.transformation
        fitness[i] = result.fitness
    corrections = invert(corrections[anchor]) @ corrections
    refined = corrections @ X_WC
    moved = np.linalg.norm(refined[:, :3, 3] - X_WC[:, :3, 3], axis=1)
    turned = np.degrees(rotation_distance(refined[:, :3, :3], X_WC[:, :3, :3]))
    report = {
        "mean_mm": round(float(moved.mean() * 1000), 2),
        "max_mm": round(float(moved.max() * 1000), 2),
        "mean_deg": round(float(turned.mean()), 3),
        "max_deg": round(float(turned.max()), 3),
        "mean_fitness": round(float(fitness.mean()), 3),
    }
    return refined, report
