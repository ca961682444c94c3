"""The shard sample contract (DESIGN.md §3): one WebDataset sample = one frame pair.

Everything that writes or reads a shard goes through this module: member names,
encodings, the JSON metadata, the per-member checksums, and ``validate``.

Conventions
-----------
* G = 2 frames: ``f0`` is the target frame (time t), ``f1`` the source frame.
* N = 6 cameras in a ring ordered clockwise seen from above (x forward, y left,
  z up): front, front-right, back-right, back, back-left, front-left.
* ``T_a_b`` maps points in frame b to frame a.  ``E[n] = T_ego_cam[n]``
  (camera -> ego), ``T_world_ego[g]`` (ego at frame g -> world).
* Camera frame: x right, y down, z forward (OpenCV).
* Depth is metres along the optical axis (z), 0 = no measurement.

Members of sample ``<key>`` (schema version 2)
-----------------------------------------------
``<key>.json``                 metadata (see ``FramePair.meta_json``)
``<key>.crc.json``             CRC-32 of every other member of the sample: ``{member: crc}``
``<key>.f{g}.{n}.jpg``         RGB uint8, JPEG
``<key>.f{g}.{n}.depth.zst``   sparse LiDAR depth: zstd of ``uint32[P]`` flat-index deltas then
                               ``uint16[P]`` values (metres x 256), little-endian (``encode_depth``)
``<key>.f{g}.{n}.prior.zst``   relative inverse depth prior: zstd of the low bytes then the high
                               bytes of ``uint16[H*W]`` ([0, 1] x 65535, row-major)
``<key>.f{g}.{n}.sky.zst``     sky mask: zstd of ``np.packbits`` (row-major, MSB first), 1 = sky
``<key>.{n}.occ.zst``          self-occlusion mask, the same layout, 1 = ego body (invalid)
``<key>.f{g}.{n}.dense.zst``   exact dense depth (the synthetic world's, for evaluation only; no real
                               dataset has it): zstd of the low then the high bytes of ``uint16[H*W]``
                               (metres x 256 as the LiDAR depth, 0 = sky or beyond 255.99 m)

All members but the JSONs and the images are optional; a member set is
all-or-nothing per kind (every frame/camera or none).

Why these encodings (measured, docs/benchmarks.md "Data benchmark"): schema 1 stored depth, prior
and masks as PNGs, whose decoding cost more than the JPEGs (a dense 16-bit
PNG for a LiDAR depth map that is ~1-5% points).  The values are the same
ones: depth is still metres x 256 in uint16 (1/256 m steps up to 255.99 m),
the prior still [0, 1] x 65535 in uint16, so decoding a schema-2 member gives
exactly what the schema-1 PNG gave.  zstd (RFC 8878) is decompressed by any
zstd library; splitting the prior into byte planes lets it compress the
smooth high bytes.  The CRC-32s are checked before any member is decoded: a
flipped byte anywhere in a sample (a JPEG decodes to a *different* image
without an error) makes it a ``ShardChecksumError``, never silent wrong data.
"""
from __future__ import annotations

import json
import math
import re
import zlib
import dataclasses
from dataclasses import dataclass, field

import cv2
import numpy as np

try:  # the standard library from Python 3.14 on; the same API as the pinned backport before
    from compression import zstd
except ImportError:  # pragma: no cover - depends on the interpreter
    from backports import zstd

SCHEMA_VERSION = 2
G = 2
N = 6
DEPTH_SCALE = 256.0  # stored depth = round(metres * 256) in uint16
DEPTH_MAX_STORABLE = 65535 / DEPTH_SCALE  # 255.99 m
PRIOR_SCALE = 65535.0
JPEG_QUALITY = 95
ZSTD_LEVEL = 3  # zstd's default; decompression speed barely depends on it
CHECKSUM_MEMBER = "crc.json"

CAMERA_RINGS: dict[str, tuple[str, ...]] = {
    "nuscenes": ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"),
    "ddad": ("CAMERA_01", "CAMERA_06", "CAMERA_08", "CAMERA_09", "CAMERA_07", "CAMERA_05"),
    "synthetic": ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"),
}

OPTIONAL_KINDS = ("depth", "prior", "sky", "occ", "dense")
_KEY_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


class ShardSchemaError(ValueError):
    """A sample breaks the shard contract.  ``key`` and ``member`` name where."""

    def __init__(self, key: str, member: str, message: str):
        self.key = key
        self.member = member
        super().__init__(f"sample {key!r}, member {member!r}: {message}")


class ShardChecksumError(ShardSchemaError):
    """A member's bytes are not the bytes written at build time (storage or transfer corruption)."""


def image_member(g: int, n: int) -> str:
    return f"f{g}.{n}.jpg"


def depth_member(g: int, n: int) -> str:
    return f"f{g}.{n}.depth.zst"


def prior_member(g: int, n: int) -> str:
    return f"f{g}.{n}.prior.zst"


def sky_member(g: int, n: int) -> str:
    return f"f{g}.{n}.sky.zst"


def occ_member(n: int) -> str:
    return f"{n}.occ.zst"


def dense_member(g: int, n: int) -> str:
    return f"f{g}.{n}.dense.zst"


def make_key(dataset: str, scene: str, timestamp: int | str) -> str:
    """``<dataset>-<scene>-<tgt timestamp>`` with anything but [A-Za-z0-9_-] replaced by '_'.

    WebDataset splits keys at the first dot, so no dots survive.
    """
    clean = lambda s: re.sub(r"[^A-Za-z0-9_\-]", "_", str(s))  # noqa: E731
    return f"{clean(dataset)}-{clean(scene)}-{clean(timestamp)}"


@dataclass
class FramePair:
    """One training sample, in numpy, at training resolution.

    images       uint8   [G,N,H,W,3] RGB
    K            float64 [G,N,3,3]   pixels, adjusted for crop and resize
    E            float64 [N,4,4]     T_ego_cam (camera -> ego), metres
    T_world_ego  float64 [G,4,4]     ego -> world per frame, metres
    depth        float32 [G,N,H,W]   metres along z, 0 = none  (optional)
    prior        float32 [G,N,H,W]   relative inverse depth in [0,1] (optional)
    sky          bool    [G,N,H,W]   True = sky (optional)
    occ          bool    [N,H,W]     True = ego-vehicle body (optional)
    dense        float32 [G,N,H,W]   exact dense depth, metres along z, 0 = none/sky (optional; the
                                     synthetic world's, for evaluation: training never reads it)
    """

    key: str
    dataset: str
    scene: str
    timestamps: tuple[int, int]  # microseconds (or frame index for synthetic), (target, source)
    cameras: tuple[str, ...]
    images: np.ndarray
    K: np.ndarray
    E: np.ndarray
    T_world_ego: np.ndarray
    depth_range: tuple[float, float] = (0.1, 80.0)
    depth: np.ndarray | None = None
    prior: np.ndarray | None = None
    sky: np.ndarray | None = None
    occ: np.ndarray | None = None
    dense: np.ndarray | None = None
    extra: dict = field(default_factory=dict)  # free-form, JSON-serialisable (e.g. source tokens)

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return int(self.images.shape[2]), int(self.images.shape[3])

    def meta_json(self) -> dict:
        h, w = self.image_size
        return {
            "schema_version": SCHEMA_VERSION,
            "key": self.key,
            "dataset": self.dataset,
            "scene": self.scene,
            "timestamps": [int(t) for t in self.timestamps],
            "cameras": list(self.cameras),
            "image_size": [h, w],
            "K": np.asarray(self.K, dtype=np.float64).tolist(),
            "E": np.asarray(self.E, dtype=np.float64).tolist(),
            "T_world_ego": np.asarray(self.T_world_ego, dtype=np.float64).tolist(),
            "depth_range": [float(self.depth_range[0]), float(self.depth_range[1])],
            "members": [k for k in OPTIONAL_KINDS if getattr(self, k) is not None],
            "extra": self.extra,
        }


# ----------------------------------------------------------------------------- ring order


def optical_axis_yaw(E: np.ndarray) -> np.ndarray:
    """Yaw (radians, CCW from ego +x, seen from above) of each camera's optical axis.  E [N,4,4] -> [N]."""
    z_axis = np.asarray(E)[:, :3, 2]  # camera +z expressed in ego
    return np.arctan2(z_axis[:, 1], z_axis[:, 0])


def check_ring(E: np.ndarray, key: str = "?", member: str = "json:E") -> None:
    """Raise ShardSchemaError unless the cameras form a clockwise ring seen from above.

    Clockwise from above = yaw strictly decreasing around the ring: walking from
    camera n to n+1 (mod N) turns right, and the turns add up to exactly one
    full circle.
    """
    yaw = optical_axis_yaw(E)
    steps = [(yaw[(i + 1) % len(yaw)] - yaw[i] + math.pi) % (2 * math.pi) - math.pi for i in range(len(yaw))]
    if any(s >= 0 for s in steps) or not math.isclose(sum(steps), -2 * math.pi, abs_tol=1e-3):
        deg = ", ".join(f"{math.degrees(y):.1f}" for y in yaw)
        raise ShardSchemaError(
            key, member, f"cameras do not form a clockwise ring seen from above (optical-axis yaw in degrees: {deg}); "
            "expected front, front-right, back-right, back, back-left, front-left"
        )


# ----------------------------------------------------------------------------- encode / decode


def encode_depth(depth: np.ndarray) -> np.ndarray:
    """metres float [H,W] -> uint16 (metres*256, rounded, 0 = none; beyond 255.99 m -> 0)."""
    d = np.where(np.isfinite(depth) & (depth > 0) & (depth <= DEPTH_MAX_STORABLE), depth, 0.0)
    return np.round(d * DEPTH_SCALE).astype(np.uint16)


def encode_prior(prior: np.ndarray) -> np.ndarray:
    """relative inverse depth float [H,W] in [0, 1] -> uint16 (x 65535, rounded, clipped to [0, 1])."""
    return np.round(np.clip(prior, 0.0, 1.0) * PRIOR_SCALE).astype(np.uint16)


def _zstd(data: bytes) -> bytes:
    return zstd.compress(data, level=ZSTD_LEVEL)


def pack_depth(q: np.ndarray) -> bytes:
    """uint16 [H,W] (metres x 256, 0 = none) -> the depth member's bytes.

    zstd of ``uint32[P]`` deltas of the row-major flat indices of the P non-zero
    pixels (the first delta is the first index), then their ``uint16[P]``
    values, little-endian.  LiDAR hits are a few percent of the pixels, so this
    is a fraction of a dense map's bytes and scatters back in microseconds.
    """
    flat = np.ascontiguousarray(q, dtype=np.uint16).reshape(-1)
    idx = np.flatnonzero(flat)
    deltas = np.diff(idx, prepend=0).astype("<u4")
    return _zstd(deltas.tobytes() + flat[idx].astype("<u2").tobytes())


def pack_prior(q: np.ndarray) -> bytes:
    """uint16 [H,W] ([0, 1] x 65535) -> the prior member's bytes: zstd of the H*W low bytes, then the high bytes."""
    planes = np.ascontiguousarray(q, dtype="<u2").reshape(-1).view(np.uint8).reshape(-1, 2).T
    return _zstd(np.ascontiguousarray(planes).tobytes())


def pack_mask(mask: np.ndarray) -> bytes:
    """bool [H,W] -> the mask member's bytes: zstd of ``np.packbits`` (row-major, MSB first)."""
    return _zstd(np.packbits(np.asarray(mask, dtype=bool).reshape(-1)).tobytes())


def member_checksums(members: dict) -> dict[str, int]:
    """CRC-32 of every member's bytes (``__``-prefixed entries and the checksum member itself excluded)."""
    return {m: zlib.crc32(b) for m, b in members.items() if not m.startswith("__") and m != CHECKSUM_MEMBER}


def add_checksums(members: dict) -> dict:
    """Add (or replace) the checksum member of an encoded sample, in place; returns ``members``.

    ``encode_sample`` does this last.  Anything that edits an encoded sample on
    purpose (a test planting a schema error, a migration) must call it again,
    or the edit is reported as corruption.
    """
    members[CHECKSUM_MEMBER] = json.dumps(member_checksums(members), sort_keys=True).encode()
    return members


def encode_sample(s: FramePair) -> dict[str, bytes]:
    """FramePair -> {member: bytes} with ``__key__``; validates first, adds the checksum member last."""
    validate(s)
    out: dict[str, bytes] = {"__key__": s.key, "json": json.dumps(s.meta_json(), sort_keys=True).encode()}
    for g in range(G):
        for n in range(N):
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(s.images[g, n], cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if not ok:
                raise ShardSchemaError(s.key, image_member(g, n), "JPEG encoding failed")
            out[image_member(g, n)] = buf.tobytes()
            if s.depth is not None:
                out[depth_member(g, n)] = pack_depth(encode_depth(s.depth[g, n]))
            if s.prior is not None:
                out[prior_member(g, n)] = pack_prior(encode_prior(s.prior[g, n]))
            if s.sky is not None:
                out[sky_member(g, n)] = pack_mask(s.sky[g, n])
            if s.dense is not None:  # dense: the prior's byte-plane layout, of the depth's codes
                out[dense_member(g, n)] = pack_prior(encode_depth(s.dense[g, n]))
    if s.occ is not None:
        for n in range(N):
            out[occ_member(n)] = pack_mask(s.occ[n])
    return add_checksums(out)


def verify_checksums(raw: dict) -> set[str]:
    """Raise ``ShardChecksumError`` (naming key and member) unless every member the checksum member lists
    has the CRC-32 recorded at build time.  Returns the members it lists."""
    key = raw.get("__key__", "?")
    if CHECKSUM_MEMBER not in raw:
        raise ShardSchemaError(key, CHECKSUM_MEMBER, "member missing")
    try:
        sums = json.loads(raw[CHECKSUM_MEMBER])
    except (ValueError, UnicodeDecodeError):
        sums = None
    if not isinstance(sums, dict) or not all(isinstance(v, int) and not isinstance(v, bool) for v in sums.values()):
        raise ShardChecksumError(key, CHECKSUM_MEMBER, "not a JSON object of CRC-32 integers: the checksum "
                                 "member itself is damaged")
    for member, crc in sums.items():
        if member not in raw:
            raise ShardSchemaError(key, member, "member missing")
        got = zlib.crc32(raw[member])
        if got != crc:
            raise ShardChecksumError(key, member, f"CRC-32 {got:08x} is not the {crc:08x} recorded at build time: "
                                     "the member's bytes are damaged")
    return set(sums)


def _member(raw: dict, key: str, member: str) -> bytes:
    try:
        return raw[member]
    except KeyError:
        raise ShardSchemaError(key, member, "member missing") from None


def _unzstd(raw: dict, key: str, member: str, size: int | None = None) -> bytes:
    """The decompressed bytes of a zstd member (exactly ``size`` of them when given)."""
    try:
        data = zstd.decompress(_member(raw, key, member))
    except zstd.ZstdError as e:
        raise ShardSchemaError(key, member, f"not a zstd frame ({e})") from None
    if size is not None and len(data) != size:
        raise ShardSchemaError(key, member, f"{len(data)} bytes after decompression, expected {size} "
                               "(size differs from the image size)")
    return data


def unpack_depth_into(data: bytes, out: np.ndarray, key: str = "?", member: str = "depth") -> None:
    """Decompressed depth member -> ``out`` [H,W], written in place: float32 metres (0 = none), or, for a
    uint16/int16 ``out``, the stored codes (metres x 256; int16 holds the uint16 bit pattern).

    float32 is bit-identical to schema 1's ``png.astype(np.float32) / 256`` (a uint16 over 256 in float32).
    """
    h, w = out.shape
    if len(data) % 6:
        raise ShardSchemaError(key, member, f"{len(data)} bytes are not whole (uint32 delta, uint16 value) points")
    p = len(data) // 6
    deltas = np.frombuffer(data, "<u4", p)
    values = np.frombuffer(data, "<u2", p, offset=4 * p)
    idx = np.cumsum(deltas, dtype=np.int64)
    if p and (idx[-1] >= h * w or (deltas[1:] == 0).any() or not values.all()):
        raise ShardSchemaError(key, member, f"points are not strictly increasing pixel indices inside the "
                               f"{h}x{w} image with non-zero values")
    out.fill(0)
    if out.dtype == np.float32:
        out.reshape(-1)[idx] = np.divide(values, np.float32(DEPTH_SCALE), dtype=np.float32)
    else:
        out.view(np.uint16).reshape(-1)[idx] = values


def unpack_dense_into(data: bytes, out: np.ndarray) -> None:
    """Decompressed dense-depth member (2*H*W bytes) -> ``out`` [H,W], written in place: float32 metres
    (0 = none), or, for a uint16/int16 ``out``, the stored codes (metres x 256)."""
    h, w = out.shape
    planes = np.frombuffer(data, np.uint8).reshape(2, h, w)
    q = cv2.merge([planes[0], planes[1]]).view("<u2")[..., 0]
    if out.dtype == np.float32:
        np.divide(q, np.float32(DEPTH_SCALE), out=out, dtype=np.float32)
    else:
        np.copyto(out.view(np.uint16), q)


def unpack_prior_into(data: bytes, out: np.ndarray) -> None:
    """Decompressed prior member (2*H*W bytes) -> ``out`` [H,W], written in place: float32 in [0, 1], or,
    for a uint16/int16 ``out``, the stored codes (x 65535; int16 holds the uint16 bit pattern).

    float32 is bit-identical to schema 1's ``png.astype(np.float32) / 65535``.
    """
    h, w = out.shape
    planes = np.frombuffer(data, np.uint8).reshape(2, h, w)
    q = cv2.merge([planes[0], planes[1]]).view("<u2")[..., 0]  # interleave low/high bytes: uint16 [H,W]
    if out.dtype == np.float32:
        np.divide(q, np.float32(PRIOR_SCALE), out=out, dtype=np.float32)
    else:
        np.copyto(out.view(np.uint16), q)


def mask_bytes(h: int, w: int) -> int:
    """Bytes of a packed-bit mask of H x W pixels."""
    return -(-h * w // 8)


def unpack_mask_into(data: bytes, out: np.ndarray) -> None:
    """Decompressed mask member (``mask_bytes(H, W)`` bytes) -> ``out``, written in place: bool [H,W], or,
    for a 1-D uint8 ``out`` of that many bytes, the packed bits as stored (row-major, MSB first)."""
    if out.dtype == np.uint8 and out.ndim == 1:
        np.copyto(out, np.frombuffer(data, np.uint8))
        return
    h, w = out.shape
    bits = np.unpackbits(np.frombuffer(data, np.uint8), count=h * w)
    np.copyto(out, bits.view(bool).reshape(h, w))


def _decode_bgr(buf: bytes, key: str, member: str) -> np.ndarray:
    """JPEG bytes -> uint8 [H,W,3] BGR (OpenCV's order)."""
    arr = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
    if arr is None:
        raise ShardSchemaError(key, member, "JPEG does not decode")
    return arr


def decode_image(buf: bytes, key: str, member: str) -> np.ndarray:
    """JPEG bytes -> uint8 [H,W,3] RGB."""
    return cv2.cvtColor(_decode_bgr(buf, key, member), cv2.COLOR_BGR2RGB)


def _decode_images_into(raw: dict, key: str, out: np.ndarray) -> None:
    """The G x N JPEGs -> ``out`` uint8 [G,N,H,W,3] RGB, each converted straight into its slot."""
    shapes = []
    for g in range(G):
        for n in range(N):
            m = image_member(g, n)
            bgr = _decode_bgr(_member(raw, key, m), key, m)
            shapes.append(bgr.shape)
            if bgr.shape == out.shape[2:]:
                cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out[g, n])
    if len(set(shapes)) != 1:
        raise ShardSchemaError(key, image_member(0, 0), f"images differ in shape: {sorted(set(shapes))}")
    if shapes[0] != out.shape[2:]:
        raise ShardSchemaError(key, "json:image_size", f"{list(out.shape[2:4])} but images are "
                               f"{shapes[0][0]}x{shapes[0][1]}")


def sample_members(kinds) -> list[str]:
    """Every member a sample with the optional ``kinds`` (e.g. ["depth", "sky"]) has, the checksum member last."""
    out = ["json"] + [image_member(g, n) for g in range(G) for n in range(N)]
    per_frame = {"depth": depth_member, "prior": prior_member, "sky": sky_member, "dense": dense_member}
    for kind in OPTIONAL_KINDS:
        if kind not in kinds:
            continue
        if kind == "occ":
            out += [occ_member(n) for n in range(N)]
        else:
            out += [per_frame[kind](g, n) for g in range(G) for n in range(N)]
    return out + [CHECKSUM_MEMBER]


@dataclass(frozen=True)
class SampleHeader:
    """A sample whose checksums and metadata passed (``decode_header``); no pixel decoded yet.

    ``pair`` is the metadata as a FramePair whose pixel arrays are not there
    (``images`` a read-only zero-stride stand-in of the right shape, the
    optional kinds None); ``kinds`` the optional kinds the sample has.
    """

    key: str
    pair: FramePair
    kinds: frozenset

    @property
    def image_size(self) -> tuple[int, int]:
        return self.pair.image_size


def decode_header(raw: dict) -> SampleHeader:
    """{member: bytes} (as WebDataset yields it, ``__key__`` included) -> its checked ``SampleHeader``.

    First the CRC-32 of every member against the checksum member (a damaged
    member raises ``ShardChecksumError`` before anything is parsed), then the
    JSON: every field present and the metadata valid (``validate`` without the
    pixel arrays).  Nothing is ever unpickled.
    """
    key = raw.get("__key__", "?")
    if CHECKSUM_MEMBER not in raw:  # schema 1 had no checksums: say which version it is, if it says
        try:
            version = json.loads(raw["json"]).get("schema_version")
        except Exception:
            version = None
        if version is not None and version != SCHEMA_VERSION:
            raise ShardSchemaError(key, "json:schema_version", f"{version} != supported {SCHEMA_VERSION} "
                                   "(shards of an older schema must be rebuilt with jobs/build_shards.py)")
    listed = verify_checksums(raw)
    if "json" not in raw:
        raise ShardSchemaError(key, "json", "member missing")
    try:
        meta = json.loads(raw["json"])
    except (ValueError, UnicodeDecodeError) as e:
        raise ShardSchemaError(key, "json", f"not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ShardSchemaError(key, "json", "top level must be an object")
    if "schema_version" in meta and meta["schema_version"] != SCHEMA_VERSION:
        raise ShardSchemaError(key, "json:schema_version", f"{meta['schema_version']} != supported {SCHEMA_VERSION}")
    for field_name in ("schema_version", "dataset", "scene", "timestamps", "cameras", "image_size", "K", "E",
                       "T_world_ego", "depth_range"):
        if field_name not in meta:
            raise ShardSchemaError(key, f"json:{field_name}", "field missing")
    kinds = frozenset(meta.get("members", []))
    for m in sample_members(kinds)[:-1]:  # every member read later must have been checked
        if m in raw and m not in listed:
            raise ShardChecksumError(key, m, f"not covered by {CHECKSUM_MEMBER}")
    size = meta["image_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise ShardSchemaError(key, "json:image_size", f"{size!r} is not [H, W] in pixels")
    stand_in = np.broadcast_to(np.zeros((), np.uint8), (G, N, size[0], size[1], 3))
    pair = FramePair(
        key=key, dataset=meta["dataset"], scene=meta["scene"], timestamps=tuple(meta["timestamps"]),
        cameras=tuple(meta["cameras"]), images=stand_in,
        K=np.asarray(meta["K"], dtype=np.float64), E=np.asarray(meta["E"], dtype=np.float64),
        T_world_ego=np.asarray(meta["T_world_ego"], dtype=np.float64), depth_range=tuple(meta["depth_range"]),
        extra=meta.get("extra", {}),
    )
    _validate(pair, check_values=False)
    return SampleHeader(key, pair, kinds)


@dataclass
class SampleSlots:
    """Where ``decode_pixels`` writes one sample (arrays the caller owns, e.g. views into a batch).

    images  uint8 [G,N,H,W,3] RGB
    depth   float32 [G,N,H,W] metres, or uint16/int16 [G,N,H,W] stored codes (metres x 256); None: skip
    prior   float32 [G,N,H,W] in [0, 1], or uint16/int16 codes (x 65535); None: skip
    sky     bool [G,N,H,W], or uint8 [G,N,mask_bytes(H, W)] packed bits as stored; None: skip
    occ     bool [N,H,W], or uint8 [N,mask_bytes(H, W)]; None: skip
    dense   float32 [G,N,H,W] metres, or uint16/int16 codes (metres x 256); None: skip
    """

    images: np.ndarray
    depth: np.ndarray | None = None
    prior: np.ndarray | None = None
    sky: np.ndarray | None = None
    occ: np.ndarray | None = None
    dense: np.ndarray | None = None


def decode_pixels(raw: dict, header: SampleHeader, slots: SampleSlots) -> None:
    """Decode the JPEGs and the optional members the sample has (and ``slots`` asks for) into ``slots``.

    The arrays decoded from uint16 members are valid by construction (a
    uint16 scaled by a positive constant is finite and >= 0), so no per-pixel
    validation is needed; sizes are checked against the JSON's image size.
    """
    key = header.key
    h, w = header.image_size
    _decode_images_into(raw, key, slots.images)
    nb = mask_bytes(h, w)
    for kind, member_fn, size, unpack in (
            ("depth", depth_member, None, lambda d, o, m: unpack_depth_into(d, o, key, m)),
            ("prior", prior_member, 2 * h * w, lambda d, o, m: unpack_prior_into(d, o)),
            ("sky", sky_member, nb, lambda d, o, m: unpack_mask_into(d, o)),
            ("dense", dense_member, 2 * h * w, lambda d, o, m: unpack_dense_into(d, o))):
        out = getattr(slots, kind)
        if kind in header.kinds and out is not None:
            for g in range(G):
                for n in range(N):
                    m = member_fn(g, n)
                    unpack(_unzstd(raw, key, m, size), out[g, n], m)
    if "occ" in header.kinds and slots.occ is not None:
        for n in range(N):
            unpack_mask_into(_unzstd(raw, key, occ_member(n), nb), slots.occ[n])


def decode_sample(raw: dict) -> FramePair:
    """{member: bytes} (as WebDataset yields it, ``__key__`` included) -> validated FramePair.

    ``decode_header`` (checksums first, then the metadata), then every member
    decoded by its own explicit decoder straight into the sample's arrays
    (``decode_pixels``): nothing is ever unpickled.
    """
    header = decode_header(raw)
    h, w = header.image_size
    k = header.kinds
    slots = SampleSlots(
        images=np.empty((G, N, h, w, 3), np.uint8),
        depth=np.empty((G, N, h, w), np.float32) if "depth" in k else None,
        prior=np.empty((G, N, h, w), np.float32) if "prior" in k else None,
        sky=np.empty((G, N, h, w), bool) if "sky" in k else None,
        occ=np.empty((N, h, w), bool) if "occ" in k else None,
        dense=np.empty((G, N, h, w), np.float32) if "dense" in k else None)
    decode_pixels(raw, header, slots)
    return dataclasses.replace(header.pair, images=slots.images, depth=slots.depth, prior=slots.prior,
                               sky=slots.sky, occ=slots.occ, dense=slots.dense)


# ----------------------------------------------------------------------------- validate


def _shape(key: str, member: str, arr, expected: tuple, dtype_kind: str | None = None,
           check_finite: bool = True) -> None:
    if arr is None:
        raise ShardSchemaError(key, member, "missing")
    arr = np.asarray(arr)
    if arr.shape != expected:
        raise ShardSchemaError(key, member, f"shape {arr.shape}, expected {expected}")
    if dtype_kind and arr.dtype.kind not in dtype_kind:
        raise ShardSchemaError(key, member, f"dtype {arr.dtype}, expected kind {dtype_kind!r}")
    if check_finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ShardSchemaError(key, member, "contains non-finite values")


def _rigid(key: str, member: str, T: np.ndarray) -> None:
    R = T[..., :3, :3]
    eye = np.broadcast_to(np.eye(3), R.shape)
    if not np.allclose(R @ np.swapaxes(R, -1, -2), eye, atol=1e-4) or not np.allclose(np.linalg.det(R), 1.0, atol=1e-4):
        raise ShardSchemaError(key, member, "rotation part is not a proper rotation")
    if not np.allclose(T[..., 3, :], [0, 0, 0, 1], atol=1e-9):
        raise ShardSchemaError(key, member, "last row is not [0, 0, 0, 1]")


def validate(s: FramePair) -> None:
    """Raise ShardSchemaError (naming key and member) unless ``s`` meets the contract."""
    _validate(s, check_values=True)


def _validate(s: FramePair, check_values: bool) -> None:
    """``validate``; ``check_values=False`` skips the per-pixel scans of depth and prior (finite, >= 0),
    which only ``decode_sample`` may do: its arrays are uint16 PNG values over a positive scale, so they
    hold by construction.  Shapes, dtypes and all metadata are checked either way."""
    key = s.key
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise ShardSchemaError(str(key), "__key__", "key must match [A-Za-z0-9_-]+ (no dots: WebDataset splits keys there)")
    if s.images is None or np.asarray(s.images).ndim != 5:
        raise ShardSchemaError(key, image_member(0, 0), f"images must be [G,N,H,W,3], got {getattr(s.images, 'shape', None)}")
    h, w = s.image_size
    _shape(key, image_member(0, 0), s.images, (G, N, h, w, 3), "u")
    if s.images.dtype != np.uint8:
        raise ShardSchemaError(key, image_member(0, 0), f"dtype {s.images.dtype}, expected uint8")
    if len(s.cameras) != N:
        raise ShardSchemaError(key, "json:cameras", f"{len(s.cameras)} cameras, expected {N}")
    expected_ring = CAMERA_RINGS.get(s.dataset)
    if expected_ring is not None and tuple(s.cameras) != expected_ring:
        raise ShardSchemaError(key, "json:cameras", f"{list(s.cameras)} is not the {s.dataset} ring {list(expected_ring)}")
    _shape(key, "json:K", s.K, (G, N, 3, 3), "f")
    K = np.asarray(s.K)
    if not (np.all(K[..., 0, 0] > 0) and np.all(K[..., 1, 1] > 0) and np.allclose(K[..., 2, :], [0, 0, 1])):
        raise ShardSchemaError(key, "json:K", "not a pinhole intrinsic matrix (fx, fy > 0, last row [0, 0, 1])")
    _shape(key, "json:E", s.E, (N, 4, 4), "f")
    _rigid(key, "json:E", np.asarray(s.E))
    _shape(key, "json:T_world_ego", s.T_world_ego, (G, 4, 4), "f")
    _rigid(key, "json:T_world_ego", np.asarray(s.T_world_ego))
    check_ring(np.asarray(s.E), key)
    lo, hi = s.depth_range
    if not (0 < lo < hi):
        raise ShardSchemaError(key, "json:depth_range", f"{s.depth_range} is not 0 < min < max")
    if s.depth is not None:
        _shape(key, depth_member(0, 0), s.depth, (G, N, h, w), "f", check_values)
        if check_values and np.any(np.asarray(s.depth) < 0):
            raise ShardSchemaError(key, depth_member(0, 0), "negative depth")
    if s.prior is not None:
        _shape(key, prior_member(0, 0), s.prior, (G, N, h, w), "f", check_values)
    if s.sky is not None:
        _shape(key, sky_member(0, 0), s.sky, (G, N, h, w), "b")
    if s.occ is not None:
        _shape(key, occ_member(0), s.occ, (N, h, w), "b")
    if s.dense is not None:
        _shape(key, dense_member(0, 0), s.dense, (G, N, h, w), "f", check_values)
        if check_values and np.any(np.asarray(s.dense) < 0):
            raise ShardSchemaError(key, dense_member(0, 0), "negative depth")
