"""ResNet-34 in plain PyTorch, with torchvision's ``resnet34`` state-dict keys and shapes.

torchvision cannot be installed beside this torch (docs: TOOLCHAIN.md), so the network
is written out here; the parameter and buffer names follow torchvision exactly
(``conv1``, ``bn1``, ``layer{1..4}.{i}.conv{1,2}``, ``bn{1,2}``, ``downsample.{0,1}``,
``fc``) so an ImageNet state dict saved by torchvision loads from a local file.

The encoder used by Semi-SMD has no ``fc`` (an unused layer would receive no gradient
and force DDP's find_unused_parameters); :func:`load_torchvision_resnet34` still checks
the file against the full torchvision key set, fc included, and then drops fc.
"""
from __future__ import annotations

import os

import torch
import torch.nn as nn

__all__ = ["ResNet34", "RESNET34_CHANNELS", "RESNET34_TORCHVISION_NUM_PARAMS",
           "torchvision_resnet34_shapes", "load_torchvision_resnet34"]

#: Channels of the L = 5 feature levels (strides 2, 4, 8, 16, 32).
RESNET34_CHANNELS = (64, 64, 128, 256, 512)
#: torchvision.models.resnet34() parameter count, fc (512x1000 + 1000) included.
RESNET34_TORCHVISION_NUM_PARAMS = 21_797_672
_BLOCKS = (3, 4, 6, 3)
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    """torchvision's BasicBlock: two 3x3 convs + identity (or 1x1-conv projection) skip."""

    def __init__(self, in_ch: int, out_ch: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False),
                                            nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet34(nn.Module):
    """ResNet-34 feature pyramid.

    ``forward(images [M, 3, H, W] in [0, 1]) -> list of 5 features``:
    ``[M,64,H/2,W/2], [M,64,H/4,W/4], [M,128,H/8,W/8], [M,256,H/16,W/16], [M,512,H/32,W/32]``
    (level 0 is conv1+bn1+relu, levels 1..4 are layer1..layer4, as in Monodepth2).
    ImageNet mean/std normalisation happens inside, so callers pass plain [0, 1] RGB.

    ``with_fc=True`` adds torchvision's classifier head (avgpool + fc, 1000 classes) so the
    module is parameter-for-parameter torchvision's resnet34 (21,797,672 parameters);
    ``classify()`` runs it.  Semi-SMD uses ``with_fc=False``.
    """

    def __init__(self, with_fc: bool = False):
        super().__init__()
        self.register_buffer("imagenet_mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("imagenet_std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = 64
        for i, (blocks, out_ch) in enumerate(zip(_BLOCKS, RESNET34_CHANNELS[1:]), start=1):
            stride = 1 if i == 1 else 2
            layer = [BasicBlock(in_ch, out_ch, stride)] + [BasicBlock(out_ch, out_ch, 1) for _ in range(blocks - 1)]
            setattr(self, f"layer{i}", nn.Sequential(*layer))
            in_ch = out_ch
        self.fc = nn.Linear(512, 1000) if with_fc else None
        # torchvision's initialisation (kaiming fan_out for convs, BN weight 1 / bias 0).
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"ResNet34: images must be [M, 3, H, W], got {tuple(images.shape)}")
        x = (images - self.imagenet_mean) / self.imagenet_std
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]

    def classify(self, images: torch.Tensor) -> torch.Tensor:
        """ImageNet logits [M, 1000] (only with ``with_fc=True``)."""
        if self.fc is None:
            raise RuntimeError("ResNet34.classify needs with_fc=True")
        f4 = self.forward(images)[-1]
        return self.fc(torch.flatten(f4.mean(dim=(2, 3), keepdim=True), 1))


def torchvision_resnet34_shapes() -> dict[str, tuple[int, ...]]:
    """Key -> shape of every entry of torchvision's resnet34 state dict (fc included)."""
    with torch.device("meta"):
        ref = ResNet34(with_fc=True)
    return {k: tuple(v.shape) for k, v in ref.state_dict().items()}


def load_torchvision_resnet34(encoder: ResNet34, path: str | os.PathLike) -> None:
    """Load a torchvision resnet34 state dict file (``torch.save(model.state_dict())``).

    The file must hold exactly torchvision's keys with torchvision's shapes (fc
    included); anything else raises ValueError naming the file and the keys.  fc is
    dropped when ``encoder`` has none.  A dict wrapping the weights under
    ``"state_dict"`` or ``"model"`` is accepted.  Never unpickles arbitrary objects
    (``weights_only=True``).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"ResNet-34 weights file not found: {path}")
    sd = torch.load(path, map_location="cpu", weights_only=True)
    for wrapper in ("state_dict", "model"):
        if isinstance(sd, dict) and wrapper in sd and isinstance(sd[wrapper], dict):
            sd = sd[wrapper]
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(sd).__name__}")
    expected = torchvision_resnet34_shapes()
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    if missing or unexpected:
        raise ValueError(f"{path}: not a torchvision resnet34 state dict; missing keys {missing[:8]}"
                         f"{'...' if len(missing) > 8 else ''}, unexpected keys {unexpected[:8]}"
                         f"{'...' if len(unexpected) > 8 else ''}")
    bad = [f"{k}: {tuple(sd[k].shape)} != {s}" for k, s in expected.items() if tuple(sd[k].shape) != s]
    if bad:
        raise ValueError(f"{path}: shape mismatch for torchvision resnet34 keys: {bad[:8]}")
    if encoder.fc is None:
        sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    encoder.load_state_dict(sd, strict=True)
