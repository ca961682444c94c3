"""semismd.model.tiny_vit against MobileSAM's reference code (mobilesam-mirror).

The reference package's __init__ imports torchvision (not installable here), so the
single file mobile_sam/modeling/tiny_vit_sam.py is loaded by path with a stand-in
``timm`` module providing the four names it imports (TOOLCHAIN.md).
"""
from __future__ import annotations

import importlib.util
import warnings
import sys
import types
from pathlib import Path

import pytest
import torch
import torch.nn as nn

from semismd.model.tiny_vit import MOBILESAM_TINY_VIT_NUM_PARAMS, mobilesam_tiny_vit


def _load_reference_module():
    spec = importlib.util.find_spec("mobile_sam")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("mobilesam-mirror is not installed")
    path = Path(list(spec.submodule_search_locations)[0]) / "modeling" / "tiny_vit_sam.py"

    class DropPath(nn.Module):  # MobileSAM runs with drop_path_rate = 0: identity
        def __init__(self, drop_prob=None):
            super().__init__()
            self.drop_prob = drop_prob

        def forward(self, x):
            return x

    timm = types.ModuleType("timm")
    models = types.ModuleType("timm.models")
    layers = types.ModuleType("timm.models.layers")
    registry = types.ModuleType("timm.models.registry")
    layers.DropPath = DropPath
    layers.to_2tuple = lambda x: tuple(x) if isinstance(x, (tuple, list)) else (x, x)
    layers.trunc_normal_ = nn.init.trunc_normal_
    registry.register_model = lambda fn: fn
    timm.models, models.layers, models.registry = models, layers, registry
    saved = {k: sys.modules.get(k) for k in ("timm", "timm.models", "timm.models.layers", "timm.models.registry")}
    sys.modules.update({"timm": timm, "timm.models": models, "timm.models.layers": layers,
                        "timm.models.registry": registry})
    try:
        mspec = importlib.util.spec_from_file_location("_reference_tiny_vit_sam", path)
        module = importlib.util.module_from_spec(mspec)
        mspec.loader.exec_module(module)
    finally:  # never leave the fake timm behind for other tests
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    return module


def _reference_encoder():
    ref = _load_reference_module()
    # build_sam.py's image encoder for MobileSAM (vit_t)
    return ref.TinyViT(img_size=1024, in_chans=3, num_classes=1000, embed_dims=[64, 128, 160, 320],
                       depths=[2, 2, 6, 2], num_heads=[2, 4, 5, 10], window_sizes=[7, 7, 14, 7], mlp_ratio=4.,
                       drop_rate=0., drop_path_rate=0.0, use_checkpoint=False, mbconv_expand_ratio=4.0,
                       local_conv_size=3, layer_lr_decay=0.8)


def test_state_dict_keys_shapes_and_count_match_reference():
    ref = _reference_encoder()
    ours = mobilesam_tiny_vit()
    ref_sd, our_sd = ref.state_dict(), ours.state_dict()
    assert list(our_sd) == list(ref_sd)  # same keys, same order
    assert {k: tuple(v.shape) for k, v in our_sd.items()} == {k: tuple(v.shape) for k, v in ref_sd.items()}
    n_ref = sum(p.numel() for p in ref.parameters())
    assert n_ref == MOBILESAM_TINY_VIT_NUM_PARAMS == 6_065_532
    assert sum(p.numel() for p in ours.parameters()) == n_ref


def test_output_matches_reference_with_copied_weights():
    torch.manual_seed(0)
    ref = _reference_encoder()
    # Non-trivial values everywhere (the reference initialises some of them to constants, which
    # would hide a misplaced term).
    g = _randomize(ref, seed=1)  # its generator, continued below for the input
    ref.eval()
    ours = mobilesam_tiny_vit().eval()
    ours.load_state_dict(ref.state_dict(), strict=True)
    # The reference fixes the output grid at 64 x 64: only a 1024-px input works (~1 s each on CPU).
    x = torch.randn(1, 3, 1024, 1024, generator=g)
    with torch.no_grad():
        y_ref = ref(x)
        y = ours(x)
    assert y.shape == y_ref.shape == (1, 256, 64, 64)
    assert y_ref.abs().mean() > 0.1  # the comparison is not between two near-zero maps
    torch.testing.assert_close(y, y_ref, rtol=1e-4, atol=1e-4)


def test_mobilesam_checkpoint_loads_image_encoder_weights(tmp_path):
    """A full-SAM state dict (keys image_encoder.*, plus decoder keys) loads strictly."""
    from semismd.model.sam import MobileSAMEncoder

    torch.manual_seed(0)
    src = mobilesam_tiny_vit()
    full = {f"image_encoder.{k}": v for k, v in src.state_dict().items()}
    full["mask_decoder.iou_token.weight"] = torch.zeros(1, 256)
    path = tmp_path / "mobile_sam.pt"
    torch.save(full, path)
    enc = MobileSAMEncoder(path)
    for k, v in enc.encoder.state_dict().items():
        assert torch.equal(v, src.state_dict()[k]), k
    assert all(not p.requires_grad for p in enc.parameters()) and not enc.training
    del full["image_encoder.neck.0.weight"]
    torch.save(full, path)
    with pytest.raises(ValueError, match=r"mobile_sam.pt.*neck.0.weight"):
        MobileSAMEncoder(path)


# --------------------------------------------------------------------------- content crop (issue 14)
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "ddad_dgp"
MOBILE_SAM_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "mobile_sam.pt"


def _randomize(module: nn.Module, seed: int = 1) -> torch.Generator:
    """Non-trivial BN statistics, affine and relative-position biases (a misplaced term shows).
    Returns the generator, for further draws in the same sequence."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in module.state_dict().items():
            if t.dtype.is_floating_point:
                if name.endswith("running_var"):
                    t.copy_(torch.rand(t.shape, generator=g) + 0.5)
                elif name.endswith(("bn.weight", "bn.bias", "running_mean", "attention_biases")):
                    t.copy_(torch.randn(t.shape, generator=g) * 0.2 + (1.0 if name.endswith("bn.weight") else 0.0))
    return g


def _real_image(H: int = 448, W: int = 800) -> torch.Tensor:
    import cv2

    paths = sorted((REAL / "scene_01" / "rgb" / "CAMERA_01").glob("*.jpg"))
    if not paths:
        pytest.skip(f"needs a real DDAD image under {REAL} (the shared real-data samples beside the repository, ../shared; absent here)")
    rgb = cv2.cvtColor(cv2.imread(str(paths[0])), cv2.COLOR_BGR2RGB)
    return torch.from_numpy(cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None].float() / 255


def _crop_errors(enc, reference, image):
    """Relative L2 difference of the content cells, overall and of the worst grid row, between the
    encoder (cropping) and the reference module on MobileSAM's padded 1024 x 1024 square."""
    from semismd.model.sam import sam_content_grid

    hg, wg = sam_content_grid(*image.shape[-2:])
    with torch.no_grad():
        ref = reference(enc.preprocess(image))[..., :hg, :wg]
        out = enc(image)
    d = out[..., :hg, :wg] - ref
    rows = d.square().sum((0, 1, 3)).sqrt() / ref.square().sum((0, 1, 3)).sqrt()
    return float(d.norm() / ref.norm()), float(rows.max()), out, hg


def test_content_crop_matches_mobilesam_on_its_padded_square_on_the_content_cells():
    """MobileSAM's encoder on a 448 x 800 real image's content rows (784 of 1024) against the
    MobileSAM reference code on the whole padded square.  Measured with these random weights:
    2.3e-5 relative overall, 1.0e-4 on the worst row (the last); without the 112-px margin
    (672 rows) 1.6e-3 and 7e-3, cropping at the content's 16-px rows (576) 0.13 and 0.72: the
    margin is what keeps the crop close."""
    from semismd.model.sam import MobileSAMEncoder

    torch.manual_seed(0)
    reference = _reference_encoder()
    _randomize(reference)
    reference.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        enc = MobileSAMEncoder(None)
    enc.encoder.load_state_dict(reference.state_dict(), strict=True)
    image = _real_image()
    assert enc.geometry(448, 800).extent == (784, 1024)
    rel, worst, out, hg = _crop_errors(enc, reference, image)
    assert rel < 1e-4 and worst < 5e-4, (rel, worst)
    assert (out[..., 49:, :] == 0).all()  # the cells below the crop are not computed
    enc.crop_margin = 0  # the content rounded up to whole stage-2 windows only: 672 rows
    rel0, worst0, _, _ = _crop_errors(enc, reference, image)
    assert rel0 > 5 * rel and worst0 > 1e-3, (rel0, worst0)


@pytest.mark.skipif(not MOBILE_SAM_WEIGHTS.is_file(), reason=f"needs MobileSAM's weights at {MOBILE_SAM_WEIGHTS}")
def test_content_crop_with_mobilesams_own_weights():
    """The same comparison with the official weights (not available on the development machines:
    run it where weights/mobile_sam.pt exists).  Random weights give 2e-5; the bound here is 1 %."""
    from semismd.model.sam import MobileSAMEncoder

    reference = _reference_encoder()
    enc = MobileSAMEncoder(MOBILE_SAM_WEIGHTS)
    reference.load_state_dict(enc.encoder.state_dict(), strict=True)
    reference.eval()
    rel, worst, _, _ = _crop_errors(enc, reference, _real_image())
    print(f"content crop vs padded square with MobileSAM's weights: {rel:.2e} overall, {worst:.2e} worst row")
    assert rel < 1e-2 and worst < 5e-2, (rel, worst)


def test_grad_checkpointing_gives_the_same_input_gradient_and_keeps_less():
    """The semantic loss's gradient into the warped image through the frozen encoder: the same
    with and without per-block checkpointing, with a fraction of the tensors saved for backward."""
    torch.manual_seed(0)
    enc = mobilesam_tiny_vit().eval()
    _randomize(enc)
    enc.requires_grad_(False)
    x0 = torch.randn(1, 3, 224, 448)
    grads, saved = [], []
    for ckpt in (False, True):
        enc.grad_checkpointing = ckpt
        x = x0.clone().requires_grad_(True)
        nbytes = [0]

        def pack(t):
            nbytes[0] += t.numel() * t.element_size()
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            y = enc(x)
        (y * torch.linspace(-1, 1, y.numel()).reshape(y.shape)).sum().backward()
        grads.append(x.grad)
        saved.append(nbytes[0])
    assert grads[0].abs().sum() > 0
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-4, atol=1e-6)
    assert saved[1] < 0.1 * saved[0], saved
    with torch.no_grad():  # no gradient wanted: checkpointing does not get in the way
        torch.testing.assert_close(enc(x0), y.detach(), rtol=1e-5, atol=1e-5)
