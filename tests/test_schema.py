"""pipeline.schema: encode/decode round trip and validate naming the bad key and member."""
from __future__ import annotations

import copy
import json

import cv2
import numpy as np
import pytest

from pipeline import schema
from pipeline.schema import ShardSchemaError
from pipeline.sources.synthetic import SyntheticSpec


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


def test_depth_png_is_uint16_metres_times_256(pair):
    raw = schema.encode_sample(pair)
    png = cv2.imdecode(np.frombuffer(raw[schema.depth_member(0, 3)], np.uint8), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    d = pair.depth[0, 3]
    sel = (d > 0) & (d < 255)
    np.testing.assert_array_equal(png[sel], np.round(d[sel] * 256).astype(np.uint16))


def test_missing_member_is_named(pair):
    raw = schema.encode_sample(pair)
    del raw["f1.4.depth.png"]
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(raw)
    assert e.value.key == pair.key and e.value.member == "f1.4.depth.png"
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
    # A depth PNG of the wrong size inside an otherwise good sample.
    raw = schema.encode_sample(pair)
    raw["f0.5.depth.png"] = cv2.imencode(".png", np.zeros((10, 12), np.uint16))[1].tobytes()
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(raw)
    assert e.value.member == "f0.5.depth.png" and "size" in str(e.value)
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
        schema.decode_sample(raw)
    assert e.value.member == "json:E"


def test_json_problems_are_named(pair):
    raw = schema.encode_sample(pair)
    meta = json.loads(raw["json"])
    del meta["T_world_ego"]
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample({**raw, "json": json.dumps(meta).encode()})
    assert e.value.member == "json:T_world_ego"
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample({**raw, "json": b"{not json"})
    assert e.value.member == "json"
    meta = json.loads(raw["json"])
    meta["image_size"] = [1, 2]
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample({**raw, "json": json.dumps(meta).encode()})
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

    def png(member):
        return cv2.imdecode(np.frombuffer(raw[member], np.uint8), cv2.IMREAD_UNCHANGED)

    assert back.images.dtype == np.uint8 and back.images.flags.c_contiguous and back.images.shape == (2, 6, h, w, 3)
    for arr, dt in ((back.depth, np.float32), (back.prior, np.float32), (back.sky, bool), (back.occ, bool)):
        assert arr.dtype == dt and arr.flags.c_contiguous
    for g in range(2):
        for n in range(6):
            bgr = cv2.imdecode(np.frombuffer(raw[schema.image_member(g, n)], np.uint8), cv2.IMREAD_COLOR)
            np.testing.assert_array_equal(back.images[g, n], bgr[..., ::-1])
            d = png(schema.depth_member(g, n))
            assert np.array_equal(back.depth[g, n].view(np.uint32), (d.astype(np.float32) / 256.0).view(np.uint32))
            p = png(schema.prior_member(g, n))
            assert np.array_equal(back.prior[g, n].view(np.uint32), (p.astype(np.float32) / 65535.0).view(np.uint32))
            np.testing.assert_array_equal(back.sky[g, n], png(schema.sky_member(g, n)) == 255)
    for n in range(6):
        np.testing.assert_array_equal(back.occ[n], png(schema.occ_member(n)) == 255)


def test_images_of_different_sizes_are_named(pair):
    raw = schema.encode_sample(pair)
    h, w = pair.image_size
    raw[schema.image_member(1, 2)] = cv2.imencode(".jpg", np.zeros((h, w + 8, 3), np.uint8))[1].tobytes()
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(raw)
    assert e.value.member == schema.image_member(0, 0) and "differ in shape" in str(e.value)
    assert str((h, w + 8, 3)) in str(e.value)
    raw[schema.image_member(1, 2)] = b"not a jpeg"
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(raw)
    assert e.value.member == schema.image_member(1, 2) and "does not decode" in str(e.value)
    raw = schema.encode_sample(pair)
    raw[schema.occ_member(4)] = cv2.imencode(".png", np.zeros((h - 1, w), np.uint8))[1].tobytes()
    with pytest.raises(ShardSchemaError) as e:
        schema.decode_sample(raw)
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
