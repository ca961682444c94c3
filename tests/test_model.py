"""Tests of the Semi-SMD network (semismd.model) on random tensors of the batch shapes.

Independent references: numpy float64 matrix algebra for the poses, hard-coded facts
of torchvision's resnet34 (torchvision itself cannot be installed here), closed forms
for the depth mapping and SAM preprocessing.
"""
from __future__ import annotations

import dataclasses

import math
import warnings

import numpy as np
import pytest
import torch

from semismd.model import ModelConfig, ResNet34, SemiSMD, TinySemanticEncoder, load_torchvision_resnet34
from semismd.model.resnet import torchvision_resnet34_shapes
from semismd.model.sam import MobileSAMEncoder, sam_content_grid

H, W = 64, 96
# Small STST grid: the tests exercise the wiring, not the capacity.
SMALL = dict(sam_encoder="tiny", stst_channels=32, stst_height=4, stst_width=6, stst_heads=4, pose_channels=16)


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rig_extrinsics(N: int) -> np.ndarray:
    """E [N,4,4] = T_ego_cam of a clockwise ring: camera n looks at yaw -2πn/N, mounted 1 m out.

    The OpenCV camera (x right, y down, z forward) is turned into the ego frame
    (x forward, y left, z up) by ``R0`` (cam z -> ego x, cam x -> ego -y, cam y -> ego -z).
    """
    R0 = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)
    E = np.zeros((N, 4, 4))
    for n in range(N):
        yaw = -2 * math.pi * n / N
        Rz = _rot("z", yaw)
        E[n, :3, :3] = Rz @ R0 @ _rot("x", 0.05 * n)  # small extra tilt per camera: not all alike
        E[n, :3, 3] = Rz @ np.array([1.0, 0.0, 1.5]) + np.array([0.3 * n, 0.0, 0.0])
        E[n, 3, 3] = 1
    return E


def make_batch(B: int, N: int = 6, h: int = H, w: int = W, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, 2, N, 3, h, w, generator=g)
    K = torch.zeros(B, 2, N, 3, 3)
    K[..., 0, 0] = 0.8 * w
    K[..., 1, 1] = 0.8 * w
    K[..., 0, 2] = (w - 1) / 2
    K[..., 1, 2] = (h - 1) / 2
    K[..., 2, 2] = 1
    E = torch.from_numpy(rig_extrinsics(N)).float().expand(B, N, 4, 4).clone()
    return images, K, E


def count(model: torch.nn.Module, prefix: str | None = None) -> int:
    return sum(p.numel() for n, p in model.named_parameters() if prefix is None or n.startswith(prefix + "."))


# --------------------------------------------------------------------------- shapes, inputs

@pytest.mark.parametrize("B,head,scales", [(1, "paper", 1), (2, "paper", 1), (1, "monodepth2", 4)])
def test_output_shapes(B, head, scales):
    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(min_depth=0.5, max_depth=60.0, depth_head=head, **SMALL))
    with torch.no_grad():
        out = model(*make_batch(B))
    assert len(out["disp"]) == len(out["depth"]) == scales
    for s in range(scales):
        shape = (B, 2, 6, 1, H // 2**s, W // 2**s)
        assert out["disp"][s].shape == shape and out["depth"][s].shape == shape
        assert out["disp"][s].dtype == out["depth"][s].dtype == torch.float32
        assert 0 < out["disp"][s].min() and out["disp"][s].max() < 1
        assert 0.5 <= out["depth"][s].min() and out["depth"][s].max() <= 60.0
        # metric depth is the closed-form inverse-depth map of the sigmoid (no focal_ref)
        inv = 1 / 60.0 + (1 / 0.5 - 1 / 60.0) * out["disp"][s]
        torch.testing.assert_close(out["depth"][s], 1 / inv)
    assert out["axisangle"].shape == out["translation"].shape == (B, 3)
    assert out["T_src_tgt"].shape == (B, 4, 4) and out["T_cam"].shape == (B, 6, 4, 4)
    # the zero pose head: the untrained net predicts exactly no motion, in eval mode too (fresh BatchNorm
    # statistics made the previous net's "untrained" motion 150 cm / 2.3 deg in eval mode).  The pose
    # net's own motion: the default refines it by direct alignment (tests/test_direct_alignment.py)
    model.cfg = dataclasses.replace(model.cfg, pose_refine="none")
    with torch.no_grad():
        out = model(*make_batch(B))
    assert out["translation"].abs().max() == 0 and out["axisangle"].abs().max() == 0
    model.train()
    out = model(*make_batch(B))
    assert out["translation"].abs().max() == 0 and out["axisangle"].abs().max() == 0


@pytest.mark.parametrize("h,w", [(64, 100), (72, 96), (48, 64), (32, 64), (64, 32)])
def test_sizes_the_network_cannot_take_are_refused(h, w):
    """Multiples of 32 and at least 64: at 32 the coarsest level is one pixel and the decoder's reflection
    padding fails deep inside the forward (found by the ablation test at 32x64)."""
    model = SemiSMD(ModelConfig(**SMALL))
    with pytest.raises(ValueError, match=f"image size {h}x{w} .*multiples of 32 .* at least 64"):
        model(*make_batch(1, h=h, w=w))


def test_bad_inputs_are_refused():
    model = SemiSMD(ModelConfig(**SMALL))
    images, K, E = make_batch(1)
    with pytest.raises(ValueError, match="K must be"):
        model(images, K[:, 0], E)
    with pytest.raises(ValueError, match="E must be"):
        model(images, K, E[:, :5])
    occ = torch.zeros(images.shape[0], images.shape[2], 1, *images.shape[-2:])
    with pytest.raises(ValueError, match="ego_body must be"):  # the occ's bit-packed or squeezed layout
        model(images, K, E, ego_body=occ[:, :, 0])
    with pytest.raises(ValueError, match=r"in \[0,1\]"):
        model(images * 255, K, E)
    with pytest.raises(ValueError, match="N=5"):
        model(*make_batch(1, N=5))


@pytest.mark.parametrize("field,value", [("min_depth", 0.0), ("max_depth", 0.05), ("num_layers", 4),
                                         ("stst_heads", 3), ("sam_encoder", "vit_h"), ("focal_ref", -1.0),
                                         ("pose_max_translation", 0.0), ("pose_max_rotation", -1.0),
                                         ("pose_max_rotation", True), ("pose_input", "flow"),
                                         ("num_frames", 3), ("use_sam", 1), ("depth_head", "dpt"),
                                         ("sam_input_size", 1000), ("sam_input_size", 2048), ("sam_input_size", 48),
                                         ("sam_chunk", -1), ("sam_crop_to_content", 1), ("sam_grad_checkpoint", "yes"),
                                         ("pose_correlation_radius", -1), ("pose_correlation_radius", True),
                                         ("pose_correlation_radius", 1.5), ("pose_correlation_levels", 0),
                                         ("pose_correlation_levels", 6), ("pose_correlation_levels", True),
                                         ("pose_detach_features", 1)])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"ModelConfig\\..*{field}"):
        ModelConfig(**{field: value})


# --------------------------------------------------------------------------- gradients

@pytest.fixture(scope="module")
def trained_step():
    """One forward/backward of the full model (all switches on) at 64x96, N = 6.  The pose head starts at
    exactly zero (no motion until trained), which blocks the gradient into the layers before it for the
    first step only; here it holds small weights, as after that step."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = SemiSMD(ModelConfig(**SMALL))
    with torch.no_grad():
        model.pose.head[-1].weight.normal_(0, 1e-3)
    model.train()
    images, K, E = make_batch(1, seed=3)
    out = model(images, K, E)
    loss = sum(d.mean() for d in out["depth"]) + out["axisangle"].pow(2).sum() + out["translation"].abs().sum()
    loss.backward()
    return model, out, E


def test_the_zero_pose_head_gets_a_gradient_at_the_first_step():
    """The untrained head outputs exactly zero motion, but its own weights get a gradient, so the first
    optimiser step starts the pose net learning (an all-zero head whose input were zero would never)."""
    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**SMALL, use_sam=False)).train()
    out = model(*make_batch(1, seed=3))
    ((out["translation"] - torch.tensor([1.0, 0.0, 0.0])) ** 2).sum().backward()
    assert model.pose.head[-1].weight.grad.abs().max() > 0 and model.pose.head[-1].bias.grad.abs().max() > 0


@pytest.mark.parametrize("refine", ["none", "direct"])
def test_a_detached_pose_net_trains_itself_and_not_the_depth_network(refine):
    """model.pose_detach_features: a loss on the motion alone reaches every pose-net weight and no
    weight of the encoder, adapter, STST or depth decoder; without it, it reaches them too (the
    paper's joint training); every output is the same either way.  Catches the option not applied
    (it would then change nothing), a level left attached, and a detach on the depth's own path."""
    images, K, E = make_batch(1, seed=3)
    grads, outs = {}, {}
    for detach in (False, True):
        torch.manual_seed(0)
        model = SemiSMD(ModelConfig(**SMALL, pose_refine=refine, pose_detach_features=detach)).train()
        with torch.no_grad():
            model.pose.head[-1].weight.normal_(0, 1e-3)  # as after the first step (the zero head blocks it)
        out = model(images, K, E)
        (out["translation"].abs().sum() + out["axisangle"].abs().sum()).backward()
        grads[detach] = {n: (p.grad is not None and bool(p.grad.abs().sum() > 0))
                         for n, p in model.named_parameters() if p.requires_grad}
        outs[detach] = out
    for key in ("translation", "axisangle", "T_cam"):
        torch.testing.assert_close(outs[True][key], outs[False][key], rtol=0, atol=0)
    torch.testing.assert_close(outs[True]["depth"][0], outs[False]["depth"][0], rtol=0, atol=0)
    pose = [n for n in grads[True] if n.startswith("pose.") and n.endswith("weight")]
    assert pose and all(grads[True][n] and grads[False][n] for n in pose)
    for prefix in ("encoder.", "adapter.", "stst.", "depth_decoder."):
        reached = [n for n, g in grads[True].items() if n.startswith(prefix) and g]
        assert not reached, reached
        assert any(g for n, g in grads[False].items() if n.startswith(prefix)), prefix


def test_every_trainable_parameter_gets_a_gradient(trained_step):
    model = trained_step[0]
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    assert trainable
    missing = [n for n, p in trainable if p.grad is None]
    assert not missing, f"no gradient (DDP would need find_unused_parameters): {missing}"
    nonfinite = [n for n, p in trainable if not torch.isfinite(p.grad).all()]
    assert not nonfinite
    zero = [n for n, p in trainable if p.grad.abs().max() == 0]
    assert len(zero) <= 0.02 * len(trainable), f"all-zero gradients: {zero}"
    # the same holds module by module, so no block is silently bypassed
    for prefix in ("encoder", "adapter", "stst", "depth_decoder", "pose"):
        assert any(n.startswith(prefix + ".") for n, _ in trainable)
        assert all(p.grad.abs().sum() > 0 for n, p in trainable if n.startswith(prefix + ".")
                   and n.endswith("weight")), prefix


def test_frozen_sam_encoder_gets_no_gradient_and_stays_in_eval(trained_step):
    model = trained_step[0]
    sam_params = list(model.sam.parameters())
    assert sam_params and all(not p.requires_grad and p.grad is None for p in sam_params)
    assert model.training and not model.sam.training  # model.train() did not unfreeze it
    model.train()
    assert not model.sam.training


def test_sam_features_pass_gradient_to_the_input_not_the_weights():
    model = SemiSMD(ModelConfig(**SMALL))
    x = torch.rand(2, 3, H, W, requires_grad=True)
    feat = model.sam_features(x)
    assert feat.shape == (2, 256, 8, 8)  # the stand-in keeps MobileSAM's cell size relative to the image
    feat.abs().mean().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.sam.parameters())


def test_sam_preprocessing_closed_form():
    """Resize longest side, SAM mean/std in 0..255 units, zero padding bottom/right."""
    enc = TinySemanticEncoder()
    img = torch.full((1, 3, 48, 80), 0.6)
    x = enc.preprocess(img)
    h = int(48 * 128 / 80 + 0.5)  # 77 rows of content in the 128 x 128 square
    expect = (0.6 * 255 - torch.tensor([123.675, 116.28, 103.53])) / torch.tensor([58.395, 57.12, 57.375])
    assert x.shape == (1, 3, 128, 128)
    torch.testing.assert_close(x[0, :, :h, :], expect.view(3, 1, 1).expand(3, h, 128), rtol=1e-5, atol=1e-5)
    assert (x[0, :, h:, :] == 0).all()
    assert sam_content_grid(448, 800) == (36, 64) and sam_content_grid(800, 448) == (64, 36)


def test_mobilesam_encoder_without_checkpoint_warns_and_is_frozen():
    with pytest.warns(UserWarning, match="random-initialised"):
        enc = MobileSAMEncoder(None)
    assert enc.input_size == 1024 and all(not p.requires_grad for p in enc.parameters())
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        MobileSAMEncoder("/nonexistent/nowhere.pt")


# --------------------------------------------------------------------------- switches

def _modules_by_prefix(model):
    prefixes = ("encoder", "sam", "adapter", "stst", "depth_decoder", "pose.align", "pose")
    counts = {}
    for n, p in model.named_parameters():
        key = next(pre for pre in prefixes if n.startswith(pre + "."))
        counts[key] = counts.get(key, 0) + p.numel()
    return counts


@pytest.mark.parametrize("switch,removed", [("use_stst", {"stst"}), ("use_sam", {"sam", "adapter"}),
                                            ("use_depth_in_pose", {"pose.align"})])
def test_each_switch_removes_exactly_its_parameters_and_runs(switch, removed):
    torch.manual_seed(0)
    cfg = dict(SMALL, num_cameras=2)
    full = _modules_by_prefix(SemiSMD(ModelConfig(**cfg)))
    assert set(full) == {"encoder", "sam", "adapter", "stst", "depth_decoder", "pose.align", "pose"}
    assert all(v > 0 for v in full.values())
    model = SemiSMD(ModelConfig(**cfg, **{switch: False}))
    off = _modules_by_prefix(model)
    assert set(off) == set(full) - removed
    assert all(off[k] == full[k] for k in off)  # nothing else changed
    assert count(model) == sum(full.values()) - sum(full[k] for k in removed)
    model.train()
    out = model(*make_batch(1, N=2))
    (sum(d.mean() for d in out["depth"]) + out["translation"].sum() + out["axisangle"].sum()).backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing
    if switch == "use_sam":
        with pytest.raises(RuntimeError, match="use_sam=False"):
            model.sam_features(torch.rand(1, 3, H, W))


# --------------------------------------------------------------------------- focal length

def test_doubled_focal_length_doubles_metric_depth():
    """focal_ref rule: same image content, fx twice as large -> depth twice as large."""
    torch.manual_seed(0)
    cfg = ModelConfig(min_depth=0.01, max_depth=1e4, focal_ref=0.8, num_cameras=2, **SMALL)
    model = SemiSMD(cfg).eval()
    images, K, E = make_batch(1, N=2)
    K2 = K.clone()
    K2[:, :, 1, 0, 0] *= 2  # camera 1 in both frames: twice the focal length
    with torch.no_grad():
        a, b = model(images, K, E), model(images, K2, E)
    for s in range(len(a["disp"])):
        torch.testing.assert_close(b["disp"][s], a["disp"][s])  # the network saw the same images
        torch.testing.assert_close(b["depth"][s][:, :, 0], a["depth"][s][:, :, 0])
        torch.testing.assert_close(b["depth"][s][:, :, 1], 2 * a["depth"][s][:, :, 1])
    # fx / W == focal_ref: the plain mapping; the scale is relative to the width, so it
    # does not depend on the resolution
    inv = 1 / 1e4 + (1 / 0.01 - 1 / 1e4) * a["disp"][0]
    torch.testing.assert_close(a["depth"][0], 1 / inv)
    # scaled depths saturate at the range limits
    narrow = SemiSMD(ModelConfig(min_depth=0.5, max_depth=3.0, init_depth=1.0, focal_ref=0.1, num_cameras=2,
                                 **SMALL)).eval()
    with torch.no_grad():
        d = narrow(images, K, E)["depth"][0]
    assert d.max() <= 3.0 and (d == 3.0).float().mean() > 0.5  # scale 8: most pixels clamp


# --------------------------------------------------------------------------- poses

def test_camera_motion_is_inv_E_P_E(trained_step):
    _, out, E = trained_step
    T = out["T_src_tgt"].detach().double().numpy()
    Tc = out["T_cam"].detach().double().numpy()
    En = E.double().numpy()
    for b in range(T.shape[0]):
        for n in range(En.shape[1]):
            ref = np.linalg.inv(En[b, n]) @ T[b] @ En[b, n]
            np.testing.assert_allclose(Tc[b, n], ref, atol=1e-5)
    # T_src_tgt is the rotation vector + translation the model reports
    aa = out["axisangle"].detach().double().numpy()[0]
    theta = np.linalg.norm(aa)
    k = aa / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + math.sin(theta) * Kx + (1 - math.cos(theta)) * Kx @ Kx
    np.testing.assert_allclose(T[0, :3, :3], R, atol=1e-6)
    np.testing.assert_allclose(T[0, :3, 3], out["translation"].detach().double().numpy()[0], atol=1e-7)


class _ConstantHead(torch.nn.Module):
    """Stands in for the pose head's last layer: every sample's raw output is ``out`` [6]."""

    def __init__(self, out):
        super().__init__()
        self.out = torch.as_tensor(out, dtype=torch.float32)

    def forward(self, x):
        return self.out.expand(x.shape[0], 6)


@pytest.mark.parametrize("raw", [(0.0, 0.0, 0.3, 0.4, -0.1, 0.02), (0.05, -0.02, -0.4, -0.25, 0.3, 0.0)])
def test_one_ego_motion_moves_every_camera_consistently(raw):
    """The head's raw output o gives the ego motion P (axis-angle max_rot·tanh(o[:3]), translation
    max_trans·tanh(o[3:]), written here in numpy), and each camera's motion inv(E_n) P E_n moves
    the static world by P seen from every camera.  Catches E applied the wrong way round, a camera's
    motion of another camera's extrinsics, the bound's tanh missing or scaled wrong."""
    torch.manual_seed(0)
    N = 6
    # the pose net's motion (the default refines it by direct alignment: tests/test_direct_alignment.py)
    model = SemiSMD(ModelConfig(**SMALL, use_sam=False, use_stst=False, pose_refine="none")).eval()
    model.pose.head[-1] = _ConstantHead(raw)
    o = np.asarray(raw)
    w = model.cfg.pose_max_rotation * np.tanh(o[:3])
    t = model.cfg.pose_max_translation * np.tanh(o[3:])
    angle = np.linalg.norm(w)
    k = w / angle if angle > 0 else np.zeros(3)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    P = np.eye(4)
    P[:3, :3] = np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx  # Rodrigues
    P[:3, 3] = t
    E = rig_extrinsics(N)
    with torch.no_grad():
        out = model(*make_batch(1, N=N))
    np.testing.assert_allclose(out["T_src_tgt"][0].double().numpy(), P, atol=2e-5)
    Tc = out["T_cam"][0].double().numpy()
    world = np.random.default_rng(0).uniform(-20, 20, size=(50, 3))  # static points, target ego frame
    world_h = np.c_[world, np.ones(50)].T
    for n in range(N):
        p_src = Tc[n] @ np.linalg.inv(E[n]) @ world_h  # the points in target camera n, then source camera n
        np.testing.assert_allclose((E[n] @ p_src)[:3], (P @ world_h)[:3], atol=2e-4)


def test_the_predicted_motion_is_bounded_for_any_input():
    """Whatever the features (a head driven to +-1e6), every component stays within the configured
    per-frame bounds; an unbounded head once ran to hundreds of metres, where the photometric loss is
    flat (issue 18).  Catches the bound dropped or applied to one of the two vectors only."""
    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**SMALL, use_sam=False, pose_max_rotation=0.05, pose_max_translation=2.5)).eval()
    for sign in (1.0, -1.0):
        with torch.no_grad():
            model.pose.head[-1].weight.normal_(0, 1e3)
            model.pose.head[-1].bias.fill_(sign * 1e6)
            out = model(*make_batch(2, seed=3))
        assert out["axisangle"].abs().max() <= 0.05 and out["translation"].abs().max() <= 2.5
        assert out["translation"].abs().max() > 2.4  # saturated: the bound is what holds it
        assert torch.isfinite(out["T_cam"]).all()


# --------------------------------------------------------------------------- ResNet-34

# torchvision.models.resnet34().state_dict(): 218 entries (num_batches_tracked included),
# 21,797,672 parameters.  A subset of keys with their shapes, written down from torchvision.
TORCHVISION_RESNET34_SAMPLE = {
    "conv1.weight": (64, 3, 7, 7), "bn1.weight": (64,), "bn1.running_var": (64,), "bn1.num_batches_tracked": (),
    "layer1.0.conv1.weight": (64, 64, 3, 3), "layer1.2.bn2.bias": (64,),
    "layer2.0.conv1.weight": (128, 64, 3, 3), "layer2.0.downsample.0.weight": (128, 64, 1, 1),
    "layer2.0.downsample.1.running_mean": (128,), "layer2.3.conv2.weight": (128, 128, 3, 3),
    "layer3.0.downsample.0.weight": (256, 128, 1, 1), "layer3.5.bn1.weight": (256,),
    "layer4.0.conv1.weight": (512, 256, 3, 3), "layer4.0.downsample.0.weight": (512, 256, 1, 1),
    "layer4.2.conv2.weight": (512, 512, 3, 3), "layer4.2.bn2.running_var": (512,),
    "fc.weight": (1000, 512), "fc.bias": (1000,),
}


def test_resnet34_matches_torchvision_facts():
    shapes = torchvision_resnet34_shapes()
    assert len(shapes) == 218
    for k, s in TORCHVISION_RESNET34_SAMPLE.items():
        assert shapes[k] == s, k
    assert not any(k.startswith("layer1.0.downsample") or k.startswith("layer2.1.downsample") for k in shapes)
    blocks = {int(k.split(".")[1]) for k in shapes if k.startswith("layer3.")}
    assert blocks == set(range(6))  # 3-4-6-3 blocks
    net = ResNet34(with_fc=True)
    assert count(net) == 21_797_672
    assert count(ResNet34()) == 21_797_672 - (512 * 1000 + 1000)
    feats = ResNet34()(torch.rand(2, 3, 64, 96))
    assert [tuple(f.shape) for f in feats] == [(2, 64, 32, 48), (2, 64, 16, 24), (2, 128, 8, 12),
                                               (2, 256, 4, 6), (2, 512, 2, 3)]


def test_resnet34_weights_load_from_a_torchvision_file(tmp_path):
    torch.manual_seed(0)
    src = ResNet34(with_fc=True)
    path = tmp_path / "resnet34.pth"
    torch.save(src.state_dict(), path)
    model = SemiSMD(ModelConfig(**SMALL, resnet_weights=str(path)))
    for k, v in model.encoder.state_dict().items():
        torch.testing.assert_close(v, src.state_dict()[k], rtol=0, atol=0)
    assert model.encoder.fc is None
    sd = src.state_dict()
    sd.pop("layer3.2.conv1.weight")
    bad = tmp_path / "bad.pth"
    torch.save(sd, bad)
    with pytest.raises(ValueError, match=r"bad.pth.*layer3.2.conv1.weight"):
        load_torchvision_resnet34(ResNet34(), bad)
    sd = src.state_dict()
    sd["fc.weight"] = torch.zeros(10, 512)
    torch.save(sd, bad)
    with pytest.raises(ValueError, match="fc.weight"):
        load_torchvision_resnet34(ResNet34(), bad)
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        SemiSMD(ModelConfig(**SMALL, resnet_weights=str(tmp_path / "missing.pth")))


# --------------------------------------------------------------------------- STST, adapter wiring

def test_stst_attends_to_the_clockwise_neighbour_and_the_other_frame():
    """Output (g, n) may depend only on inputs (g, n), (g, (n+1) % N) and (1-g, n)."""
    from semismd.model.stst import STST

    torch.manual_seed(0)
    N = 4
    stst = STST(8, channels=8, height=2, width=3, heads=2, num_frames=2, num_cameras=N).double()
    x = torch.randn(1, 2, N, 8, 4, 6, dtype=torch.float64)
    base = stst(x)
    for g in range(2):
        for n in range(N):
            x2 = x.clone()
            x2[0, g, n] += torch.randn(8, 4, 6, dtype=torch.float64)
            changed = (stst(x2) - base).abs().amax(dim=(3, 4, 5))[0] > 1e-9  # [G, N]
            expect = torch.zeros(2, N, dtype=torch.bool)
            expect[g, n] = True  # itself (query and residual)
            expect[g, (n - 1) % N] = True  # camera n-1 uses camera n as key/value
            expect[1 - g, n] = True  # the other frame uses this frame as key/value
            assert torch.equal(changed, expect), (g, n, changed)


def test_stst_matches_explicit_multi_head_attention():
    from semismd.model.stst import STST

    torch.manual_seed(1)
    N, C, h, w, heads = 3, 8, 2, 2, 2
    stst = STST(C, channels=C, height=h, width=w, heads=heads, num_frames=2, num_cameras=N).double()
    x = torch.randn(1, 2, N, C, h, w, dtype=torch.float64)  # level already at the STST grid
    out = stst(x)
    # reference, written out with explicit softmax per head
    y = torch.einsum("oc,bgnchw->bgnohw", stst.down.weight[:, :, 0, 0], x) + stst.down.bias.view(1, 1, 1, C, 1, 1)
    y = y + stst.pos_code
    tok = y.flatten(4).transpose(-1, -2)  # [1, 2, N, T, C]
    qkv = tok @ stst.w_in.weight.T + stst.w_in.bias
    q, k, v = qkv[..., :C], qkv[..., C:2 * C], qkv[..., 2 * C:]
    d = C // heads

    def attn(qi, ki, vi):
        outs = []
        for hd in range(heads):
            sl = slice(hd * d, (hd + 1) * d)
            a = torch.softmax(qi[:, sl] @ ki[:, sl].T / math.sqrt(d), dim=-1)
            outs.append(a @ vi[:, sl])
        return torch.cat(outs, dim=-1)

    ref = torch.zeros_like(x)
    for g in range(2):
        for n in range(N):
            a_n = attn(q[0, g, n], k[0, g, (n + 1) % N], v[0, g, (n + 1) % N])
            a_g = attn(q[0, g, n], k[0, 1 - g, n], v[0, 1 - g, n])
            z = torch.nn.functional.layer_norm(torch.cat([a_n, a_g], -1), (2 * C,), stst.norm.weight, stst.norm.bias)
            z = torch.relu(z @ stst.w_0.weight.T + stst.w_0.bias) @ stst.w_out.weight.T + stst.w_out.bias
            z = z.T.reshape(C, h, w)
            ref[0, g, n] = x[0, g, n] + torch.einsum("oc,chw->ohw", stst.up.weight[:, :, 0, 0], z) \
                + stst.up.bias.view(C, 1, 1)
    torch.testing.assert_close(out, ref)


def test_adapter_uses_only_the_sam_cells_covering_the_image():
    from semismd.model.adapter import SemanticAdapter

    torch.manual_seed(0)
    adapter = SemanticAdapter((8, 16)).double()
    feats = [torch.randn(1, 8, 32, 64, dtype=torch.float64), torch.randn(1, 16, 8, 16, dtype=torch.float64)]
    seg = torch.randn(1, 256, 64, 64, dtype=torch.float64)
    base = adapter(feats, seg, (64, 128))  # content = top 32 of the 64 SAM rows
    assert [b.shape for b in base] == [f.shape for f in feats]
    pad = seg.clone()
    pad[:, :, 32:] += 10.0
    for a, b in zip(adapter(feats, pad, (64, 128)), base):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    content = seg.clone()
    content[:, :, :32] += 1.0
    for a, b in zip(adapter(feats, content, (64, 128)), base):
        assert (a - b).abs().max() > 1e-3


def test_bf16_autocast_keeps_depth_and_pose_in_fp32():
    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**SMALL, num_cameras=2))
    images, K, E = make_batch(1, N=2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(images, K, E)
    assert all(d.dtype == torch.float32 for d in out["disp"] + out["depth"])
    assert out["translation"].dtype == out["T_cam"].dtype == torch.float32
    (sum(d.mean() for d in out["depth"]) + out["translation"].sum() + out["axisangle"].sum()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)


@pytest.mark.slow
def test_mobilesam_encoder_inside_the_model():
    """The real TinyViT path (1024-px preprocessing) end to end; ~10-30 s on CPU."""
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = SemiSMD(ModelConfig(**dict(SMALL, sam_encoder="mobilesam"), num_cameras=2))
    out = model(*make_batch(1, N=2))
    assert out["depth"][0].shape == (1, 2, 2, 1, H, W)
    x = torch.rand(1, 3, H, W, requires_grad=True)
    model.sam_features(x).mean().backward()
    assert x.grad.abs().sum() > 0 and all(p.grad is None for p in model.sam.parameters())


def test_untrained_decoder_predicts_init_depth():
    """init_depth sets the disparity bias so the untrained model starts near typical scene depth;
    the closed form inverts disp_to_depth."""
    torch.manual_seed(0)
    images, K, E = make_batch(1, N=2)
    for init in (10.0, 35.0):
        model = SemiSMD(ModelConfig(min_depth=0.1, max_depth=80.0, init_depth=init, num_cameras=2, **SMALL)).eval()
        for conv in model.depth_decoder.dispconv:  # isolate the bias: the rest is random
            torch.nn.init.zeros_(conv.weight)
        with torch.no_grad():
            depth = model(images, K, E)["depth"]
        for d in depth:
            torch.testing.assert_close(d, torch.full_like(d, init), rtol=1e-4, atol=0)
    with pytest.raises(ValueError, match="init_depth"):
        ModelConfig(min_depth=0.1, max_depth=80.0, init_depth=80.0)


# --------------------------------------------------------------------------- the pose net's wiring

def _pose_inputs(model, images, K, E):
    """What reaches the pose net: the frame-stacked pair of each level's first conv (convs_d[l][0]) and
    the decoder's input, captured by hooks."""
    seen = {"pairs": {}, "decoder": None}
    hooks = [model.pose.convs_d[l][0].register_forward_hook(
        lambda m, inp, out, l=l: seen["pairs"].__setitem__(l, inp[0].detach().clone())) for l in range(5)]
    hooks.append(model.pose.decoder[0].register_forward_hook(
        lambda m, inp, out: seen.__setitem__("decoder", inp[0].detach().clone())))
    with torch.no_grad():
        model(images, K, E)
    for h in hooks:
        h.remove()
    return seen


def test_one_cameras_source_image_reaches_the_pose_net_for_that_camera_only():
    """Camera n's target is paired with camera n's source: perturbing the source image of camera 2
    changes the pose decoder's input of camera 2 and of no other camera (ST off, the only module that
    mixes cameras on purpose).  Catches a camera pairing off by one or a frame/camera reshape mix-up."""
    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**SMALL, use_stst=False, use_sam=False)).eval()
    images, K, E = make_batch(2, seed=5)
    base = _pose_inputs(model, images, K, E)["decoder"]  # [B*N, P, h, w], rows b*N + n
    poked = images.clone()
    poked[1, 1, 2] = torch.rand(poked[1, 1, 2].shape, generator=torch.Generator().manual_seed(9))
    after = _pose_inputs(model, poked, K, E)["decoder"]
    changed = [(i // 6, i % 6) for i in range(12) if not torch.equal(base[i], after[i])]
    assert changed == [(1, 2)]


def _trained_pose_model(**kw):
    """A pose net with a non-zero head (as after training), ST and SAM off."""
    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**SMALL, use_stst=False, use_sam=False, **kw)).eval()
    with torch.no_grad():
        model.pose.head[-1].weight.normal_(0, 0.05)
    return model


def test_pose_correlation_needs_the_feature_input():
    with pytest.raises(ValueError, match="ModelConfig.pose_correlation_radius.*pose_input='features'"):
        ModelConfig(pose_input="pixels", pose_correlation_radius=2)


@pytest.mark.parametrize("pose_input,radius", [("features", 0), ("pixels", 0), ("features", 2)])
def test_every_camera_reaches_the_one_ego_motion(pose_input, radius):
    """Changing the frames of any one camera, the front one or any other, changes the predicted ego
    motion of its sample (and of no other sample, the cost volumes' running statistics frozen in eval
    mode).  Catches a rig motion read from one camera (the front's) or a camera dropped from the mean."""
    model = _trained_pose_model(pose_input=pose_input, pose_correlation_radius=radius)
    images, K, E = make_batch(2, seed=7)
    with torch.no_grad():
        base = model(images, K, E)["translation"]
        for n in range(6):
            poked = images.clone()
            poked[1, :, n] = torch.rand(poked[1, :, n].shape, generator=torch.Generator().manual_seed(n))
            t = model(poked, K, E)["translation"]
            assert torch.equal(t[0], base[0]), n
            assert (t[1] - base[1]).abs().max() > 1e-6, f"camera {n}'s frames do not reach the ego motion"


def test_cameras_that_disagree_are_combined_not_one_of_them_taken():
    """The rig's feature that the head decodes is the mean of the six cameras' decoder outputs (captured
    by hooks), so cameras that see different motion each move it by their share.  Catches a max, a
    pick of one camera, or a mean over the wrong axis (over the batch)."""
    model = _trained_pose_model()
    images, K, E = make_batch(2, seed=8)
    seen = {}
    h1 = model.pose.decoder.register_forward_hook(lambda m, i, o: seen.__setitem__("cams", o.detach().clone()))
    h2 = model.pose.head[0].register_forward_hook(lambda m, i, o: seen.__setitem__("rig", i[0].detach().clone()))
    with torch.no_grad():
        model(images, K, E)
    h1.remove()
    h2.remove()
    per_cam = seen["cams"].mean(dim=(2, 3)).reshape(2, 6, -1)  # [B, N, hidden]
    assert (per_cam.std(dim=1) > 1e-4).any()  # the cameras do disagree
    torch.testing.assert_close(seen["rig"], per_cam.mean(dim=1))



@pytest.mark.parametrize("levels", [2, 5])
def test_cost_volumes_compare_the_finest_levels_asked_for(levels):
    """pose_correlation_levels = k: the cost-volume profiles read the STST features of the k finest
    levels (H/2 first) and no others: a change to the finest level's features changes the profile, a
    change to any level from k on does not (and with k = 5 the coarsest level's change does).
    Catches the option ignored (every level compared), the coarsest levels taken instead of the
    finest, or the profile's width not following k (the per-camera maps built for five levels)."""
    model = _trained_pose_model(pose_correlation_radius=2, pose_correlation_levels=levels)
    g = torch.Generator().manual_seed(3)
    chans = [64, 64, 128, 256, 512]
    feats = [torch.randn(2 * 2 * 6, c, 32 >> l, 48 >> l, generator=g) for l, c in enumerate(chans)]
    with torch.no_grad():
        base = model.pose.flow_profile(feats, 2, 6)
        assert model.pose.correlation_profiles(feats, 2, 6).shape == (2, 6, levels * 25)
        for l in range(5):
            poked = list(feats)
            poked[l] = torch.randn(poked[l].shape, generator=g)
            moved = not torch.equal(model.pose.flow_profile(poked, 2, 6), base)
            assert moved == (l < levels), (l, levels)

def test_local_correlation_peaks_at_the_shift_between_the_frames():
    """The cost volume against a closed form: a source that is the target moved by (dy, dx) cells
    matches it exactly (cosine 1) in channel (dy+r)(2r+1) + (dx+r) wherever the moved cell lies in the
    grid, the other displacements score less, displacements off the grid score 0, and the features'
    scale does not matter.  Catches dy/dx swapped, a sign flipped (the source read at -d), a missing
    normalisation, or the padding read as a match."""
    from semismd.model.pose import local_correlation

    g = torch.Generator().manual_seed(0)
    t = torch.randn(2, 64, 10, 12, generator=g)  # 64 channels: chance cosines stay near 0 (sd 1/8)
    r, dy, dx = 3, 1, -2
    s = torch.zeros_like(t)
    s[:, :, dy:, :dx] = t[:, :, :-dy, -dx:]  # s(y+dy, x+dx) = t(y, x)
    c = local_correlation(t, 5.0 * s, r)
    assert c.shape == (2, 49, 10, 12)
    k = (dy + r) * (2 * r + 1) + (dx + r)
    inside = c[:, k, :10 - dy, -dx:]  # cells whose moved position lies in the grid
    torch.testing.assert_close(inside, torch.ones_like(inside), rtol=0, atol=1e-5)
    others = torch.cat([c[:, :k], c[:, k + 1:]], dim=1)[:, :, :10 - dy, -dx:]
    assert others.max() < 0.9
    # (dy, dx) = (-3, -3) looks up s(y-3, x-3): off the grid for the first three rows and columns
    assert torch.equal(c[:, 0, :3, :], torch.zeros(2, 3, 12)) and torch.equal(c[:, 0, :, :3], torch.zeros(2, 10, 3))


def test_running_standardize_against_numpy():
    """The cost-volume profiles' standardiser: in train mode its statistics are the cumulative mean and
    variance of the batches seen (numpy) for the first 1/momentum batches, then an exponential average;
    eval mode uses them without updating; batch size 1 works; no gradient reaches the statistics.
    Catches the variance of the last batch used instead of the running one, eval mode updating, or a
    momentum applied from the first batch (which would leave the start-up statistics at ~0 and 1)."""
    from semismd.model.pose import RunningStandardize

    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(int(rng.integers(1, 4)), 2, 5)) for _ in range(6)]
    norm = RunningStandardize((2, 5), momentum=0.1).train()
    for b in batches:
        out = norm(torch.tensor(b, dtype=torch.float32, requires_grad=True))
    seen = np.concatenate(batches)
    # cumulative over batches: the mean of the batch means and of the batch second moments
    mean = np.mean([b.mean(0) for b in batches], axis=0)
    var = np.mean([(b ** 2).mean(0) for b in batches], axis=0) - mean ** 2
    np.testing.assert_allclose(norm.mean.numpy(), mean, rtol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), var, rtol=1e-4)
    assert abs(norm.mean.mean().item() - seen.mean()) < 0.5
    out.sum().backward()  # the graph runs through x only
    assert not norm.mean.requires_grad
    norm.eval()
    x = torch.tensor(batches[0], dtype=torch.float32)
    y = norm(x)
    np.testing.assert_allclose(y.numpy(), (batches[0] - mean) / np.sqrt(var + 1e-6), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(norm.mean.numpy(), mean, rtol=1e-5)  # eval mode did not update
    # past 1/momentum batches: the exponential average with the momentum
    norm.train()
    before = norm.mean.clone().numpy()
    for _ in range(10):
        norm(torch.tensor(batches[1], dtype=torch.float32))
    norm(torch.tensor(batches[2], dtype=torch.float32))
    # the first of these was batch 7: m = max(0.1, 1/7) = 1/7, then 1/8, 1/9, 1/10, 0.1 ...
    expect = before
    for i, b in enumerate([batches[1]] * 10 + [batches[2]]):
        m = max(0.1, 1.0 / (7 + i))
        expect = (1 - m) * expect + m * b.mean(0)
    np.testing.assert_allclose(norm.mean.numpy(), expect, rtol=1e-5)


def test_running_standardize_is_bounded_at_batch_size_one():
    """A batch updates the statistics before it is standardised, so at batch size 1 the n-th value lies
    within sqrt(n - 1) standard deviations of the running mean (the cumulative start), however far out
    it is, and the first is exactly 0: no blow-up from a variance estimated on too few samples.  Catches
    the statistics updated after the batch is standardised (the first steps would divide by ~0)."""
    from semismd.model.pose import RunningStandardize

    norm = RunningStandardize((3,), momentum=0.01).train()
    assert torch.equal(norm(torch.tensor([[5.0, -2.0, 7.0]])), torch.zeros(1, 3))
    for n, v in enumerate([5.001, 4.999, 1e4], start=2):
        out = norm(torch.tensor([[v, -2.0 + (v - 5.0), 7.0]]))
        assert out.abs().max() <= math.sqrt(n - 1) + 1e-4, (n, out)
    assert out.abs().max() > 1.0  # the outlier does stand out


def test_the_frames_reach_the_pose_net_target_first():
    """Each level's fusion conv sees [target, source] stacked on channels: swapping the two frames of the
    input swaps the two halves exactly (ST off: per-image features do not depend on the frame index).
    Catches the frames stacked in the wrong order or a camera's frames paired with another camera's."""
    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**SMALL, use_stst=False, use_sam=False)).eval()
    images, K, E = make_batch(1, seed=6)
    a = _pose_inputs(model, images, K, E)["pairs"]
    b = _pose_inputs(model, images.flip(1), K.flip(1), E)["pairs"]
    for l in range(5):
        C = a[l].shape[1] // 2
        torch.testing.assert_close(b[l][:, :C], a[l][:, C:])
        torch.testing.assert_close(b[l][:, C:], a[l][:, :C])
        assert not torch.allclose(a[l][:, :C], a[l][:, C:])  # the frames differ, so the check has teeth
    # and the first half is the target: perturbing camera 3's target changes only the first half of row 3
    poked = images.clone()
    poked[0, 0, 3] = 1.0 - poked[0, 0, 3]
    c = _pose_inputs(model, poked, K, E)["pairs"]
    for l in range(5):
        C = a[l].shape[1] // 2
        assert not torch.equal(c[l][3, :C], a[l][3, :C]) and torch.equal(c[l][3, C:], a[l][3, C:])
        assert torch.equal(c[l][[0, 1, 2, 4, 5]], a[l][[0, 1, 2, 4, 5]])


# --------------------------------------------------------------------------- SAM cost (issue 14)

def test_sam_grid_geometry_against_the_encoders_own_resize():
    """Where each SAM cell lies in the image, measured through the encoders' resize itself: a
    ramp image u (or v) resized and averaged over each cell gives the image coordinate of the
    cell's centre, which sam_cell_intrinsics must map to the cell's index; a mask's cell
    fraction is the fraction of the cell's 16 x 16 px it covers."""
    from semismd.model.sam import sam_cell_fraction, sam_cell_intrinsics, sam_cell_pool

    for (Hh, Ww, g) in ((448, 800, 64), (384, 640, 64), (64, 96, 8), (800, 448, 32)):
        vv, uu = torch.meshgrid(torch.arange(Hh, dtype=torch.float64), torch.arange(Ww, dtype=torch.float64),
                                indexing="ij")
        ones = torch.ones(1, 1, Hh, Ww, dtype=torch.float64)
        cover = sam_cell_pool(ones, g)
        hg, wg = sam_content_grid(Hh, Ww, g)
        full = cover[0, 0, : hg - 1, : wg - 1]  # cells wholly inside the image
        assert torch.allclose(full, torch.ones_like(full)) and (cover[0, 0, hg:] == 0).all()
        cu = (sam_cell_pool(uu[None, None], g) / cover.clamp_min(1e-9))[0, 0, : hg - 1, : wg - 1]
        cv = (sam_cell_pool(vv[None, None], g) / cover.clamp_min(1e-9))[0, 0, : hg - 1, : wg - 1]
        K = torch.tensor([[0.8 * Ww, 0.0, Ww / 2 - 3.0], [0.0, 0.7 * Ww, Hh / 2 + 5.0], [0.0, 0.0, 1.0]],
                         dtype=torch.float64)
        Kc = sam_cell_intrinsics(K, Hh, Ww, g)
        rays = torch.linalg.solve(K, torch.stack([cu.flatten(), cv.flatten(), torch.ones(cu.numel(),
                                                                                          dtype=torch.float64)]))
        cells = Kc @ rays
        jj, ii = torch.meshgrid(torch.arange(hg - 1.0), torch.arange(wg - 1.0), indexing="ij")
        torch.testing.assert_close(cells[0].reshape(hg - 1, wg - 1), ii.double(), atol=2e-3, rtol=0)
        torch.testing.assert_close(cells[1].reshape(hg - 1, wg - 1), jj.double(), atol=2e-3, rtol=0)
    # the left third of a 48 x 96 image (resized 64 x 128: 16-px cells of 12 image px)
    m = torch.zeros(1, 1, 48, 96)
    m[..., :, :36] = 1  # exactly 3 cells wide
    frac = sam_cell_fraction(m, 8)[0, 0]
    assert torch.allclose(frac[:4, :2], torch.ones(4, 2)) and (frac[:4, 4:] == 0).all() and (frac[4:] == 0).all()
    assert ((frac[:4, 3] > 0) & (frac[:4, 3] < 0.02)).all()  # the bilinear resize spreads the edge a little
    torch.testing.assert_close(frac[:4].sum(1), torch.full((4,), 3.0))  # ... and keeps its area


def test_stand_in_content_crop_is_exact_and_leaves_padding_cells_zero():
    """The stand-in's 16-px cells do not overlap: cropping to the content rows (16-px aligned)
    changes nothing on the content cells; the cells not computed are zero."""
    torch.manual_seed(0)
    x = torch.rand(3, 3, 64, 96)
    full = TinySemanticEncoder(crop_to_content=False)
    crop = TinySemanticEncoder()
    assert crop.geometry(64, 96).extent == (96, 128) and full.geometry(64, 96).extent == (128, 128)
    a, b = full(x), crop(x)
    hg, wg = sam_content_grid(64, 96, 8)
    torch.testing.assert_close(b[..., :hg, :wg], a[..., :hg, :wg], rtol=0, atol=1e-6)
    assert (b[..., 6:, :] == 0).all()
    portrait = crop(x.transpose(-1, -2))  # the content columns of a portrait image
    torch.testing.assert_close(portrait[..., :wg, :hg], full(x.transpose(-1, -2))[..., :wg, :hg], rtol=0, atol=1e-6)
    # chunking: the same features in any number of calls
    torch.testing.assert_close(TinySemanticEncoder(chunk=1)(x), b, rtol=0, atol=0)


def test_forward_returns_the_adapters_sam_features_and_skips_pose_on_request():
    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**SMALL, num_cameras=2)).eval()
    images, K, E = make_batch(1, N=2)
    with torch.no_grad():
        out = model(images, K, E)
        depth_only = model(images, K, E, with_pose=False)
        direct = model.sam_features(images.reshape(4, 3, H, W))
    assert out["sam"].shape == (1, 2, 2, 256, 8, 8) and not out["sam"].requires_grad
    torch.testing.assert_close(out["sam"].reshape(4, 256, 8, 8), direct, rtol=0, atol=0)
    assert set(depth_only) == {"disp", "depth", "sam"}
    torch.testing.assert_close(depth_only["depth"][0], out["depth"][0], rtol=0, atol=0)
    assert "sam" not in SemiSMD(ModelConfig(**SMALL, num_cameras=2, use_sam=False)).eval()(images, K, E)


def test_lower_sam_input_size_gives_a_coarser_grid_end_to_end():
    """model.sam_input_size: the stand-in at 64 px (a 4 x 4 grid) trains through the adapter and
    the semantic loss; MobileSAM at 512 px gives a 32 x 32 grid."""
    from semismd.losses import LossConfig, SemiSMDLoss

    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**SMALL, num_cameras=2, sam_input_size=64))
    images, K, E = make_batch(1, N=2)
    out = model(images, K, E)
    assert out["sam"].shape[-2:] == (4, 4)
    batch = {"images": images, "K": K, "E": E}
    total, terms = SemiSMDLoss(LossConfig(use_depth=False, use_curvature=False))(out, batch, model.sam_features)
    total.backward()
    assert float(terms["semantic"]) > 0 and model.adapter.convs[0][0].weight.grad.abs().sum() > 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        enc = MobileSAMEncoder(None, input_size=512)
    assert enc.geometry(448, 800).extent == (512, 512)  # 287 rows -> 448 + the 112-px margin: the whole square
    with torch.no_grad():
        f = enc(torch.rand(1, 3, 448, 800))
    assert f.shape == (1, 256, 32, 32) and f[..., :18, :].abs().sum() > 0
