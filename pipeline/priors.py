"""World-model priors computed at shard-build time: relative inverse depth and sky mask.

* Depth: Depth Anything V2 (``transformers`` ``DepthAnythingForDepthEstimation``);
  its output is a relative inverse depth (disparity-like, larger = nearer),
  resized to the image and normalised per image to [0, 1] by min-max, stored
  as the ``prior`` member.
* Sky: SegFormer trained on Cityscapes (``SegformerForSemanticSegmentation``);
  logits upsampled to the image, arg-max, compared with the id whose label in
  the checkpoint's ``config.id2label`` is "sky" (10 in Cityscapes' train ids),
  stored as the ``sky`` member.

Both load from local directories only (``from_pretrained(dir,
local_files_only=True)``); the checkpoints are checked (config, weights, image
processor config, model type, the "sky" label) when ``WorldModelPriors`` is
constructed, before any sample is built.  Preprocessing is each checkpoint's
own image processor (the PIL backend: torchvision is not part of this stack);
the networks run batched, on the GPU when there is one.
"""
from __future__ import annotations

import json
import os

import numpy as np

from pipeline.schema import FramePair

DEPTH_MODEL_TYPE = "depth_anything"
SKY_MODEL_TYPE = "segformer"
_WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin",
                 "pytorch_model.bin.index.json")


class PriorCheckpointError(ValueError):
    """A world-model checkpoint directory is missing or is not the expected model."""


def check_checkpoint(model_dir: str, model_type: str, role: str) -> dict:
    """Check a local transformers checkpoint; return its config.json as a dict.

    role names the command-line option in errors ("--depth-model", "--sky-model").
    """
    if not model_dir:
        raise PriorCheckpointError(f"{role}: no checkpoint directory given")
    if not os.path.isdir(model_dir):
        raise PriorCheckpointError(f"{role} {model_dir}: not a directory")
    cfg_path = os.path.join(model_dir, "config.json")
    if not os.path.isfile(cfg_path):
        raise PriorCheckpointError(f"{role} {model_dir}: config.json missing (not a transformers checkpoint)")
    try:
        with open(cfg_path) as f:
            cfg = json.load(f)
    except ValueError as e:
        raise PriorCheckpointError(f"{cfg_path}: not valid JSON ({e})") from None
    if cfg.get("model_type") != model_type:
        raise PriorCheckpointError(f"{cfg_path}: model_type is {cfg.get('model_type')!r}, {role} needs {model_type!r}")
    if not any(os.path.isfile(os.path.join(model_dir, w)) for w in _WEIGHT_FILES):
        raise PriorCheckpointError(f"{role} {model_dir}: no weights file (one of {list(_WEIGHT_FILES)})")
    if not os.path.isfile(os.path.join(model_dir, "preprocessor_config.json")):
        raise PriorCheckpointError(f"{role} {model_dir}: preprocessor_config.json (the image processor) missing")
    return cfg


def sky_label_id(id2label: dict, where: str, label: str = "sky") -> int:
    """The class id whose label is ``label`` (case-insensitive) in a config's id2label."""
    ids = [int(i) for i, name in id2label.items() if str(name).strip().lower() == label]
    if len(ids) != 1:
        raise PriorCheckpointError(f"{where}: id2label has {len(ids)} entries named {label!r} (needs exactly one); "
                                   f"labels: {sorted(set(map(str, id2label.values())))[:20]}")
    return ids[0]


def normalise_per_image(x):
    """torch [M,H,W] -> per-image min-max to [0, 1]; a constant image becomes 0 (no relative information)."""
    flat = x.reshape(x.shape[0], -1)
    lo = flat.min(dim=1).values.view(-1, 1, 1)
    hi = flat.max(dim=1).values.view(-1, 1, 1)
    span = hi - lo
    return ((x - lo) / span.clamp_min(1e-12)) * (span > 1e-12)


class WorldModelPriors:
    """Depth Anything V2 + SegFormer-sky on batches of RGB images.

    depth_model_dir / sky_model_dir  local checkpoint directories (checked here, loaded on first use)
    device                           'cuda' / 'cpu' / None = cuda when available
    batch_size                       images per forward pass

    ``priors(images uint8 [M,H,W,3] RGB) -> (prior float32 [M,H,W] in [0,1], sky bool [M,H,W])``

    Picklable: the networks are not pickled, each process loads its own copy.
    """

    def __init__(self, depth_model_dir: str, sky_model_dir: str, device: str | None = None, batch_size: int = 12):
        self.depth_model_dir = os.path.abspath(depth_model_dir) if depth_model_dir else depth_model_dir
        self.sky_model_dir = os.path.abspath(sky_model_dir) if sky_model_dir else sky_model_dir
        check_checkpoint(self.depth_model_dir, DEPTH_MODEL_TYPE, "--depth-model")
        sky_cfg = check_checkpoint(self.sky_model_dir, SKY_MODEL_TYPE, "--sky-model")
        self.sky_id = sky_label_id(sky_cfg.get("id2label", {}), os.path.join(self.sky_model_dir, "config.json"))
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self.device = device
        self._models = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_models"] = None
        return state

    def _load(self):
        import torch
        from transformers import AutoImageProcessor, AutoModelForDepthEstimation, AutoModelForSemanticSegmentation

        device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
        try:
            depth_proc = AutoImageProcessor.from_pretrained(self.depth_model_dir, local_files_only=True)
            depth_net = AutoModelForDepthEstimation.from_pretrained(self.depth_model_dir, local_files_only=True)
            sky_proc = AutoImageProcessor.from_pretrained(self.sky_model_dir, local_files_only=True)
            sky_net = AutoModelForSemanticSegmentation.from_pretrained(self.sky_model_dir, local_files_only=True)
        except (OSError, ValueError) as e:
            raise PriorCheckpointError(f"loading {self.depth_model_dir} / {self.sky_model_dir} failed: {e}") from None
        if getattr(depth_proc, "do_pad", False):
            # Padding would shift the prediction against the image; Depth Anything's processors do not pad.
            raise PriorCheckpointError(f"{self.depth_model_dir}/preprocessor_config.json: do_pad=true is not supported")
        self._models = (torch.device(device), depth_proc, depth_net.to(device).eval(), sky_proc,
                        sky_net.to(device).eval())
        return self._models

    def check_loadable(self) -> None:
        """Load both networks now (so a broken checkpoint fails before any work)."""
        if self._models is None:
            self._load()

    def release(self) -> None:
        """Drop the loaded networks (they load again on the next call)."""
        self._models = None

    def __call__(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch
        import torch.nn.functional as F

        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(f"WorldModelPriors: images must be uint8 [M,H,W,3], got {images.dtype} {images.shape}")
        device, depth_proc, depth_net, sky_proc, sky_net = self._models or self._load()
        h, w = images.shape[1:3]
        priors, skies = [], []
        with torch.inference_mode():
            for i in range(0, len(images), self.batch_size):
                batch = list(images[i:i + self.batch_size])
                x = depth_proc(images=batch, return_tensors="pt")["pixel_values"].to(device, torch.float32)
                d = depth_net(pixel_values=x).predicted_depth.float()  # [B,h',w'] relative inverse depth
                d = F.interpolate(d[:, None], size=(h, w), mode="bilinear", align_corners=False)[:, 0]
                priors.append(normalise_per_image(d).cpu().numpy().astype(np.float32))
                x = sky_proc(images=batch, return_tensors="pt")["pixel_values"].to(device, torch.float32)
                logits = sky_net(pixel_values=x).logits.float()  # [B,C,h'/4,w'/4]
                logits = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
                skies.append((logits.argmax(dim=1) == self.sky_id).cpu().numpy())
        return np.concatenate(priors), np.concatenate(skies)


class SourceWithPriors:
    """A ``ShardSource`` whose frame pairs also carry the ``prior`` and ``sky`` members.

    All 12 images of a pair go through the networks as one batch (``priors.batch_size`` permitting).
    """

    def __init__(self, source, priors: WorldModelPriors):
        self.source = source
        self.priors = priors
        self.name = source.name
        self.version = source.version

    def specs(self) -> list:
        return self.source.specs()

    def build(self, spec) -> FramePair:
        fp = self.source.build(spec)
        g, n, h, w, _ = fp.images.shape
        prior, sky = self.priors(fp.images.reshape(g * n, h, w, 3))
        fp.prior = prior.reshape(g, n, h, w)
        fp.sky = sky.reshape(g, n, h, w)
        fp.extra = {**fp.extra, "prior_models": {"depth": os.path.basename(self.priors.depth_model_dir),
                                                 "sky": os.path.basename(self.priors.sky_model_dir)}}
        return fp
