"""Camera geometry of Semi-SMD: SE(3), axis-angle, back-projection, projection, inverse warping.

Conventions (docs/ARCHITECTURE.md)
----------------------------------
* ``T_a_b`` [..., 4, 4] maps homogeneous points in frame b to frame a (metres).
* Camera frame: OpenCV (x right, y down, z forward); depth = z in metres.
* **Pixel grid convention, stated once, here.** Pixel (u, v) has its centre at
  integer coordinates (u = column 0..W-1, v = row 0..H-1), and ``K`` maps camera
  points to these coordinates.  ``grid_sample`` is always called with
  ``align_corners=True`` on coordinates normalised by :func:`normalize_pixels`,
  ``x_norm = 2 u / (W - 1) - 1``, ``y_norm = 2 v / (H - 1) - 1``, so that -1 and
  +1 are the centres of the first and last pixel.  Every other module goes
  through :func:`pixel_grid`, :func:`normalize_pixels` and :func:`inverse_warp`
  instead of repeating it.

All sizes come from the input tensors; nothing is fixed at construction, so any
batch size and resolution work.  Geometry is computed in float32 (or float64 if
given) with autocast disabled: bf16 pixel coordinates are off by pixels at 800 px.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "skew",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "pose_vec_to_mat",
    "invert_se3",
    "compose_se3",
    "transform_points",
    "camera_motion_from_ego",
    "odometry_motion",
    "ego_motion_from_camera",
    "pixel_grid",
    "normalize_pixels",
    "backproject",
    "project",
    "inverse_warp",
]

# Below this rotation angle (radians) the Rodrigues coefficients switch to their
# Taylor series: sin(t)/t and (1-cos t)/t^2 lose all precision near 0 and their
# gradients are NaN at exactly 0, where a freshly initialised pose net lives.
_SMALL_ANGLE = 1e-3


def _geometry_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """float64 if any input is float64, else float32 (never half/bf16)."""
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix: ``skew(v) @ w == cross(v, w)``.  v [..., 3] -> [..., 3, 3]."""
    if v.shape[-1] != 3:
        raise ValueError(f"skew: expected [..., 3], got {tuple(v.shape)}")
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotation vector aa [..., 3] (axis * angle, radians) -> R [..., 3, 3].

    ``R = I + a K + b K^2`` with ``K = skew(aa)``, ``a = sin t / t``,
    ``b = (1 - cos t) / t^2``, ``t = |aa|``; Taylor series below 1e-3 rad so the
    value and the gradient are exact and finite at aa = 0.
    """
    if aa.shape[-1] != 3:
        raise ValueError(f"axis_angle_to_matrix: expected [..., 3], got {tuple(aa.shape)}")
    theta2 = (aa * aa).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    small = theta2 < _SMALL_ANGLE**2
    # Safe value where small, so the unused branch of torch.where has finite gradients.
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta_safe = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, torch.sin(theta_safe) / theta_safe)
    b = torch.where(small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0,
                    (1.0 - torch.cos(theta_safe)) / theta2_safe)
    K = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def _matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """R [..., 3, 3] -> unit quaternion (w, x, y, z) [..., 4] with w >= 0.

    Shepperd's method: of the four algebraically equal formulas, take the one whose
    pivot (4w^2, 4x^2, 4y^2 or 4z^2) is largest, which is well conditioned everywhere,
    including rotations by pi.
    """
    m = R
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z
    pivots = torch.stack([
        1.0 + m00 + m11 + m22,
        1.0 + m00 - m11 - m22,
        1.0 - m00 + m11 - m22,
        1.0 - m00 - m11 + m22,
    ], dim=-1)
    # Each row: the quaternion scaled by 4*q_i (unnormalised), for pivot i.
    cand = torch.stack([
        torch.stack([pivots[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, pivots[..., 1], m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, pivots[..., 2], m21 + m12], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, pivots[..., 3]], dim=-1),
    ], dim=-2)  # [..., 4, 4]
    best = pivots.argmax(dim=-1)  # [...]
    q = torch.gather(cand, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix R [..., 3, 3] -> rotation vector [..., 3] (axis * angle, angle in [0, pi]).

    Via the quaternion: ``angle = 2 atan2(|v|, w)``, ``aa = v * angle / |v|``
    (series ``2 / w`` for tiny |v|).  At exactly pi the sign of the axis is arbitrary.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_axis_angle: expected [..., 3, 3], got {tuple(R.shape)}")
    q = _matrix_to_quaternion(R)
    w, v = q[..., :1], q[..., 1:]
    vn = v.norm(dim=-1, keepdim=True)
    small = vn < 1e-6
    vn_safe = torch.where(small, torch.ones_like(vn), vn)
    scale = torch.where(small, 2.0 / w.clamp_min(1e-12) - (2.0 / 3.0) * vn * vn,
                        2.0 * torch.atan2(vn_safe, w) / vn_safe)
    return v * scale


def pose_vec_to_mat(axisangle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(axis-angle [..., 3] radians, translation [..., 3] metres) -> T [..., 4, 4].

    ``T = [[R(axisangle), translation], [0, 0, 0, 1]]``: a point p maps to
    ``R p + translation`` (rotate first, then translate).  Same dtype as the inputs.
    """
    if axisangle.shape != translation.shape or axisangle.shape[-1] != 3:
        raise ValueError(f"pose_vec_to_mat: axisangle {tuple(axisangle.shape)} and translation "
                         f"{tuple(translation.shape)} must both be [..., 3]")
    R = axis_angle_to_matrix(axisangle)
    top = torch.cat([R, translation[..., :, None].to(R.dtype)], dim=-1)  # [..., 3, 4]
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def _check_se3(T: torch.Tensor, name: str) -> None:
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected [..., 4, 4], got {tuple(T.shape)}")


def invert_se3(T: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of a rigid transform T [..., 4, 4]: ``[R^T, -R^T t]``."""
    _check_se3(T, "invert_se3")
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    return torch.cat([top, T[..., 3:, :]], dim=-2)


def compose_se3(T_a_b: torch.Tensor, T_b_c: torch.Tensor) -> torch.Tensor:
    """T_a_c = T_a_b @ T_b_c (both [..., 4, 4], broadcast)."""
    _check_se3(T_a_b, "compose_se3 T_a_b")
    _check_se3(T_b_c, "compose_se3 T_b_c")
    return T_a_b @ T_b_c


def transform_points(T_a_b: torch.Tensor, points_b: torch.Tensor) -> torch.Tensor:
    """Points in frame b [B, 3, M] -> points in frame a [B, 3, M], with T_a_b [B, 4, 4]."""
    _check_se3(T_a_b, "transform_points")
    if points_b.shape[-2] != 3:
        raise ValueError(f"transform_points: points must be [B, 3, M], got {tuple(points_b.shape)}")
    return T_a_b[..., :3, :3] @ points_b + T_a_b[..., :3, 3:]


def odometry_motion(T_world_ego: torch.Tensor) -> torch.Tensor:
    """The ego motion a frame pair's odometry records: T_world_ego [B,2,4,4] (target frame 0, source
    frame 1) -> T_src_tgt [B,4,4] float64 = inv(T_world_ego[:,1]) @ T_world_ego[:,0] (target ego ->
    source ego).  In float64: a world pose's translation can be kilometres."""
    if T_world_ego.dim() != 4 or tuple(T_world_ego.shape[1:]) != (2, 4, 4):
        raise ValueError(f"odometry_motion: T_world_ego must be [B,2,4,4], got {tuple(T_world_ego.shape)}")
    T = T_world_ego.double()
    return torch.linalg.inv(T[:, 1]) @ T[:, 0]


def camera_motion_from_ego(T_src_tgt: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """Per-camera motion from the ego motion (paper: ``P_n = E_n^-1 P E_n``).

    T_src_tgt [B, 4, 4] (target ego -> source ego), E [B, N, 4, 4] (T_ego_cam)
    -> T_srccam_tgtcam [B, N, 4, 4] (target camera -> source camera).
    """
    _check_se3(T_src_tgt, "camera_motion_from_ego T_src_tgt")
    _check_se3(E, "camera_motion_from_ego E")
    return invert_se3(E) @ T_src_tgt[:, None] @ E


def ego_motion_from_camera(axisangle_cam: torch.Tensor, translation_cam: torch.Tensor,
                           E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse of :func:`camera_motion_from_ego`, per camera, as vectors.

    axisangle_cam, translation_cam [B, N, 3]: camera n's motion T_srccam_tgtcam (radians,
    metres, in camera n's frame); E [B, N, 4, 4] = T_ego_cam.  Returns (axisangle [B, N, 3],
    translation [B, N, 3]) of the ego motion each camera implies, ``E_n · T_n · E_n^-1``:
    ``w = R_E w_n`` (a rotation vector turns with the frame) and
    ``t = R_E t_n + (I - R) p_E`` with R = R(w) and p_E the camera's position in the ego frame.
    """
    if axisangle_cam.shape != translation_cam.shape or axisangle_cam.shape[-1] != 3:
        raise ValueError(f"ego_motion_from_camera: axisangle {tuple(axisangle_cam.shape)} and translation "
                         f"{tuple(translation_cam.shape)} must both be [B, N, 3]")
    _check_se3(E, "ego_motion_from_camera E")
    R_E = E[..., :3, :3].to(axisangle_cam.dtype)
    p_E = E[..., :3, 3].to(axisangle_cam.dtype)
    w = (R_E @ axisangle_cam[..., None])[..., 0]
    R = axis_angle_to_matrix(w)
    t = (R_E @ translation_cam[..., None])[..., 0] + p_E - (R @ p_E[..., None])[..., 0]
    return w, t


def pixel_grid(H: int, W: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres [3, H*W]: rows (u, v, 1), u = column, v = row, row-major.

    Built from the requested size on every call (cheap), so any resolution works.
    """
    v, u = torch.meshgrid(torch.arange(H, device=device, dtype=dtype),
                          torch.arange(W, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(H * W, device=device, dtype=dtype)], 0)


def normalize_pixels(pix: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Pixel coords (u, v) [..., 2] -> grid_sample coords in [-1, 1] for align_corners=True.

    ``x = 2 u / (W - 1) - 1``, ``y = 2 v / (H - 1) - 1``: -1/+1 = first/last pixel centre.
    """
    if H < 2 or W < 2:
        raise ValueError(f"normalize_pixels: image must be at least 2x2, got {H}x{W}")
    scale = pix.new_tensor([2.0 / (W - 1), 2.0 / (H - 1)])
    return pix * scale - 1.0


def _check_K(K: torch.Tensor, B: int, name: str) -> None:
    if K.shape != (B, 3, 3):
        raise ValueError(f"{name}: expected [B={B}, 3, 3], got {tuple(K.shape)}")


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Depth [B, 1, H, W] metres, intrinsics K [B, 3, 3] -> camera points [B, 3, H*W] metres.

    ``X = depth(u, v) * K^-1 (u, v, 1)^T`` for every pixel centre, row-major
    (reshape to [B, 3, H, W] if needed).  Computed in float32 (float64 if given).
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"backproject: depth must be [B, 1, H, W], got {tuple(depth.shape)}")
    B, _, H, W = depth.shape
    _check_K(K, B, "backproject K")
    dt = _geometry_dtype(depth, K)
    K_inv = torch.linalg.inv(K.to(dt))
    rays = K_inv @ pixel_grid(H, W, depth.device, dt)  # [B, 3, H*W]
    return rays * depth.to(dt).reshape(B, 1, H * W)


def project(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor | None = None,
            eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Project points [B, 3, M] (frame b) through T [B, 4, 4] (T_cam_b, optional) and K [B, 3, 3].

    Returns ``(pix [B, M, 2] (u, v) pixel coords, z [B, M] metres)``: z is the depth in the
    camera; points with ``z <= eps`` are behind the camera and their pix is meaningless
    (the division uses ``max(z, eps)``); callers mask them with ``z > eps``.
    """
    if points.dim() != 3 or points.shape[1] != 3:
        raise ValueError(f"project: points must be [B, 3, M], got {tuple(points.shape)}")
    B = points.shape[0]
    _check_K(K, B, "project K")
    dt = _geometry_dtype(points, K, *(() if T is None else (T,)))
    cam = points.to(dt)
    if T is not None:
        if T.shape != (B, 4, 4):
            raise ValueError(f"project T: expected [B={B}, 4, 4], got {tuple(T.shape)}")
        cam = transform_points(T.to(dt), cam)
    p = K.to(dt) @ cam  # [B, 3, M]
    z = p[:, 2]
    pix = p[:, :2] / z.clamp_min(eps)[:, None]
    return pix.transpose(1, 2), cam[:, 2]


def inverse_warp(src_image: torch.Tensor, tgt_depth: torch.Tensor, K_tgt: torch.Tensor,
                 K_src: torch.Tensor, T_src_tgt: torch.Tensor,
                 eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample the source image at the target pixels' reprojections (bilinear).

    Args:
        src_image: [B, C, Hs, Ws] source image (or feature map).
        tgt_depth: [B, 1, H, W] target depth, metres.
        K_tgt: [B, 3, 3] target intrinsics at (H, W).
        K_src: [B, 3, 3] source intrinsics at (Hs, Ws).
        T_src_tgt: [B, 4, 4] target camera -> source camera.
    Returns:
        warped [B, C, H, W] float32: the source as seen from the target view.
        valid [B, 1, H, W] float32 in {0, 1}: 1 where the reprojected point is in front
        of the source camera (z > eps metres) and inside the source image (between the
        first and last pixel centres).
    Gradients flow into src_image, tgt_depth, and T_src_tgt.  Autocast is disabled
    inside: the geometry and the sampling run in float32 (float64 if given).
    """
    if src_image.dim() != 4:
        raise ValueError(f"inverse_warp: src_image must be [B, C, H, W], got {tuple(src_image.shape)}")
    B = src_image.shape[0]
    if tgt_depth.dim() != 4 or tgt_depth.shape[:2] != (B, 1):
        raise ValueError(f"inverse_warp: tgt_depth must be [B={B}, 1, H, W], got {tuple(tgt_depth.shape)}")
    _check_K(K_tgt, B, "inverse_warp K_tgt")
    _check_K(K_src, B, "inverse_warp K_src")
    if T_src_tgt.shape != (B, 4, 4):
        raise ValueError(f"inverse_warp T_src_tgt: expected [B={B}, 4, 4], got {tuple(T_src_tgt.shape)}")
    H, W = tgt_depth.shape[-2:]
    Hs, Ws = src_image.shape[-2:]
    dt = _geometry_dtype(src_image, tgt_depth, K_tgt, K_src, T_src_tgt)
    with torch.autocast(device_type=src_image.device.type, enabled=False):
        pts = backproject(tgt_depth.to(dt), K_tgt.to(dt))          # [B, 3, H*W] target camera
        pix, z = project(pts, K_src.to(dt), T_src_tgt.to(dt))      # [B, H*W, 2], [B, H*W]
        grid = normalize_pixels(pix, Hs, Ws)
        inside = (grid.abs() <= 1.0).all(dim=-1) & (z > eps)
        # torch's CPU grid_sample backward crashes the process (a segfault, measured with torch 2.13) on a
        # NaN coordinate, e.g. from an infinite depth (sky stored as inf): such pixels are not ``inside``
        # (NaN compares False) and sample the border instead, with no gradient.  Huge finite coordinates
        # (points behind the source camera) are fine and left as they are.
        grid = torch.nan_to_num(grid, nan=2.0)
        warped = F.grid_sample(src_image.to(dt), grid.reshape(B, H, W, 2), mode="bilinear",
                               padding_mode="border", align_corners=True)
    return warped, inside.reshape(B, 1, H, W).to(dt)
