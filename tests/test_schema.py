"""pipeline.schema: encode/decode round trip and validate naming the bad key and member.

Schema 2 stores depth, prior and masks in cheaper forms than schema 1's PNGs
(pipeline/schema.py); the references here are schema 1's dense PNGs made and
decoded by OpenCV, and the member layouts parsed with numpy and the zstd
library directly, not with the module's own unpackers.
"""
from __future__ import annotations

import copy
import json
import zlib

import cv2
import numpy as np
import pytest

from pipeline import schema
from pipeline.schema import ShardChecksumError, ShardSchemaError, add_checksums, zstd
from pipeline.sources.synthetic import SyntheticSpec


def schema1_png_decodes(pair) -> dict[str, np.ndarray]:
    """What schema 1 stored and decoded, made independently: dense PNGs through OpenCV.

    depth uint16 PNG metres x 256 -> / 256 in float32; prior uint16 PNG x 65535 -> / 65535;
    sky / occ uint8 PNG 255 = True -> > 127.
    """
    def png(arr):
        ok, buf = cv2.imencode(".png", arr)
        assert ok
        return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)

    d = np.where(np.isfinite(pair.depth) & (pair.depth > 0) & (pair.depth <= 65535 / 256), pair.depth, 0)
    depth = np.stack([[png(np.round(d[g, n] * 256).astype(np.uint16)).astype(np.float32) / np.float32(256)
                       for n in range(6)] for g in range(2)])
    prior = np.stack([[png(np.round(np.clip(pair.prior[g, n], 0, 1) * 65535).astype(np.uint16)).astype(np.float32)
                       / np.float32(65535) for n in range(6)] for g in range(2)])
    sky = np.stack([[png(pair.sky[g, n].astype(np.uint8) * 255) > 127 for n in range(6)] for g in range(2)])
    occ = np.stack([png(pair.occ[n].astype(np.uint8) * 255) > 127 for n in range(6)])
    return {"depth": depth, "prior": prior, "sky": sky, "occ": occ}


def resealed(raw: dict) -> dict:
    """A deliberately edited sample with its checksums recomputed, so the edit reaches validation."""
    return add_checksums(dict(raw))


@pytest.fixture(scope="module")
def pair(synthetic_world_small):
    p = synthetic_world_small.build(SyntheticSpec(1, 2))
    p = copy.deepcopy(p)
    h, w = p.image_size
    p.occ = np.zeros((6, h, w), bool)
    p.occ[3, -5:, 20:70] = True  # a trunk in the back camera
    return p


def test_round_trip_arrays_equal(pair):
    raw = schema.encode_sample(pair)
    back = schema.decode_sample(raw)
    assert back.key == pair.key and back.cameras == pair.cameras and back.timestamps == pair.timestamps
    np.testing.assert_array_equal(back.K, pair.K)
    np.testing.assert_array_equal(back.E, pair.E)
    np.testing.assert_array_equal(back.T_world_ego, pair.T_world_ego)
    assert back.depth_range == pair.depth_range
    # Depth: metres x 256 in uint16, so within half a step of 1/256 m (values over 255.99 m are dropped).
    storable = pair.depth <= schema.DEPTH_MAX_STORABLE
    assert np.count_nonzero(pair.depth) > 1000
    np.testing.assert_array_equal(back.depth > 0, (pair.depth > 0) & storable)
    assert np.abs(back.depth - np.where(storable, pair.depth, 0)).max() <= 0.5 / 256 + 1e-6
    assert np.abs(back.prior - pair.prior).max() <= 0.5 / 65535 + 1e-7
    np.testing.assert_array_equal(back.sky, pair.sky)
    np.testing.assert_array_equal(back.occ, pair.occ)
    # Images are JPEG (quality 95): close, not equal.  Compare with OpenCV's own codec.
    for g in range(2):
        for n in range(6):
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(pair.images[g, n], cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, schema.JPEG_QUALITY])
            ref = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(back.images[g, n], ref)
    assert np.abs(back.images.astype(int) - pair.images.astype(int)).mean() < 3.0


def test_new_members_decode_exactly_as_the_schema_1_dense_pngs(pair):
    """Every schema-2 member decodes bit-for-bit to what schema 1's dense PNG decoded to."""
    p = copy.deepcopy(pair)
    h, w = p.image_size
    # edges of the value ranges: the first and last pixel, the largest storable depth, one just beyond
    # (dropped), a camera without any LiDAR point; prior at exactly 0 and 1 and outside; a full mask
    p.depth[0, 0, 0, 0], p.depth[0, 0, -1, -1], p.depth[1, 2, 3, 4] = 0.5, 65535 / 256, 65535 / 256 + 0.01
    p.depth[1, 5] = 0.0
    p.prior[0, 1, 0, :3] = (0.0, 1.0, 1.5)
    p.sky[1, 3] = True
    old = schema1_png_decodes(p)
    back = schema.decode_sample(schema.encode_sample(p))
    for kind in ("depth", "prior", "sky", "occ"):
        got = getattr(back, kind)
        assert got.dtype == old[kind].dtype and got.shape == old[kind].shape, kind
        assert np.array_equal(got.view(np.uint8), old[kind].view(np.uint8)), kind  # bits, so -0.0 != 0.0
    assert np.count_nonzero(back.depth) > 1000 and back.depth[1, 5].max() == 0
    assert back.depth[0, 0, -1, -1] == np.float32(65535 / 256) and back.depth[1, 2, 3, 4] == 0


def test_member_layouts_as_documented(pair):
    """Parse each member with the zstd library and numpy alone, as the module docstring specifies them."""
    raw = schema.encode_sample(pair)
    h, w = pair.image_size
    g, n = 0, 3
    data = zstd.decompress(raw[schema.depth_member(g, n)])
    q = np.round(np.where(pair.depth[g, n] <= 65535 / 256, pair.depth[g, n], 0) * 256).astype(np.uint16).reshape(-1)
    idx = np.flatnonzero(q)
    assert len(data) == 6 * idx.size
    np.testing.assert_array_equal(np.frombuffer(data, "<u4", idx.size), np.diff(idx, prepend=0))
    np.testing.assert_array_equal(np.frombuffer(data, "<u2", idx.size, offset=4 * idx.size), q[idx])
    data = zstd.decompress(raw[schema.prior_member(g, n)])
    qp = np.round(np.clip(pair.prior[g, n], 0, 1) * 65535).astype(np.uint16).reshape(-1)
    np.testing.assert_array_equal(np.frombuffer(data, np.uint8)[: h * w], qp & 0xFF)  # low bytes first
    np.testing.assert_array_equal(np.frombuffer(data, np.uint8)[h * w:], qp >> 8)
    bits = np.unpackbits(np.frombuffer(zstd.decompress(raw[schema.sky_member(g, n)]), np.uint8))[: h * w]
    np.testing.assert_array_equal(bits.reshape(h, w).astype(bool), pair.sky[g, n])
    bits = np.unpackbits(np.frombuffer(zstd.decompress(raw[schema.occ_member(3)]), np.uint8))[: h * w]
    np.testing.assert_array_equal(bits.reshape(h, w).astype(bool), pair.occ[3])
    sums = json.loads(raw[schema.CHECKSUM_MEMBER])
    assert set(sums) == set(raw) - {"__key__", schema.CHECKSUM_MEMBER}
    assert all(sums[m] == zlib.crc32(raw[m]) for m in sums)
    assert sorted(raw) == sorted(["__key__"] + schema.sample_members(["depth", "prior", "sky", "occ"]))


@pytest.mark.parametrize("hw", [(5, 7), (1, 1), (3, 8)])
def test_mask_and_depth_packing_of_sizes_not_a_multiple_of_8(hw):
    rng = np.random.default_rng(sum(hw))
    m = rng.uniform(size=hw) < 0.5
    out = np.empty(hw, bool)
    schema.unpack_mask_into(zstd.decompress(schema.pack_mask(m)), out)
    np.testing.assert_array_equal(out, m)
    q = (rng.integers(1, 65536, size=hw) * (rng.uniform(size=hw) < 0.4)).astype(np.uint16)
    d = np.full(hw, -1.0, np.float32)
    schema.unpack_depth_into(zstd.decompress(schema.pack_depth(q)), d)
    np.testing.assert_array_equal(d, q.astype(np.float32) / np.float32(256))


@pytest.mark.parametrize("member", ["json", "f0.2.jpg", "f1.4.depth.zst", "f0.0.prior.zst", "f1.5.sky.zst",
                                    "3.occ.zst", "crc.json"])
def test_a_flipped_byte_in_any_member_is_a_checksum_error(pair, member):
    """Issue 13.6: a byte flipped inside a member (a JPEG then decodes to another image without an error)."""
    raw = schema.encode_sample(pair)
    buf = bytearray(raw[member])
    buf[len(buf) // 2] ^= 0x10
    raw[member] = bytes(buf)
    with pytest.raises(ShardChecksumError) as e:
        schema.decode_sample(raw)
    assert e.value.key == pair.key
    if member != "crc.json":  # a damaged checksum member is named, or the member whose sum it garbled
        assert e.value.member == member and "CRC-32" in str(e.value)


def test_an_unlisted_member_is_refused(pair):
    raw = schema.encode_sample(pair)
    sums = json.loads(raw[schema.CHECKSUM_MEMBER])
    del sums[schema.prior_member(1, 1)]
    raw[schema.CHECKSUM_MEMBER] = json.dumps(sums).encode()
    with pytest.raises(ShardChecksumError) as e:
        schema.decode_sample(raw)
    assert e.value.member == schema.prior_member(1, 1) and "not covered" in str(e.value)


def test_a_schema_1_sample_is_refused_naming_the_version(pair):
    raw = schema.encode_sample(pair)
    meta = json.loads(raw["json"])
    meta["schema_version"] = 1
    old = {k: v for k, v in raw.items() if k != schema.CHECKSUM_MEMBER}
    old["json"] = json.dumps(meta).encode()
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(old)
    assert e.value.member == "json:schema_version" and "1 != supported 2" in str(e.value)
    assert "rebuilt" in str(e.value)


def test_missing_member_is_named(pair):
    raw = schema.encode_sample(pair)
    del raw["f1.4.depth.zst"]
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(raw)
    assert e.value.key == pair.key and e.value.member == "f1.4.depth.zst"
    raw = schema.encode_sample(pair)
    del raw["f0.2.jpg"]
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(raw)
    assert e.value.member == "f0.2.jpg" and pair.key in str(e.value)


def test_wrong_shape_is_named(pair):
    bad = copy.deepcopy(pair)
    bad.K = bad.K[:, :, :2, :]
    with pytest.raises(ShardSchemaError) as e:
        schema.validate(bad)
    assert e.value.key == pair.key and e.value.member == "json:K"
    # A depth member made for a larger image inside an otherwise good sample (a point beyond H x W).
    raw = schema.encode_sample(pair)
    h, w = pair.image_size
    big = np.zeros((h + 1, w), np.uint16)
    big[h, 3] = 1000
    raw["f0.5.depth.zst"] = schema.pack_depth(big)
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed(raw))
    assert e.value.member == "f0.5.depth.zst" and f"{h}x{w}" in str(e.value)
    raw["f0.5.depth.zst"] = b"not zstd"
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed(raw))
    assert e.value.member == "f0.5.depth.zst" and "zstd" in str(e.value)
    bad = copy.deepcopy(pair)
    bad.sky = bad.sky[:, :5]
    with pytest.raises(ShardSchemaError) as e:
        schema.validate(bad)
    assert e.value.member == schema.sky_member(0, 0)


def test_anticlockwise_or_broken_rig_is_refused(pair):
    anticlockwise = copy.deepcopy(pair)
    anticlockwise.E = pair.E[[0, 5, 4, 3, 2, 1]]
    with pytest.raises(ShardSchemaError) as e:
        schema.validate(anticlockwise)
    assert e.value.key == pair.key and e.value.member == "json:E" and "clockwise" in str(e.value)
    swapped = copy.deepcopy(pair)
    swapped.E = pair.E[[0, 2, 1, 3, 4, 5]]
    with pytest.raises(ShardSchemaError, match="clockwise"):
        schema.validate(swapped)
    # The same refusal when the rig arrives through a shard's JSON.
    raw = schema.encode_sample(pair)
    meta = json.loads(raw["json"])
    meta["E"] = np.asarray(meta["E"])[[0, 5, 4, 3, 2, 1]].tolist()
    raw["json"] = json.dumps(meta).encode()
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed(raw))
    assert e.value.member == "json:E"


def test_json_problems_are_named(pair):
    raw = schema.encode_sample(pair)
    meta = json.loads(raw["json"])
    del meta["T_world_ego"]
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed({**raw, "json": json.dumps(meta).encode()}))
    assert e.value.member == "json:T_world_ego"
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed({**raw, "json": b"{not json"}))
    assert e.value.member == "json"
    meta = json.loads(raw["json"])
    meta["image_size"] = [1, 2]
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed({**raw, "json": json.dumps(meta).encode()}))
    assert e.value.member == "json:image_size"


def test_keys_have_no_dots(pair):
    assert schema.make_key("nuscenes", "scene-0061.v2", 1532402927647951) == "nuscenes-scene-0061_v2-1532402927647951"
    bad = copy.deepcopy(pair)
    bad.key = "synthetic-a.b-0"
    with pytest.raises(ShardSchemaError) as e:
        schema.validate(bad)
    assert e.value.member == "__key__"


def test_decoded_arrays_are_the_member_decodes_bit_for_bit(pair):
    """decode_sample writes each member into its slot: the same values as decoding each member alone."""
    raw = schema.encode_sample(pair)
    back = schema.decode_sample(raw)
    h, w = pair.image_size

    def u16(member):
        return np.frombuffer(zstd.decompress(raw[member]), np.uint8).reshape(2, h, w).astype(np.uint16)

    def mask(member):
        return np.unpackbits(np.frombuffer(zstd.decompress(raw[member]), np.uint8))[: h * w].reshape(h, w) == 1

    def depth(member):
        data = zstd.decompress(raw[member])
        k = len(data) // 6
        d = np.zeros(h * w, np.uint16)
        d[np.cumsum(np.frombuffer(data, "<u4", k))] = np.frombuffer(data, "<u2", k, offset=4 * k)
        return d.reshape(h, w)

    assert back.images.dtype == np.uint8 and back.images.flags.c_contiguous and back.images.shape == (2, 6, h, w, 3)
    for arr, dt in ((back.depth, np.float32), (back.prior, np.float32), (back.sky, bool), (back.occ, bool)):
        assert arr.dtype == dt and arr.flags.c_contiguous
    for g in range(2):
        for n in range(6):
            bgr = cv2.imdecode(np.frombuffer(raw[schema.image_member(g, n)], np.uint8), cv2.IMREAD_COLOR)
            np.testing.assert_array_equal(back.images[g, n], bgr[..., ::-1])
            d = depth(schema.depth_member(g, n))
            assert np.array_equal(back.depth[g, n].view(np.uint32), (d.astype(np.float32) / 256.0).view(np.uint32))
            lo, hi = u16(schema.prior_member(g, n))
            p = lo | (hi << 8)
            assert np.array_equal(back.prior[g, n].view(np.uint32), (p.astype(np.float32) / 65535.0).view(np.uint32))
            np.testing.assert_array_equal(back.sky[g, n], mask(schema.sky_member(g, n)))
    for n in range(6):
        np.testing.assert_array_equal(back.occ[n], mask(schema.occ_member(n)))


def test_images_of_different_sizes_are_named(pair):
    raw = schema.encode_sample(pair)
    h, w = pair.image_size
    raw[schema.image_member(1, 2)] = cv2.imencode(".jpg", np.zeros((h, w + 8, 3), np.uint8))[1].tobytes()
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed(raw))
    assert e.value.member == schema.image_member(0, 0) and "differ in shape" in str(e.value)
    assert str((h, w + 8, 3)) in str(e.value)
    raw[schema.image_member(1, 2)] = b"not a jpeg"
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed(raw))
    assert e.value.member == schema.image_member(1, 2) and "does not decode" in str(e.value)
    raw = schema.encode_sample(pair)
    raw[schema.occ_member(4)] = schema.pack_mask(np.zeros((h - 1, w), bool))
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(resealed(raw))
    assert e.value.member == schema.occ_member(4) and "size" in str(e.value)


def test_validate_still_scans_depth_and_prior_values(pair):
    """decode_sample skips the per-pixel scans (its arrays cannot fail them); validate itself does not."""
    for kind, value, message in (("depth", -1.0, "negative"), ("depth", np.nan, "non-finite"),
                                 ("prior", np.inf, "non-finite")):
        bad = copy.deepcopy(pair)
        getattr(bad, kind)[1, 3, 2, 5] = value
        with pytest.raises(ShardSchemaError, match=message) as e:
            schema.validate(bad)
        assert e.value.member == getattr(schema, f"{kind}_member")(0, 0)
