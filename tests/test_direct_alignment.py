"""Direct alignment of the rig's ego motion (``semismd.direct_alignment``, ``model.pose_refine='direct'``).

The truth is the synthetic world's: each pair's motion ``inv(T_world_ego(source)) @ T_world_ego(target)``
straight from the scene trajectories (numpy), and its exact rendered depth.  What these catch:
a sign or a swapped term in the Gauss-Newton Jacobian (the translation's, the rotation's, the
ego-to-camera lever arm), a frame order swapped (target and source), intrinsics not scaled with the
pyramid, the multi-start selection inverted, a depth that does not reach the alignment, and, in the
model, a refined motion that escapes the bounds, loses the pose net's gradient, or turns non-finite.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from pipeline.loader import collate
from pipeline.sources.synthetic import SyntheticWorld
from semismd.direct_alignment import _eroded, align_ego_motion, ego_to_camera_jacobian
from semismd.model import ModelConfig, SemiSMD

H, W = 64, 96
SCENES, FRAMES, SEED = 4, 8, 1  # the learning benchmark's 32 validation pairs


@pytest.fixture(scope="module")
def pairs():
    world = SyntheticWorld(SCENES, FRAMES, H, W, seed=SEED, split="val", dense_depth=True)
    specs = world.specs()
    truth = []
    for spec in specs:
        sc = world.scene(spec.scene)
        T_tgt = sc.T_world_ego(float(spec.frame))
        T_src = sc.T_world_ego(float(world.source_frame(spec.frame)))
        truth.append(np.linalg.inv(T_src) @ T_tgt)
    b = collate([world.build(s) for s in specs])
    dense = b["dense"][:, 0, :, 0].double()
    b["exact"] = torch.where(dense > 0, dense, torch.full_like(dense, 80.0))
    return b, np.array(truth)


def _starts(B: int, xs=(0.0, 1.0, -1.0)) -> list[torch.Tensor]:
    out = []
    for x in xs:
        T = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
        T[:, 0, 3] = x
        out.append(T)
    return out


def _align(b, depth, xs=(0.0, 1.0, -1.0), target=0, source=1, iters=5, batch_pixels=1 << 18):
    T, r = align_ego_motion(b["images"][:, target], b["images"][:, source], depth, b["K"][:, target],
                            b["K"][:, source], b["E"], _starts(depth.shape[0], xs), iters=iters,
                            batch_pixels=batch_pixels)
    return T.numpy(), r


def test_ego_to_camera_jacobian_is_the_first_order_conjugation():
    """(w_c, t_c) of E^-1 exp(delta) E for a small ego motion delta, computed with scipy's rotations,
    against J delta: catches the lever arm's sign (t_c = R^T (t + w x p)) and a transposed rotation."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        E = np.eye(4)
        E[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        E[:3, 3] = rng.normal(size=3) * 2.0
        delta = rng.normal(size=6) * 1e-6
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec(delta[:3]).as_matrix()
        D[:3, 3] = delta[3:]
        C = np.linalg.inv(E) @ D @ E
        expected = np.concatenate([Rotation.from_matrix(C[:3, :3]).as_rotvec(), C[:3, 3]])
        got = ego_to_camera_jacobian(torch.from_numpy(E)).numpy() @ delta
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-11)


def test_exact_depth_recovers_the_worlds_motion(pairs):
    """Measured on these 32 held-out pairs: 1.4 cm/frame mean, 4.3 worst; always predicting their mean
    motion scores 46 cm.  The bound is the issue's goal (5 cm mean), and no pair may be off by more
    than 15 cm (one wrong local minimum is ~100 cm off)."""
    b, truth = pairs
    T, _ = _align(b, b["exact"])
    err = 100 * np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=1)
    mean_cm = 100 * np.linalg.norm(truth[:, :3, 3] - truth[:, :3, 3].mean(0), axis=1).mean()
    assert mean_cm > 30.0  # the motions differ: a constant cannot pass the bounds below
    assert err.mean() < 5.0 and err.max() < 15.0, (err.mean(), err.max())
    rot = np.degrees(np.linalg.norm(Rotation.from_matrix(T[:, :3, :3] @ truth[:, :3, :3].transpose(0, 2, 1)).as_rotvec(), axis=1))
    assert rot.mean() < 0.1, rot.mean()  # measured 0.01 deg; predicting no rotation scores ~0.2


def test_exact_depth_converges_in_two_steps_a_level(pairs):
    """With exact data the truth is a fixed point of any descent direction, so a wrong term in the
    Jacobian (the projection's z-derivative with its sign flipped) still ends near it after 5 steps
    (2.1 cm) but converges more slowly: after 2 steps a level it scores 3.3 cm where the right
    Jacobian scores 1.6 (measured on these pairs)."""
    b, truth = pairs
    T, _ = _align(b, b["exact"], iters=2)
    err = 100 * np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert err.mean() < 2.5, err.mean()


@pytest.mark.parametrize("batch_pixels", [1, 1 << 30], ids=["one_start_at_a_time", "starts_batched"])
def test_the_starts_matter_and_the_lowest_residual_wins(pairs, batch_pixels):
    """From no motion alone some fast or backward pairs end in a wrong minimum (measured 23.5 cm mean, 4
    pairs over 50 cm); adding +-1 m starts recovers them: the selection keeps each pair's lowest
    residual (inverted, it keeps the wrong minima).  Both ways of running the starts: one after
    another, and all 32 pairs x 3 starts in one batch, where a pair's result taken from another pair's
    or another start's row (a wrong index into the batch) gives the wrong minima back."""
    b, truth = pairs
    T0, r0 = _align(b, b["exact"], xs=(0.0,), batch_pixels=batch_pixels)
    T3, r3 = _align(b, b["exact"], batch_pixels=batch_pixels)
    e0 = 100 * np.linalg.norm(T0[:, :3, 3] - truth[:, :3, 3], axis=1)
    e3 = 100 * np.linalg.norm(T3[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert (e0 > 50).sum() >= 2 and e3.max() < 15.0, (np.sort(e0)[-4:], e3.max())
    assert bool((r3 <= r0 + 1e-12).all())


def test_the_depth_sets_the_translations_scale(pairs):
    """A depth 1.3x too far gives a translation ~1.3x too long (the scene scaled, up to the rig's
    unscaled lever arms): the alignment reads the depth it is given, so the LiDAR loss's metric scale
    becomes the motion's.  A constant depth (what an untrained net predicts) does not give the motion."""
    b, truth = pairs
    T, _ = _align(b, b["exact"] * 1.3)
    ratio = np.median(T[:, 0, 3] / truth[:, 0, 3])
    assert 1.2 < ratio < 1.4, ratio


def test_swapped_frames_give_the_inverse_motion(pairs):
    """Aligning the target to the source (frames swapped, the source's exact depth) must give the
    inverse motion: catches a frame order hard-wired inside the alignment."""
    b, truth = pairs
    dense = b["dense"][:, 1, :, 0].double()
    depth_src = torch.where(dense > 0, dense, torch.full_like(dense, 80.0))
    T, _ = _align(b, depth_src, target=1, source=0)
    inv = np.linalg.inv(truth)
    err = 100 * np.linalg.norm(T[:, :3, 3] - inv[:, :3, 3], axis=1)
    assert err.mean() < 5.0, err.mean()


def _with_ego_body(b, rows=8, sub=slice(0, 8)):
    """The pairs ``sub`` with an ego body painted over the bottom ``rows`` of every camera in both frames
    (a 4-px checkerboard, fixed to the rig as a car's hood is; depth 1.5 m there) -> (painted images
    [B,2,N,3,H,W], depth [B,N,H,W], body [B,N,1,H,W] 1 = body)."""
    images = b["images"][sub].clone()
    B, G, N = images.shape[:3]
    body = torch.zeros(B, N, 1, H, W)
    body[..., H - rows:, :] = 1
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    hood = ((((yy // 4) + (xx // 4)) % 2) * 0.6 + 0.2).float().expand(B, N, 3, H, W)
    on = body.bool().expand(B, N, 3, H, W)
    for g in range(G):
        images[:, g] = torch.where(on, hood, images[:, g])
    depth = torch.where(body[:, :, 0].bool(), torch.full_like(b["exact"][sub], 1.5), b["exact"][sub])
    return images, depth, body


def test_the_ego_body_is_not_read(pairs):
    """The ego vehicle's body (DDAD's self-occlusion mask, ``occ``) moves with the rig, so read as scene
    it pulls the motion towards none: on 8 pairs with a painted hood over the bottom 8 rows, the
    forward translation comes out at 0.43x the truth's (median, measured).  Told the body (``valid``),
    the alignment must not read it at all: the motion is the same, to rounding, whatever the hood
    shows (the clean images under the same mask), and close to the truth (measured 3.5 cm/frame
    mean).  Catches the mask applied to the target pixels only (a target pixel landing on the
    source's hood, bilinear or through the gradient's stencil, still reads it), or not applied."""
    b, truth = pairs
    sub = slice(0, 8)
    images, depth, body = _with_ego_body(b, sub=sub)
    K, E, B = b["K"][sub], b["E"][sub], 8
    valid = body[:, :, 0] < 0.5

    def align(imgs, valid=None):
        T, _ = align_ego_motion(imgs[:, 0], imgs[:, 1], depth, K[:, 0], K[:, 1], E, _starts(B), valid=valid)
        return T.numpy()

    T_read = align(images)
    assert np.median(T_read[:, 0, 3] / truth[sub, 0, 3]) < 0.7
    T_masked = align(images, valid)
    np.testing.assert_allclose(T_masked, align(b["images"][sub], valid), rtol=0, atol=1e-9)
    err = 100 * np.linalg.norm(T_masked[:, :3, 3] - truth[sub, :3, 3], axis=1)
    assert err.mean() < 5.0, err


def test_the_validity_erosion_is_scipys_and_keeps_the_image_border():
    """The source validity loses every pixel within one of an invalid one (the gradient's stencil),
    and nothing else: not the image's border (an all-valid mask, every synthetic batch's, must come
    back whole, or the alignment silently drops the border rows). Against scipy's binary erosion
    with a 3x3 element and the outside counted valid. Catches zero padding (the border eroded), a
    2x2 or a cross-shaped element, and an erosion not applied."""
    from scipy.ndimage import binary_erosion

    rng = np.random.default_rng(0)
    masks = [np.ones((9, 13), bool), rng.random((9, 13)) > 0.15, np.ones((9, 13), bool)]
    masks[2][0, 0] = masks[2][4, 6] = False
    for m in masks:
        got = _eroded(torch.from_numpy(m.astype(np.float64))[None, None])[0, 0].numpy() > 0.5
        want = binary_erosion(m, structure=np.ones((3, 3), bool), border_value=1)
        np.testing.assert_array_equal(got, want)


def test_the_model_passes_the_ego_body_to_the_alignment(pairs):
    """SemiSMD's ``ego_body`` (1 = body, the batch's ``occ``) reaches the alignment as the pixels NOT to
    read: with it, the painted hood and the clean images give one motion; without it they differ.
    Catches the mask not passed, or its polarity inverted (only the hood read)."""
    b, truth = pairs
    sub = slice(0, 4)
    images, depth, body = _with_ego_body(b, sub=sub)
    depth = depth.float()[:, None, :, None].expand(-1, 2, -1, -1, -1, -1)  # [B,G,N,1,H,W]
    K, E = b["K"][sub], b["E"][sub]
    m = _model(pose_refine="direct")
    zero = torch.zeros(4, 3)
    _, t_hood = m._refine_pose(zero, zero, images, depth, K, E, ego_body=body)
    _, t_clean = m._refine_pose(zero, zero, b["images"][sub], depth, K, E, ego_body=body)
    _, t_read = m._refine_pose(zero, zero, images, depth, K, E)
    torch.testing.assert_close(t_hood, t_clean, rtol=0, atol=1e-6)
    assert float((t_read - t_clean).abs().max()) > 0.05
    err = 100 * np.linalg.norm(t_hood.numpy() - truth[sub, :3, 3], axis=1)
    assert err.mean() < 5.0, err  # the scene read, not the hood (which alone gives no motion)


def _model(**kw) -> SemiSMD:
    torch.manual_seed(0)
    return SemiSMD(ModelConfig(min_depth=0.1, max_depth=80.0, sam_encoder="tiny", stst_channels=32, stst_height=4,
                               stst_width=6, stst_heads=2, pose_channels=16, **kw))


def test_model_refinement_is_bounded_straight_through_and_falls_back(pairs):
    b, truth = pairs
    sub = slice(0, 4)
    images, K, E = b["images"][sub], b["K"][sub], b["E"][sub]
    depth = b["exact"][sub].float()[:, None, :, None].expand(-1, 2, -1, -1, -1, -1)  # [B,G,N,1,H,W]
    m = _model(pose_refine="direct")
    aa0 = torch.zeros(4, 3, requires_grad=True)
    t0 = torch.zeros(4, 3, requires_grad=True)
    aa, t = m._refine_pose(aa0, t0, images, depth, K, E)
    err = 100 * np.linalg.norm(t.detach().numpy() - truth[sub, :3, 3], axis=1)
    assert err.mean() < 5.0, err
    # the pose net's gradient passes unchanged (as if it had predicted the aligned motion)
    (t * torch.arange(1.0, 4.0)).sum().backward()
    assert torch.equal(t0.grad, torch.arange(1.0, 4.0).expand(4, 3))
    # bounds: every component within the configured maximum, whatever the alignment says
    tight = _model(pose_refine="direct", pose_max_translation=0.5, pose_max_rotation=1e-4)
    aa, t = tight._refine_pose(torch.zeros(4, 3), torch.zeros(4, 3), images, depth, K, E)
    assert float(t.abs().max()) <= 0.5 + 1e-6 and float(aa.abs().max()) <= 1e-4 + 1e-9
    assert float(t[:, 0].abs().min()) == pytest.approx(0.5)  # each pair moves > 0.5 m: clamped, not zeroed
    # a depth with no finite value cannot be aligned: the pose net's motion is kept, not NaN
    net_t = torch.full((4, 3), 0.25)
    aa, t = m._refine_pose(torch.zeros(4, 3), net_t, images, torch.full_like(depth, math.nan), K, E)
    assert torch.equal(t, net_t) and torch.equal(aa, torch.zeros(4, 3))


def test_model_forward_uses_the_alignment():
    """The model's motion with pose_refine='direct' (the default) is the alignment's (untrained pose
    net: no motion; aligned through the untrained depth: a motion along the ego's x), and 'none'
    keeps the pose net's."""
    world = SyntheticWorld(1, 2, H, W, seed=0, split="train")
    b = collate([world.build(world.specs()[0])])
    with torch.no_grad():
        plain = _model(pose_refine="none")(b["images"], b["K"], b["E"])
        refined = _model()(b["images"], b["K"], b["E"])
    assert float(plain["translation"].abs().max()) == 0.0
    assert float(refined["translation"][0, 0].abs()) > 0.1
    np.testing.assert_allclose(refined["T_src_tgt"][0, :3, 3].numpy(), refined["translation"][0].numpy(), atol=1e-6)


@pytest.mark.parametrize("field,value", [("pose_refine", "gn"), ("pose_refine_levels", 0),
                                         ("pose_refine_iters", 1.5), ("pose_refine_starts", [0.0, float("nan")]),
                                         ("pose_refine_starts", 1.0)])
def test_config_refuses_bad_refinement_fields(field, value):
    with pytest.raises(ValueError, match=field):
        ModelConfig(**{field: value})
