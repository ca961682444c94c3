"""DDAD (TRI's Dense Depth for Autonomous Driving) from its DGP JSON layout, as downloaded.

Layout read (DGP's protobuf messages written as JSON; DGP's own library is not
used, it does not install cleanly beside this stack):

* dataset JSON (``ddad_train_val/ddad.json`` in the download; any
  ``scene_dataset*.json``): ``scene_splits`` maps DGP split ids
  (``"0"`` train, ``"1"`` val, ``"2"`` test) to ``filenames`` of scene JSONs,
  relative to the dataset JSON's folder;
* scene JSON: ``samples`` (each with ``calibration_key`` and ``datum_keys``) and
  ``data`` (datums: ``id.name`` is the sensor, ``datum.image`` /
  ``datum.point_cloud`` has ``filename`` relative to the scene folder and
  ``pose``, the sensor's pose in the world, T_world_sensor);
* ``calibration/<calibration_key>.json``: ``names``, ``intrinsics``
  (fx, fy, cx, cy, skew) and ``extrinsics`` (sensor -> vehicle, T_vehicle_sensor);
* LiDAR ``.npz`` with ``data`` [P, >=3] (X, Y, Z, ...) in the LiDAR frame.

Frames and poses
----------------
The ego frame is DGP's vehicle frame (the calibration's reference; DDAD's LiDAR
extrinsic is the identity, with the origin on the ground).  ``E[n]`` is the
camera's calibration extrinsic.  The six cameras of a DDAD sample share one
timestamp, so the frame's ego pose ``T_world_ego[g]`` is taken from the
reference camera CAMERA_01: ``T_world_cam01 @ inv(E_cam01)`` (recorded in
``extra["ego_pose_reference"]``); the LiDAR sweep is at its own time and is
motion-compensated with its own pose (``pipeline.lidar``).

Images are cropped from the top-left corner to 1936x1084 (removing the bottom
rows, mostly ego body), then resized to ``image_size`` (default 448x800),
intrinsics adjusted (``pipeline.imageops``).  The source frame is the previous
sample, the next one at a scene start.

Self-occlusion masks (optional, ``mask_dir``) are read in SurroundDepth's
layout ``<mask_dir>/<CAMERA>/<scene>/mask.png`` at full resolution.
SurroundDepth's loader (datasets/mono_dataset.py) turns a mask into the weight
``mask[..., 0] == 0`` and its trainer multiplies the photometric loss by that
weight (runer.py, ``reprojection_losses *= inputs["mask"]``): a pixel value of
0 is visible scene, any other value (255 in their files) is ego body.  So
``occ = mask[..., 0] != 0``, then cropped and resized like the image (a pixel is
body when at least half of the area it covers is).
"""
from __future__ import annotations

import glob
import json
import logging
import os
from dataclasses import dataclass
from datetime import datetime, timezone

import cv2
import numpy as np

from pipeline.imageops import MissingInputError, crop_resize_K, crop_resize_image, crop_resize_mask, read_rgb
from pipeline.lidar import project_lidar_to_cameras
from pipeline.schema import CAMERA_RINGS, FramePair, ShardSchemaError, check_ring, make_key

log = logging.getLogger(__name__)

CAMERAS = CAMERA_RINGS["ddad"]
LIDAR = "LIDAR"
EGO_POSE_REFERENCE = "CAMERA_01"
SPLITS = {"train": "0", "val": "1", "test": "2"}  # DGP's DatasetSplit enum
CROP_HW = (1084, 1936)  # (H, W), from the top-left corner
DEFAULT_IMAGE_SIZE = (448, 800)
DEFAULT_DEPTH_RANGE = (0.1, 200.0)


class DDADFormatError(ValueError):
    """The DDAD/DGP input breaks an expectation; the message names the file and field."""


@dataclass
class _Frame:
    timestamp: int  # microseconds, of the reference camera's datum
    calibration_key: str
    image_files: tuple[str, ...]  # absolute, ring order
    T_world_cam: np.ndarray  # [N,4,4]
    lidar_file: str  # absolute
    T_world_lidar: np.ndarray  # [4,4]


@dataclass
class _Calibration:
    K_full: np.ndarray  # [N,3,3] at the native image size, ring order
    E: np.ndarray  # [N,4,4] T_ego_cam
    T_ego_lidar: np.ndarray  # [4,4]


@dataclass(frozen=True, eq=False)
class DDADSpec:
    """One frame pair, self-contained (the writer pickles specs to its workers, not the scene index).

    target / source are sample indices in temporal order within the scene.
    """

    scene: str
    target: int
    source: int
    frames: tuple[_Frame, _Frame]  # (target, source)
    calibration: _Calibration


@dataclass
class _Scene:
    name: str
    json_path: str
    frames: list[_Frame]
    calibrations: dict[str, _Calibration]


def pose_matrix(pose: dict, where: str) -> np.ndarray:
    """DGP Pose JSON {rotation: {qw,qx,qy,qz}, translation: {x,y,z}} -> [4,4] float64."""
    try:
        q = pose["rotation"]
        t = pose["translation"]
        w, x, y, z = (float(q[k]) for k in ("qw", "qx", "qy", "qz"))
        tx, ty, tz = (float(t[k]) for k in ("x", "y", "z"))
    except (KeyError, TypeError, ValueError) as e:
        raise DDADFormatError(f"{where}: pose lacks rotation qw/qx/qy/qz or translation x/y/z ({e!r})") from None
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(norm) or norm < 1e-6:
        raise DDADFormatError(f"{where}: rotation quaternion has norm {norm}")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = [tx, ty, tz]
    return T


def parse_timestamp_us(stamp: str, where: str) -> int:
    """DGP ``id.timestamp`` (RFC 3339, e.g. '2464-11-12T01:04:10.027900Z') -> integer microseconds since 1970."""
    try:
        dt = datetime.strptime(stamp, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc)
    except (TypeError, ValueError):
        try:
            dt = datetime.strptime(stamp, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc)
        except (TypeError, ValueError):
            raise DDADFormatError(f"{where}: timestamp {stamp!r} is not RFC 3339 UTC") from None
    delta = dt - datetime(1970, 1, 1, tzinfo=timezone.utc)
    return (delta.days * 86400 + delta.seconds) * 1_000_000 + delta.microseconds


def _load_json(path: str) -> dict:
    if not os.path.isfile(path):
        raise DDADFormatError(f"{path}: file missing")
    try:
        with open(path) as f:
            return json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise DDADFormatError(f"{path}: not valid JSON ({e})") from None


def find_dataset_json(dataroot: str) -> str:
    """The DGP dataset JSON under ``dataroot``: ``ddad_train_val/ddad.json``, ``ddad.json`` or one
    ``scene_dataset*.json``."""
    if not os.path.isdir(dataroot):
        raise DDADFormatError(f"dataroot {dataroot}: not a directory")
    for rel in ("ddad_train_val/ddad.json", "ddad.json"):
        p = os.path.join(dataroot, rel)
        if os.path.isfile(p):
            return p
    found = sorted(glob.glob(os.path.join(dataroot, "scene_dataset*.json"))
                   + glob.glob(os.path.join(dataroot, "*", "scene_dataset*.json")))
    if len(found) == 1:
        return found[0]
    if not found:
        raise DDADFormatError(f"{dataroot}: no DGP dataset JSON found (looked for ddad_train_val/ddad.json, ddad.json, "
                              "scene_dataset*.json); name it with dataset_json / --dataset-json")
    raise DDADFormatError(f"{dataroot}: several dataset JSONs {found}; choose one with dataset_json / --dataset-json")


class DDADSource:
    """DDAD scenes of one split as frame pairs (a ``ShardSource``).

    dataroot      folder of the DDAD download (or of a DGP scene dataset)
    split         'train' | 'val' | 'test' (or DGP's ids '0', '1', '2')
    dataset_json  path of the dataset JSON (absolute or relative to dataroot); found under dataroot if None
    scenes        keep only these scene names (scene folder names, e.g. '000150'); None = all of the split
    image_size    (H, W) output size; images are first cropped to ``CROP_HW`` from the top-left
    mask_dir      SurroundDepth-layout self-occlusion masks; None = no ``occ`` member
    depth_range   (D_min, D_max) metres recorded in each sample
    skip_static   drop pairs whose ego translation is below ``static_threshold`` metres

    All scenes are indexed in the constructor, so malformed input (missing
    cameras, a broken ring, unknown split) is refused before any shard is written.
    """

    name = "ddad"

    def __init__(self, dataroot: str, split: str = "train", dataset_json: str | None = None,
                 scenes: list[str] | None = None, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                 mask_dir: str | None = None, depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE,
                 skip_static: bool = False, static_threshold: float = 0.1):
        self.dataroot = os.path.abspath(dataroot)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.mask_dir = os.path.abspath(mask_dir) if mask_dir else None
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        if self.mask_dir is not None and not os.path.isdir(self.mask_dir):
            raise DDADFormatError(f"mask_dir {self.mask_dir}: not a directory")
        if dataset_json is None:
            self.dataset_json = find_dataset_json(self.dataroot)
        else:
            self.dataset_json = (dataset_json if os.path.isabs(dataset_json)
                                 else os.path.join(self.dataroot, dataset_json))
        meta = _load_json(self.dataset_json)
        md = meta.get("metadata", {})
        self.version = f"{md.get('name', 'ddad')}-v{md.get('version', '?')}"

        split_id = SPLITS.get(str(split), str(split))
        if split_id not in SPLITS.values():
            raise DDADFormatError(f"split {split!r} is unknown; use one of {sorted(SPLITS)} (DGP ids 0, 1, 2)")
        splits = meta.get("scene_splits")
        if not isinstance(splits, dict):
            raise DDADFormatError(f"{self.dataset_json}: field 'scene_splits' missing")
        if split_id not in splits:
            raise DDADFormatError(f"{self.dataset_json}: field 'scene_splits' has no split {split!r} (id {split_id}); "
                                  f"it has ids {sorted(splits)}")
        self.split = str(split)
        files = splits[split_id].get("filenames", [])
        base = os.path.dirname(self.dataset_json)
        wanted = set(scenes) if scenes is not None else None
        self._scenes: dict[str, _Scene] = {}
        for rel in files:
            path = os.path.join(base, rel)
            name = os.path.basename(os.path.dirname(path))
            if wanted is not None and name not in wanted:
                continue
            if name in self._scenes:
                raise DDADFormatError(f"{self.dataset_json}: scene folder {name!r} listed twice in split {split!r}")
            self._scenes[name] = self._index_scene(name, path)
        if wanted is not None and wanted - set(self._scenes):
            raise DDADFormatError(f"{self.dataset_json}: scenes {sorted(wanted - set(self._scenes))} are not in split "
                                  f"{split!r}")
        if self.mask_dir is not None:  # all masks up front: a missing one must not stop a build half-way
            for name in self._scenes:
                for cam in CAMERAS:
                    path = self._mask_path(cam, name)
                    if not os.path.isfile(path):
                        raise MissingInputError(f"self-occlusion mask missing: {path} (mask_dir layout "
                                                "<CAMERA>/<scene>/mask.png)")
        self.skip_static = bool(skip_static)
        self.static_threshold = float(static_threshold)
        self.skipped: list[tuple[str, str]] = []  # (scene/sample, reason)
        self._specs = self._make_specs()

    # ------------------------------------------------------------------ indexing

    def _calibration(self, scene_dir: str, key: str) -> _Calibration:
        path = os.path.join(scene_dir, "calibration", f"{key}.json")
        c = _load_json(path)
        names = c.get("names")
        if not isinstance(names, list) or len(c.get("intrinsics", [])) != len(names) \
                or len(c.get("extrinsics", [])) != len(names):
            raise DDADFormatError(f"{path}: fields 'names', 'intrinsics', 'extrinsics' missing or of unequal length")
        missing = [n for n in (*CAMERAS, LIDAR) if n not in names]
        if missing:
            raise DDADFormatError(f"{path}: field 'names' lacks {missing}; DDAD needs the six-camera ring "
                                  f"{list(CAMERAS)} and {LIDAR} (it has {names})")
        K, E = [], []
        for cam in CAMERAS:
            i = names.index(cam)
            intr = c["intrinsics"][i]
            try:
                fx, fy, cx, cy = (float(intr[k]) for k in ("fx", "fy", "cx", "cy"))
                skew = float(intr.get("skew", 0.0))
            except (KeyError, TypeError, ValueError):
                raise DDADFormatError(f"{path}: intrinsics[{i}] ({cam}) lacks fx, fy, cx, cy") from None
            if not (fx > 0 and fy > 0):
                raise DDADFormatError(f"{path}: intrinsics[{i}] ({cam}) has fx={fx}, fy={fy}; a camera needs > 0")
            K.append([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
            E.append(pose_matrix(c["extrinsics"][i], f"{path}: extrinsics[{i}] ({cam})"))
        E = np.stack(E)
        try:
            check_ring(E, key=os.path.basename(scene_dir), member=f"{path}:extrinsics")
        except ShardSchemaError as e:
            raise DDADFormatError(f"{path}: camera extrinsics of {list(CAMERAS)} are not a clockwise ring "
                                  f"({e})") from None
        T_ego_lidar = pose_matrix(c["extrinsics"][names.index(LIDAR)], f"{path}: extrinsics ({LIDAR})")
        return _Calibration(K_full=np.asarray(K), E=E, T_ego_lidar=T_ego_lidar)

    def _index_scene(self, name: str, path: str) -> _Scene:
        scene = _load_json(path)
        scene_dir = os.path.dirname(path)
        for field_name in ("samples", "data"):
            if not isinstance(scene.get(field_name), list):
                raise DDADFormatError(f"{path}: field {field_name!r} missing")
        data = {d.get("key"): d for d in scene["data"]}
        calibrations: dict[str, _Calibration] = {}
        frames: list[_Frame] = []
        for si, sample in enumerate(scene["samples"]):
            where = f"{path}: samples[{si}]"
            ckey = sample.get("calibration_key")
            if not ckey:
                raise DDADFormatError(f"{where}: field 'calibration_key' missing")
            if ckey not in calibrations:
                calibrations[ckey] = self._calibration(scene_dir, ckey)
            by_name = {}
            for dk in sample.get("datum_keys", []):
                if dk not in data:
                    raise DDADFormatError(f"{where}: datum_keys names {dk!r}, which is not in field 'data'")
                by_name[data[dk]["id"]["name"]] = data[dk]
            missing = [n for n in (*CAMERAS, LIDAR) if n not in by_name]
            if missing:
                raise DDADFormatError(f"{where}: field 'datum_keys' has no datum for {missing}")
            images, T_world_cam = [], []
            for cam in CAMERAS:
                img = by_name[cam]["datum"].get("image")
                if img is None or "filename" not in img or "pose" not in img:
                    raise DDADFormatError(f"{where}: datum of {cam} is not an image with filename and pose")
                h, w = int(img.get("height", 0)), int(img.get("width", 0))
                if h < CROP_HW[0] or w < CROP_HW[1]:
                    raise DDADFormatError(f"{where}: {cam} image {img['filename']} is {w}x{h}, smaller than the "
                                          f"{CROP_HW[1]}x{CROP_HW[0]} crop")
                images.append(os.path.join(scene_dir, img["filename"]))
                T_world_cam.append(pose_matrix(img["pose"], f"{where}: {cam} datum pose"))
            pc = by_name[LIDAR]["datum"].get("point_cloud")
            if pc is None or "filename" not in pc or "pose" not in pc:
                raise DDADFormatError(f"{where}: datum of {LIDAR} is not a point cloud with filename and pose")
            fmt = pc.get("point_format", ["X", "Y", "Z"])
            if list(fmt[:3]) != ["X", "Y", "Z"]:
                raise DDADFormatError(f"{where}: {LIDAR} point_format {fmt} does not start with X, Y, Z")
            ref = by_name[EGO_POSE_REFERENCE]
            frames.append(_Frame(
                timestamp=parse_timestamp_us(ref["id"].get("timestamp"), f"{where}: {EGO_POSE_REFERENCE} id"),
                calibration_key=ckey, image_files=tuple(images), T_world_cam=np.stack(T_world_cam),
                lidar_file=os.path.join(scene_dir, pc["filename"]),
                T_world_lidar=pose_matrix(pc["pose"], f"{where}: {LIDAR} datum pose"),
            ))
        frames.sort(key=lambda f: f.timestamp)
        return _Scene(name=name, json_path=path, frames=frames, calibrations=calibrations)

    @staticmethod
    def _T_world_ego(calib: _Calibration, frame: _Frame) -> np.ndarray:
        ref = CAMERAS.index(EGO_POSE_REFERENCE)
        return frame.T_world_cam[ref] @ np.linalg.inv(calib.E[ref])

    def _make_specs(self) -> list[DDADSpec]:
        specs = []
        for name in sorted(self._scenes):
            scene = self._scenes[name]
            n = len(scene.frames)
            if n < 2:
                self.skipped.append((name, f"{n} sample(s): no adjacent frame"))
                log.warning("DDAD scene %s has %d sample(s), no frame pair; skipped", name, n)
                continue
            for i in range(n):
                j = i - 1 if i > 0 else i + 1
                if self.skip_static:
                    a, b = (self._T_world_ego(scene.calibrations[scene.frames[k].calibration_key], scene.frames[k])
                            for k in (i, j))
                    moved = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
                    if moved < self.static_threshold:
                        self.skipped.append((f"{name}/{i}", f"static: ego moved {moved:.3f} m"))
                        continue
                f0, f1 = scene.frames[i], scene.frames[j]
                if f0.calibration_key != f1.calibration_key:
                    # E is one per pair in the contract; a calibration change inside a pair would make it ambiguous.
                    raise DDADFormatError(f"{scene.json_path}: samples {i} and {j} have different calibration_key; "
                                          "a frame pair needs one rig")
                specs.append(DDADSpec(scene=name, target=i, source=j, frames=(f0, f1),
                                      calibration=scene.calibrations[f0.calibration_key]))
        return specs

    # ------------------------------------------------------------------ ShardSource

    def specs(self) -> list[DDADSpec]:
        if self._specs is None:
            raise RuntimeError("this DDADSource was unpickled for building only; call specs() on the original")
        return list(self._specs)

    def __getstate__(self):
        # The writer pickles the source with every shard task; the specs travel separately, per shard.
        state = dict(self.__dict__)
        state["_specs"] = None
        state["_scenes"] = {}
        return state

    @property
    def scenes(self) -> list[str]:
        return sorted(self._scenes)

    def _frame_arrays(self, calib: _Calibration, frame: _Frame):
        """-> images uint8 [N,H,W,3], K [N,3,3], depth float32 [N,H,W] at ``image_size``."""
        K = np.stack([crop_resize_K(k, (0, 0), CROP_HW, self.image_size) for k in calib.K_full])
        images = np.stack([crop_resize_image(read_rgb(f), (0, 0), CROP_HW, self.image_size, what=f)
                           for f in frame.image_files])
        points = self.load_lidar(frame.lidar_file)
        T_world_egocam = frame.T_world_cam @ np.linalg.inv(calib.E)
        T_world_egolidar = frame.T_world_lidar @ np.linalg.inv(calib.T_ego_lidar)
        depth = project_lidar_to_cameras(points, calib.T_ego_lidar, T_world_egolidar, T_world_egocam, calib.E, K,
                                         self.image_size, min_depth=self.depth_range[0])
        return images, K, depth

    @staticmethod
    def load_lidar(path: str) -> np.ndarray:
        """DGP LiDAR .npz -> points [P,3] metres in the LiDAR frame."""
        if not os.path.isfile(path):
            raise MissingInputError(f"LiDAR file missing: {path}")
        with np.load(path) as z:
            if "data" not in z:
                raise DDADFormatError(f"{path}: no array 'data' (has {list(z.keys())})")
            data = z["data"]
        if data.ndim != 2 or data.shape[1] < 3:
            raise DDADFormatError(f"{path}: 'data' has shape {data.shape}, expected [P, >=3]")
        return np.asarray(data[:, :3], dtype=np.float64)

    def _mask_path(self, camera: str, scene: str) -> str:
        return os.path.join(self.mask_dir, camera, scene, "mask.png")

    def load_occlusion(self, scene: str) -> np.ndarray | None:
        """Self-occlusion masks of a scene -> bool [N,H,W] (True = ego body) at ``image_size``; None without
        mask_dir."""
        if self.mask_dir is None:
            return None
        out = []
        for cam in CAMERAS:
            path = self._mask_path(cam, scene)
            if not os.path.isfile(path):
                raise MissingInputError(f"self-occlusion mask missing: {path}")
            m = cv2.imread(path, cv2.IMREAD_UNCHANGED)
            if m is None:
                raise DDADFormatError(f"{path}: does not decode as an image")
            body = (m[..., 0] if m.ndim == 3 else m) != 0
            out.append(crop_resize_mask(body, (0, 0), CROP_HW, self.image_size, what=path))
        return np.stack(out)

    def build(self, spec: DDADSpec) -> FramePair:
        frames, calib = spec.frames, spec.calibration
        arrays = [self._frame_arrays(calib, f) for f in frames]
        return FramePair(
            key=make_key("ddad", spec.scene, frames[0].timestamp),
            dataset="ddad", scene=spec.scene,
            timestamps=(frames[0].timestamp, frames[1].timestamp),
            cameras=tuple(CAMERAS),
            images=np.stack([a[0] for a in arrays]),
            K=np.stack([a[1] for a in arrays]),
            E=calib.E.copy(),
            T_world_ego=np.stack([self._T_world_ego(calib, f) for f in frames]),
            depth_range=self.depth_range,
            depth=np.stack([a[2] for a in arrays]),
            occ=self.load_occlusion(spec.scene),
            extra={"ego_pose_reference": EGO_POSE_REFERENCE, "sample_index": [spec.target, spec.source],
                   "lidar_files": [os.path.basename(f.lidar_file) for f in frames]},
        )
