"""nuScenes keyframes as frame pairs, through the official nuscenes-devkit.

Targets are the keyframe samples of the scenes of an official split
(``nuscenes.utils.splits.create_splits_scenes``).  The source frame of each
camera is, by ``source``:

* ``"prev"`` (default): the camera's previous sweep (``sample_data.prev``,
  about 83 ms earlier at 12 Hz), the next sweep when there is none;
* ``"next"``: the next sweep, the previous one when there is none;
* ``"keyframe"``: the same camera in the previous keyframe sample (0.5 s), the
  next keyframe at a scene start.

All six cameras take the same direction; a sample where that is impossible
(no adjacent sweep/keyframe for some camera, as in a tables-only keyframe
extract) is skipped and listed in ``skipped`` with the reason, never a crash.

Timing and poses
----------------
nuScenes cameras fire one after another as the LiDAR sweeps past them, so the
six images of one "frame" lie up to about 50 ms apart, each with its own
``ego_pose``.  The contract has one ego pose per frame: ``T_world_ego[g]`` is
the ego pose of the reference camera CAM_FRONT in frame g
(``extra["ego_pose_reference"]``).  The exact per-camera ego poses are

* used in the LiDAR projection (LiDAR -> ego at LiDAR time -> world -> ego at
  each camera's time -> camera: ``pipeline.lidar``, the chain of the devkit's
  ``NuScenesExplorer.map_pointcloud_to_image``), and
* recorded in ``extra["T_world_ego_per_camera"]`` ([G][N] 4x4), for
  evaluation.  The relative motion target -> source of every camera spans the
  same sweep interval, so the single ego motion the network predicts differs
  from each camera's true motion only by the change of velocity within ~50 ms.

The LiDAR of the target frame is the sample's LIDAR_TOP keyframe sweep; that
of the source frame is the LIDAR_TOP sweep (20 Hz) nearest in time to the
source CAM_FRONT image.

Images (1600x900) are resized to ``image_size`` (default 448x800) with the
intrinsics scaled per axis (900 -> 448 is not 1600 -> 800's factor 0.5).

Scene selection ("aggressive" scenes, the paper's 300)
------------------------------------------------------
``ego_motion_aggressiveness`` scores a scene from its keyframe ego poses
(LIDAR_TOP sample_data, 2 Hz) as

    mean |yaw rate| [rad/s]  +  mean |longitudinal acceleration| [m/s^2]

(both taken as plain numbers; in nuScenes they are of similar size, 0.0-0.5
rad/s and 0.0-1.5 m/s^2).  ``top_aggressive=N`` keeps the N highest-scoring
scenes of the split.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import numpy as np

from pipeline.imageops import MissingInputError, crop_resize_K, crop_resize_image, read_rgb
from pipeline.lidar import project_lidar_to_cameras
from pipeline.schema import CAMERA_RINGS, FramePair, ShardSchemaError, check_ring, make_key

log = logging.getLogger(__name__)

CAMERAS = CAMERA_RINGS["nuscenes"]
LIDAR = "LIDAR_TOP"
EGO_POSE_REFERENCE = "CAM_FRONT"
SOURCE_MODES = ("prev", "next", "keyframe")
DEFAULT_IMAGE_SIZE = (448, 800)
DEFAULT_DEPTH_RANGE = (0.1, 80.0)


class NuScenesFormatError(ValueError):
    """The nuScenes input breaks an expectation; the message names the table, token or file."""


@dataclass(frozen=True, eq=False)
class SensorData:
    """What the builder needs of one sample_data record (read from the devkit tables once)."""

    token: str
    filename: str  # relative to dataroot
    timestamp: int  # microseconds
    size_hw: tuple[int, int]
    T_world_ego: np.ndarray  # [4,4] ego pose at this sample_data's time
    T_ego_sensor: np.ndarray  # [4,4] calibrated_sensor
    K: np.ndarray | None  # [3,3] at the native size (cameras only)


@dataclass(frozen=True, eq=False)
class NuScenesSpec:
    """One frame pair, self-contained (the writer pickles specs to its workers, not the devkit).

    cameras  [G][N] camera records, ring order; lidar  [G] LIDAR_TOP records.
    """

    scene: str
    sample_token: str
    cameras: tuple[tuple[SensorData, ...], tuple[SensorData, ...]]
    lidar: tuple[SensorData, SensorData]


def _quat_matrix(q, where: str) -> np.ndarray:
    """nuScenes quaternion [w, x, y, z] -> rotation [3,3]."""
    if len(q) != 4:
        raise NuScenesFormatError(f"{where}: rotation {q} is not a quaternion [w, x, y, z]")
    w, x, y, z = (float(v) for v in q)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(n) or n < 1e-6:
        raise NuScenesFormatError(f"{where}: rotation quaternion has norm {n}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _rigid(record: dict, where: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _quat_matrix(record["rotation"], where)
    T[:3, 3] = np.asarray(record["translation"], dtype=np.float64)
    return T


def ego_motion_aggressiveness(timestamps_us, T_world_ego) -> float:
    """Mean |yaw rate| (rad/s) + mean |longitudinal acceleration| (m/s^2) of a pose track.

    timestamps_us [S] microseconds, increasing; T_world_ego [S,4,4].
    Yaw is the heading of the ego x axis in the world xy plane.  Speeds are
    finite differences over consecutive poses, accelerations over consecutive
    speeds.  Fewer than 2 poses give 0 (no motion observable); 2 poses give the
    yaw-rate term only.
    """
    t = np.asarray(timestamps_us, dtype=np.float64) * 1e-6
    T = np.asarray(T_world_ego, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or t.shape != (T.shape[0],):
        raise ValueError(f"ego_motion_aggressiveness: need timestamps [S] and T_world_ego [S,4,4], "
                         f"got {t.shape}, {T.shape}")
    if len(t) < 2:
        return 0.0
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise ValueError("ego_motion_aggressiveness: timestamps must increase")
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    dyaw = (np.diff(yaw) + np.pi) % (2 * np.pi) - np.pi
    score = float(np.mean(np.abs(dyaw / dt)))
    if len(t) >= 3:
        speed = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) / dt
        t_mid = 0.5 * (t[1:] + t[:-1])
        score += float(np.mean(np.abs(np.diff(speed) / np.diff(t_mid))))
    return score


def load_nuscenes(dataroot: str, version: str):
    """``NuScenes(version, dataroot)`` with a clear error when the tables are not there."""
    from nuscenes.nuscenes import NuScenes

    table_dir = os.path.join(dataroot, version)
    if not os.path.isdir(table_dir):
        raise NuScenesFormatError(f"nuScenes tables of version {version!r} missing: {table_dir} is not a directory")
    try:
        return NuScenes(version=version, dataroot=dataroot, verbose=False)
    except FileNotFoundError as e:  # a table: its repr would drop the file name, so name it here
        raise NuScenesFormatError(f"nuscenes-devkit could not load {table_dir}: file missing: "
                                  f"{e.filename or e}") from None
    except (AssertionError, KeyError) as e:  # the devkit's asserts name the file (e.g. a map mask)
        raise NuScenesFormatError(f"nuscenes-devkit could not load {table_dir}: {type(e).__name__}: {e}") from None


class NuScenesSource:
    """Keyframe samples of one nuScenes split as frame pairs (a ``ShardSource``).

    dataroot         nuScenes root (holding ``<version>/``, ``samples/``, ``sweeps/``)
    version          'v1.0-trainval', 'v1.0-mini', 'v1.0-test'
    split            an official split name of ``create_splits_scenes`` ('train', 'val', 'mini_train', ...)
    source           'prev' | 'next' | 'keyframe' (module docstring)
    image_size       (H, W) output size
    skip_static      drop pairs whose reference-camera ego translation is below ``static_threshold`` metres
    top_aggressive   keep only the N scenes with the highest ``ego_motion_aggressiveness``
    depth_range      (D_min, D_max) metres recorded in each sample
    nusc             an already loaded ``NuScenes`` of this dataroot/version (else loaded here)

    Everything the builder needs is read from the devkit tables in the
    constructor; the devkit object itself is not kept, so the source pickles
    small for the writer's worker processes.
    """

    name = "nuscenes"

    def __init__(self, dataroot: str, version: str = "v1.0-trainval", split: str = "train", source: str = "prev",
                 image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, skip_static: bool = False,
                 static_threshold: float = 0.1, top_aggressive: int | None = None,
                 depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE, nusc=None):
        from nuscenes.utils.splits import create_splits_scenes

        if source not in SOURCE_MODES:
            raise NuScenesFormatError(f"source {source!r} is unknown; use one of {list(SOURCE_MODES)}")
        splits = create_splits_scenes()
        if split not in splits:
            raise NuScenesFormatError(f"split {split!r} is unknown; the devkit's splits are {sorted(splits)}")
        if top_aggressive is not None and int(top_aggressive) < 1:
            raise NuScenesFormatError(f"top_aggressive must be >= 1, got {top_aggressive}")
        self.dataroot = os.path.abspath(dataroot)
        self.version = version
        self.split = split
        self.source = source
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        self.skip_static = bool(skip_static)
        self.static_threshold = float(static_threshold)
        nusc = nusc if nusc is not None else load_nuscenes(self.dataroot, version)

        in_split = set(splits[split])
        scenes = [s for s in nusc.scene if s["name"] in in_split]
        if not scenes:
            raise NuScenesFormatError(f"split {split!r} selects no scene of {version} in {self.dataroot} "
                                      f"(the version has {sorted(s['name'] for s in nusc.scene)[:5]}...)")
        samples_by_scene: dict[str, list[dict]] = {s["token"]: [] for s in scenes}
        for smp in nusc.sample:  # scene.first_sample_token is not in every extract; group by scene_token instead
            if smp["scene_token"] in samples_by_scene:
                samples_by_scene[smp["scene_token"]].append(smp)
        for lst in samples_by_scene.values():
            lst.sort(key=lambda s: s["timestamp"])

        self._cache: dict[str, SensorData] = {}  # sample_data token -> record, while indexing
        self.scene_scores = {s["name"]: self._scene_score(nusc, samples_by_scene[s["token"]]) for s in scenes}
        if top_aggressive is not None:
            ranked = sorted(scenes, key=lambda s: (-self.scene_scores[s["name"]], s["name"]))
            scenes = ranked[:int(top_aggressive)]
        self.scene_names = sorted(s["name"] for s in scenes)

        self.skipped: list[tuple[str, str]] = []  # (sample token, reason)
        self._specs: list[NuScenesSpec] = []
        self._skipped_keyframes: dict[str, tuple[tuple[SensorData, ...], SensorData]] = {}
        for scene in sorted(scenes, key=lambda s: s["name"]):
            for smp in samples_by_scene[scene["token"]]:
                spec = self._pair(nusc, scene["name"], smp)
                if spec is not None:
                    self._specs.append(spec)
        del self._cache
        if self.skipped:
            log.warning("nuScenes: %d of %d keyframes skipped; first: %s: %s", len(self.skipped),
                        len(self.skipped) + len(self._specs), *self.skipped[0])

    # ------------------------------------------------------------------ indexing

    def _record(self, nusc, token: str) -> SensorData:
        if token in self._cache:
            return self._cache[token]
        sd = nusc.get("sample_data", token)
        where = f"sample_data {token} ({sd.get('filename')})"
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        K = None
        if sd.get("sensor_modality") == "camera":
            K = np.asarray(cs.get("camera_intrinsic") or [], dtype=np.float64)
            if K.shape != (3, 3):
                raise NuScenesFormatError(f"calibrated_sensor {cs['token']} of {where}: camera_intrinsic is not 3x3")
        rec = SensorData(token=token, filename=sd["filename"], timestamp=int(sd["timestamp"]),
                         size_hw=(int(sd.get("height") or 0), int(sd.get("width") or 0)),
                         T_world_ego=_rigid(ep, f"ego_pose {ep['token']}"),
                         T_ego_sensor=_rigid(cs, f"calibrated_sensor {cs['token']}"), K=K)
        self._cache[token] = rec
        return rec

    def _scene_score(self, nusc, samples: list[dict]) -> float:
        lidar = [self._record(nusc, s["data"][LIDAR]) for s in samples if LIDAR in s["data"]]
        if not lidar:
            return 0.0
        return ego_motion_aggressiveness([r.timestamp for r in lidar], np.stack([r.T_world_ego for r in lidar]))

    @staticmethod
    def _adjacent_sweep(nusc, token: str, direction: str) -> str:
        return nusc.get("sample_data", token).get(direction, "")  # absent in some extracts: no neighbour

    def _pair(self, nusc, scene: str, smp: dict) -> NuScenesSpec | None:
        missing = [c for c in (*CAMERAS, LIDAR) if c not in smp["data"]]
        if missing:
            raise NuScenesFormatError(f"sample {smp['token']} (scene {scene}): field 'data' lacks channels {missing}")
        tgt_cams = tuple(smp["data"][c] for c in CAMERAS)
        tgt_lidar = smp["data"][LIDAR]
        recs = [self._record(nusc, t) for t in tgt_cams]
        lidar_rec = self._record(nusc, tgt_lidar)
        self._check_ring(smp["token"], recs)

        order = {"prev": ("prev", "next"), "next": ("next", "prev"), "keyframe": ("prev", "next")}[self.source]
        src_cams = None
        for direction in order:
            if self.source == "keyframe":
                adj = smp.get(direction, "")
                if adj:
                    adj_data = nusc.get("sample", adj)["data"]
                    if all(c in adj_data for c in (*CAMERAS, LIDAR)):
                        src_cams = tuple(adj_data[c] for c in CAMERAS)
                        src_lidar = adj_data[LIDAR]
                        break
            else:
                cand = tuple(self._adjacent_sweep(nusc, t, direction) for t in tgt_cams)
                if all(cand):
                    src_cams = cand
                    t_ref = self._record(nusc, cand[CAMERAS.index(EGO_POSE_REFERENCE)]).timestamp
                    src_lidar = self._nearest_lidar(nusc, tgt_lidar, direction, t_ref)
                    break
        if src_cams is None:
            what = "keyframe" if self.source == "keyframe" else "camera sweep"
            self.skipped.append((smp["token"], f"scene {scene}: no adjacent {what} (previous or next) for all six "
                                               "cameras"))
            self._skipped_keyframes[smp["token"]] = (tuple(recs), lidar_rec)
            return None
        src_recs = [self._record(nusc, t) for t in src_cams]
        if self.skip_static:
            ref = CAMERAS.index(EGO_POSE_REFERENCE)
            moved = float(np.linalg.norm(recs[ref].T_world_ego[:3, 3] - src_recs[ref].T_world_ego[:3, 3]))
            if moved < self.static_threshold:
                self.skipped.append((smp["token"], f"scene {scene}: static, ego moved {moved:.3f} m"))
                self._skipped_keyframes[smp["token"]] = (tuple(recs), lidar_rec)
                return None
        return NuScenesSpec(scene=scene, sample_token=smp["token"], cameras=(tuple(recs), tuple(src_recs)),
                            lidar=(lidar_rec, self._record(nusc, src_lidar)))

    def _nearest_lidar(self, nusc, start: str, direction: str, t_ref: int) -> str:
        """The LIDAR_TOP sample_data nearest in time to ``t_ref``, walking from ``start`` towards ``direction``."""
        best = start
        best_dt = abs(self._record(nusc, start).timestamp - t_ref)
        while True:
            nxt = self._adjacent_sweep(nusc, best, direction)
            if not nxt:
                return best
            dt = abs(self._record(nusc, nxt).timestamp - t_ref)
            if dt >= best_dt:
                return best
            best, best_dt = nxt, dt

    def _check_ring(self, sample_token: str, recs: list[SensorData]) -> None:
        E = np.stack([r.T_ego_sensor for r in recs])
        try:
            check_ring(E, key=sample_token, member="calibrated_sensor")
        except ShardSchemaError as e:
            raise NuScenesFormatError(f"sample {sample_token}: calibrated_sensor extrinsics of {list(CAMERAS)} are "
                                      f"not a clockwise ring ({e})") from None

    # ------------------------------------------------------------------ ShardSource

    def specs(self) -> list[NuScenesSpec]:
        if self._specs is None:
            raise RuntimeError("this NuScenesSource was unpickled for building only; call specs() on the original")
        return list(self._specs)

    def __getstate__(self):
        # The writer pickles the source with every shard task; the specs travel separately, per shard.
        state = dict(self.__dict__)
        state["_specs"] = None
        state["_skipped_keyframes"] = {}
        return state

    def _K(self, rec: SensorData, where: str) -> np.ndarray:
        h, w = rec.size_hw
        if h <= 0 or w <= 0:
            raise NuScenesFormatError(f"{where}: sample_data has no width/height")
        return crop_resize_K(rec.K, (0, 0), (h, w), self.image_size)

    def _image(self, rec: SensorData) -> np.ndarray:
        path = os.path.join(self.dataroot, rec.filename)
        img = read_rgb(path)
        if img.shape[:2] != rec.size_hw:
            raise NuScenesFormatError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, sample_data says "
                                      f"{rec.size_hw[1]}x{rec.size_hw[0]}")
        return crop_resize_image(img, (0, 0), rec.size_hw, self.image_size, what=path)

    def load_lidar(self, rec: SensorData) -> np.ndarray:
        """LIDAR_TOP record -> points [P,3] metres in the LiDAR frame (devkit ``LidarPointCloud``)."""
        from nuscenes.utils.data_classes import LidarPointCloud

        path = os.path.join(self.dataroot, rec.filename)
        if not os.path.isfile(path):
            raise MissingInputError(f"LiDAR file missing: {path}")
        return LidarPointCloud.from_file(path).points[:3].T.astype(np.float64)

    def frame_depth(self, cams: tuple[SensorData, ...], lid: SensorData) -> np.ndarray:
        """One LIDAR_TOP sweep projected into six camera images -> depth float32 [N,H,W] metres at ``image_size``."""
        K = np.stack([self._K(r, r.filename) for r in cams])
        return project_lidar_to_cameras(
            self.load_lidar(lid), lid.T_ego_sensor, lid.T_world_ego,
            np.stack([r.T_world_ego for r in cams]), np.stack([r.T_ego_sensor for r in cams]), K,
            self.image_size, min_depth=self.depth_range[0])

    def keyframe_depth(self, sample_token: str) -> np.ndarray:
        """The keyframe's LIDAR_TOP in its six cameras -> depth float32 [N,H,W] (also for skipped keyframes)."""
        if sample_token in self._skipped_keyframes:
            return self.frame_depth(*self._skipped_keyframes[sample_token])
        for spec in self._specs or ():
            if spec.sample_token == sample_token:
                return self.frame_depth(spec.cameras[0], spec.lidar[0])
        raise KeyError(f"sample {sample_token} is not a keyframe of the selected scenes")

    def build(self, spec: NuScenesSpec) -> FramePair:
        frames = []
        for g in range(2):
            cams = spec.cameras[g]
            images = np.stack([self._image(r) for r in cams])
            K = np.stack([self._K(r, r.filename) for r in cams])
            depth = self.frame_depth(cams, spec.lidar[g])
            frames.append((cams, images, K, depth))
        ref = CAMERAS.index(EGO_POSE_REFERENCE)
        tgt_cams = frames[0][0]
        return FramePair(
            key=make_key("nuscenes", spec.scene, tgt_cams[ref].timestamp),
            dataset="nuscenes", scene=spec.scene,
            timestamps=(tgt_cams[ref].timestamp, frames[1][0][ref].timestamp),
            cameras=tuple(CAMERAS),
            images=np.stack([f[1] for f in frames]),
            K=np.stack([f[2] for f in frames]),
            E=np.stack([r.T_ego_sensor for r in tgt_cams]),
            T_world_ego=np.stack([f[0][ref].T_world_ego for f in frames]),
            depth_range=self.depth_range,
            depth=np.stack([f[3] for f in frames]),
            extra={
                "ego_pose_reference": EGO_POSE_REFERENCE, "sample_token": spec.sample_token,
                "source_mode": self.source,
                "camera_timestamps": [[r.timestamp for r in f[0]] for f in frames],
                "T_world_ego_per_camera": [[r.T_world_ego.tolist() for r in f[0]] for f in frames],
            },
        )
