"""Inference: metric depth per camera and one fused point cloud per frame (``jobs/infer.py``).

* ``predict_depth``: the network's forward without its pose head (``with_pose=False``), under
  ``torch.inference_mode``; no losses.  Depth does not depend on the pose head (tested), so this
  is exactly the depth a full forward gives.
* ``fuse_cloud``: back-projects every ``stride``-th pixel of each camera with its depth
  (``X_cam = d · K⁻¹ [u, v, 1]``), maps it to the ego frame with ``T_ego_cam`` and keeps its
  colour and camera index: one cloud in the ego frame (x forward, y left, z up) from all six
  cameras.  Pixels on the ego vehicle (self-occlusion mask), sky (sky mask) or at the depth
  limit (``max_depth``: the network saturates there, typically in the sky) are left out.
* ``write_ply``: binary little-endian PLY (x, y, z float32 metres; red, green, blue uchar;
  camera uchar = index in the ring) through ``plyfile``, atomically.
* ``read_image_folder``: the ``--images DIR`` input (six camera images plus ``calibration.json``,
  format in docs/evaluation.md, "Looking at predictions", and ``CALIBRATION_FORMAT``).
"""
from __future__ import annotations

import contextlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from pipeline.fileio import write_atomic

CALIBRATION_FILE = "calibration.json"
CALIBRATION_FORMAT = """calibration.json in the --images folder:
{
  "dataset": "ddad",                       (optional: checked against the model's)
  "cameras": [                             (one entry per camera of the model's ring, any order)
    {"name": "CAMERA_01",                  (a camera name of the ring)
     "image": "CAMERA_01.jpg",             (path relative to the folder; any size, RGB)
     "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],   (pixels, at that image's size)
     "T_ego_cam": [[...4 rows of 4...]],   (camera -> ego, metres; ego x forward, y left, z up;
                                            camera OpenCV: x right, y down, z forward)
     "prev_image": "prev/CAMERA_01.jpg",   (optional: the previous frame, for the temporal pair)
     "mask": "CAMERA_01_mask.png"}         (optional: self-occlusion, nonzero = vehicle body)
  ]
}"""


class InferInputError(ValueError):
    """A bad --images folder or calibration; the message names the file and field."""


def predict_depth(model: torch.nn.Module, images: torch.Tensor, K: torch.Tensor, E: torch.Tensor,
                  autocast=contextlib.nullcontext) -> torch.Tensor:
    """images [B,2,N,3,H,W] in [0,1], K [B,2,N,3,3], E [B,N,4,4] -> depth [B,N,H,W] metres of frame 0 (fp32)."""
    with torch.inference_mode(), autocast():
        out = model(images, K, E, with_pose=False)
    return out["depth"][0][:, 0, :, 0].float()


# ----------------------------------------------------------------------------- point clouds


@dataclass
class Cloud:
    """points [P,3] float32 metres (ego frame); colors [P,3] uint8 RGB; camera [P] uint8 (ring index);
    pixel [P,2] int32 (u, v) in its camera's image."""

    points: np.ndarray
    colors: np.ndarray
    camera: np.ndarray
    pixel: np.ndarray


def fuse_cloud(images: np.ndarray, depth: np.ndarray, K: np.ndarray, E: np.ndarray,
               exclude: np.ndarray | None = None, max_depth: float = np.inf, stride: int = 1) -> Cloud:
    """One point cloud in the ego frame from all cameras of one frame.

    images [N,H,W,3] uint8 RGB; depth [N,H,W] metres (z along the optical axis); K [N,3,3];
    E [N,4,4] T_ego_cam; exclude [N,H,W] bool (True = leave out: ego body, sky); points with
    depth >= ``max_depth`` or not finite/positive are left out; every ``stride``-th pixel in u and v.
    """
    n, h, w = depth.shape
    vs, us = np.mgrid[0:h:stride, 0:w:stride]
    pix = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)], 0).astype(np.float64)  # [3,M]
    pts, cols, cams, pxs = [], [], [], []
    for c in range(n):
        d = depth[c][vs, us].ravel().astype(np.float64)
        keep = np.isfinite(d) & (d > 0) & (d < max_depth)
        if exclude is not None:
            keep &= ~exclude[c][vs, us].ravel()
        rays = np.linalg.solve(K[c].astype(np.float64), pix[:, keep])  # K^-1 [u,v,1]
        X_cam = rays * d[keep]
        X_ego = E[c][:3, :3] @ X_cam + E[c][:3, 3:4]
        pts.append(X_ego.T.astype(np.float32))
        cols.append(images[c][vs, us].reshape(-1, 3)[keep])
        cams.append(np.full(int(keep.sum()), c, np.uint8))
        pxs.append(np.stack([us.ravel()[keep], vs.ravel()[keep]], 1).astype(np.int32))
    return Cloud(np.concatenate(pts), np.concatenate(cols).astype(np.uint8), np.concatenate(cams),
                 np.concatenate(pxs))


def write_ply(path: str | os.PathLike, cloud: Cloud, comments: list[str] | None = None) -> None:
    """Binary little-endian PLY with vertex x, y, z (float32), red, green, blue, camera (uchar), atomically."""
    from plyfile import PlyData, PlyElement

    v = np.empty(len(cloud.points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                                          ("green", "u1"), ("blue", "u1"), ("camera", "u1")])
    v["x"], v["y"], v["z"] = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    v["red"], v["green"], v["blue"] = cloud.colors[:, 0], cloud.colors[:, 1], cloud.colors[:, 2]
    v["camera"] = cloud.camera
    buf = io.BytesIO()
    PlyData([PlyElement.describe(v, "vertex")], text=False, byte_order="<", comments=comments or []).write(buf)
    write_atomic(path, buf.getvalue())


# ----------------------------------------------------------------------------- --images DIR


@dataclass
class ImageFrame:
    """One frame read from an --images folder, at the network's size (H, W).

    images uint8 [2,N,H,W,3] (frame 0, and the previous frame or frame 0 again); K [2,N,3,3] at (H, W);
    E [N,4,4]; occ bool [N,H,W] or None; input_size (h, w) of the given images; paired: whether
    previous-frame images were given."""

    key: str
    images: np.ndarray
    K: np.ndarray
    E: np.ndarray
    occ: np.ndarray | None
    input_size: tuple[int, int]
    paired: bool


def _matrix(v, shape, where: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InferInputError(f"{where}: not a numeric matrix") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise InferInputError(f"{where}: must be a finite {shape[0]}x{shape[1]} matrix, got shape {a.shape}")
    return a


def _read_rgb(path: Path, where: str) -> np.ndarray:
    if not path.is_file():
        raise InferInputError(f"{where}: file {str(path)!r} does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InferInputError(f"{where}: {str(path)!r} is not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image_folder(folder: str | os.PathLike, cameras: list[str], dataset: str,
                      size: tuple[int, int] | None) -> ImageFrame:
    """Read ``folder``/calibration.json and its images for the ring ``cameras``; resize to ``size``
    (H, W; default: the images' own size, which must then be multiples of 32), K scaled to match."""
    from pipeline.imageops import crop_resize_K

    folder = Path(folder)
    cal_path = folder / CALIBRATION_FILE
    if not cal_path.is_file():
        raise InferInputError(f"--images {str(folder)!r}: no {CALIBRATION_FILE} (format: docs/evaluation.md, "
                              f"\"Looking at predictions\")")
    try:
        cal = json.loads(cal_path.read_text())
    except ValueError as e:
        raise InferInputError(f"{str(cal_path)!r}: not valid JSON ({e})") from None
    if not isinstance(cal, dict) or not isinstance(cal.get("cameras"), list):
        raise InferInputError(f"{str(cal_path)!r}: field 'cameras' (a list) missing")
    if cal.get("dataset") not in (None, dataset):
        raise InferInputError(f"{str(cal_path)!r}: dataset {cal['dataset']!r}, but the model was trained on {dataset!r}")
    entries = {}
    for i, c in enumerate(cal["cameras"]):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str):
            raise InferInputError(f"{str(cal_path)!r}: cameras[{i}].name missing")
        if c["name"] in entries:
            raise InferInputError(f"{str(cal_path)!r}: cameras[{i}].name {c['name']!r} is listed twice")
        if c["name"] not in cameras:
            raise InferInputError(f"{str(cal_path)!r}: cameras[{i}].name {c['name']!r} is not a camera of the "
                                  f"model's ring {cameras}")
        entries[c["name"]] = (i, c)
    missing = [c for c in cameras if c not in entries]
    if missing:
        raise InferInputError(f"{str(cal_path)!r}: no entry for camera(s) {missing} (the model needs all of {cameras})")
    imgs, prevs, Ks, Es, masks = [], [], [], [], []
    in_size = None
    paired = all("prev_image" in entries[c][1] for c in cameras)
    for name in cameras:
        i, c = entries[name]
        where = f"{cal_path}: cameras[{i}] ({name})"
        for key in ("image", "K", "T_ego_cam"):
            if key not in c:
                raise InferInputError(f"{where}: field {key!r} missing")
        img = _read_rgb(folder / c["image"], f"{where}.image")
        if in_size is None:
            in_size = img.shape[:2]
        elif img.shape[:2] != in_size:
            raise InferInputError(f"{where}.image: size {img.shape[1]}x{img.shape[0]} differs from the first camera's "
                                  f"{in_size[1]}x{in_size[0]}")
        K = _matrix(c["K"], (3, 3), f"{where}.K")
        E = _matrix(c["T_ego_cam"], (4, 4), f"{where}.T_ego_cam")
        if not np.allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-4) or np.linalg.det(E[:3, :3]) < 0:
            raise InferInputError(f"{where}.T_ego_cam: its 3x3 part is not a rotation")
        prev = _read_rgb(folder / c["prev_image"], f"{where}.prev_image") if paired else img
        if prev.shape != img.shape:
            raise InferInputError(f"{where}.prev_image: size differs from its image")
        mask = None
        if "mask" in c:
            m = cv2.imread(str(folder / c["mask"]), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise InferInputError(f"{where}.mask: {str(folder / c['mask'])!r} is not a readable image")
            if m.shape != img.shape[:2]:
                raise InferInputError(f"{where}.mask: size differs from its image")
            mask = m > 0
        imgs.append(img), prevs.append(prev), Ks.append(K), Es.append(E), masks.append(mask)
    h0, w0 = in_size
    oh, ow = size or (h0, w0)
    from semismd.model import image_size_problem

    problem = image_size_problem(oh, ow)
    if problem:
        raise InferInputError(f"images of {w0}x{h0} px (width x height) at the network: {problem}; "
                              f"pass --size HxW (e.g. --size 448x800)")
    rs = lambda a, interp=cv2.INTER_AREA: a if (oh, ow) == (h0, w0) else cv2.resize(a, (ow, oh), interpolation=interp)  # noqa: E731
    K_net = np.stack([crop_resize_K(K, (0, 0), (h0, w0), (oh, ow)) for K in Ks])
    occ = None
    if any(m is not None for m in masks):
        occ = np.stack([rs(m.astype(np.float32), cv2.INTER_LINEAR) >= 0.5 if m is not None else np.zeros((oh, ow), bool)
                        for m in masks])
    return ImageFrame(key=folder.resolve().name, images=np.stack([np.stack([rs(x) for x in imgs]),
                                                                   np.stack([rs(x) for x in prevs])]),
                      K=np.stack([K_net, K_net]), E=np.stack(Es), occ=occ, input_size=(h0, w0), paired=paired)
