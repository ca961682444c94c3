"""LiDAR point cloud -> one sparse depth image per camera, shared by every source.

The chain is motion-compensated: a LiDAR sweep and the camera exposures happen
at different times while the ego vehicle moves, so a point goes

    LiDAR -> ego (at LiDAR time) -> world -> ego (at camera time) -> camera

    T_cam_lidar[n] = inv(E[n]) @ inv(T_world_egocam[n]) @ T_world_egolidar @ T_ego_lidar

Pixel convention (docs/ARCHITECTURE.md): pixel (u, v) has its centre at
integer coordinates, ``K`` maps camera points to those coordinates, and a point
lands in the pixel whose centre is nearest (``floor(u + 0.5)``).  When several
points land on one pixel the nearest one (smallest z) is kept.
"""
from __future__ import annotations

import numpy as np


def _check(name: str, arr, shape: tuple) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
        want = "[" + ",".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"project_lidar_to_cameras: {name} must have shape {want}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"project_lidar_to_cameras: {name} contains non-finite values")
    return a


def project_lidar_to_cameras(
    points_lidar: np.ndarray,
    T_ego_lidar: np.ndarray,
    T_world_egolidar: np.ndarray,
    T_world_egocam: np.ndarray,
    E: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    min_depth: float = 0.1,
) -> np.ndarray:
    """Project a LiDAR sweep into N cameras.

    points_lidar      [P,3]   metres, LiDAR frame
    T_ego_lidar       [4,4]   LiDAR -> ego
    T_world_egolidar  [4,4]   ego pose at the LiDAR sweep time (ego -> world)
    T_world_egocam    [N,4,4] ego pose at each camera's capture time
    E                 [N,4,4] T_ego_cam (camera -> ego)
    K                 [N,3,3] intrinsics at ``image_size``
    image_size        (H, W)  pixels
    min_depth         points with camera z below this (metres) are dropped

    Returns depth float32 [N,H,W], metres along each camera's z axis, 0 = no point.
    """
    P = _check("points_lidar", points_lidar, (None, 3))
    T_ego_lidar = _check("T_ego_lidar", T_ego_lidar, (4, 4))
    T_world_egolidar = _check("T_world_egolidar", T_world_egolidar, (4, 4))
    T_world_egocam = _check("T_world_egocam", T_world_egocam, (None, 4, 4))
    n_cam = T_world_egocam.shape[0]
    E = _check("E", E, (n_cam, 4, 4))
    K = _check("K", K, (n_cam, 3, 3))
    if len(image_size) != 2 or int(image_size[0]) <= 0 or int(image_size[1]) <= 0:
        raise ValueError(f"project_lidar_to_cameras: image_size must be (H, W) > 0, got {image_size!r}")
    h, w = int(image_size[0]), int(image_size[1])

    T_world_lidar = T_world_egolidar @ T_ego_lidar
    T_cam_lidar = np.linalg.inv(E) @ np.linalg.inv(T_world_egocam) @ T_world_lidar  # [N,4,4]
    out = np.zeros((n_cam, h, w), dtype=np.float32)
    for n in range(n_cam):
        pc = P @ T_cam_lidar[n, :3, :3].T + T_cam_lidar[n, :3, 3]
        z = pc[:, 2]
        front = z >= min_depth
        pc, z = pc[front], z[front]
        uvw = pc @ K[n].T
        u = np.floor(uvw[:, 0] / z + 0.5)
        v = np.floor(uvw[:, 1] / z + 0.5)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        pix = v[inside].astype(np.int64) * w + u[inside].astype(np.int64)
        z = z[inside]
        if pix.size == 0:
            continue
        # Nearest wins: sort by pixel, then by depth; keep the first of each pixel run.
        order = np.lexsort((z, pix))
        pix, z = pix[order], z[order]
        first = np.ones(pix.size, dtype=bool)
        first[1:] = pix[1:] != pix[:-1]
        out[n].reshape(-1)[pix[first]] = z[first]
    return out
