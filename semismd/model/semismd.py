"""The Semi-SMD network: ResNet-34 -> semantic adapter -> STST -> depth decoder, and the
depth-enhanced joint pose network (paper §III, DESIGN.md §5).

Shapes (docs/ARCHITECTURE.md): images [B,G,N,3,H,W] RGB in [0,1], K [B,G,N,3,3] at
(H, W), E [B,N,4,4] = T_ego_cam; G = 2 (frame 0 target, frame 1 source), N cameras in
the clockwise ring.  H and W must be multiples of 32 (the five levels and the
decoder's skips must line up): anything else is refused with ValueError.
"""
from __future__ import annotations

import math

from dataclasses import asdict, dataclass, field, fields

import torch
import torch.nn as nn

from ..direct_alignment import align_ego_motion, forward_starts
from ..geometry import camera_motion_from_ego, matrix_to_axis_angle, pose_vec_to_mat
from .adapter import SemanticAdapter
from .depth_decoder import NUM_SCALES, DepthDecoder, disp_to_depth
from .pose import POSE_INPUTS, PoseNet
from .resnet import RESNET34_CHANNELS, ResNet34, load_torchvision_resnet34
from .sam import MobileSAMEncoder, SemanticEncoder, TinySemanticEncoder
from .stst import STST

__all__ = ["ModelConfig", "SemiSMD", "image_size_problem", "SIZE_MULTIPLE", "MIN_SIZE"]

#: Input heights and widths must be multiples of this (five levels halve the image five times) ...
SIZE_MULTIPLE = 32
#: ... and at least this: the coarsest level must be 2 pixels wide for the decoder's reflection padding.
MIN_SIZE = 64


def image_size_problem(H: int, W: int) -> str | None:
    """None if the network takes H x W images, else a sentence saying why not and a size that works."""
    if H % SIZE_MULTIPLE == 0 and W % SIZE_MULTIPLE == 0 and H >= MIN_SIZE and W >= MIN_SIZE:
        return None
    near = lambda v: max(MIN_SIZE, round(v / SIZE_MULTIPLE) * SIZE_MULTIPLE)  # noqa: E731
    return (f"image size {H}x{W} (height x width): the network needs a height and width that are multiples of "
            f"{SIZE_MULTIPLE} (its five levels halve them five times) and at least {MIN_SIZE}, e.g. "
            f"{near(H)}x{near(W)}")

_SAM_ENCODERS = ("mobilesam", "tiny")
_DEPTH_HEADS = ("paper", "monodepth2")


@dataclass
class ModelConfig:
    """Configuration of :class:`SemiSMD`; validated on construction (ValueError naming the field)."""

    min_depth: float = 0.1
    """D_min, metres: the smallest depth the model can output (> 0)."""
    max_depth: float = 80.0
    """D_max, metres: the largest depth the model can output (80 nuScenes, 200 DDAD)."""
    init_depth: float | None = 10.0
    """Depth, metres, that the untrained decoder predicts everywhere (set through the bias
    of the disparity convs); None keeps Monodepth2's sigmoid 0.5, i.e. about 2·D_min
    (0.2 m).  With metric LiDAR supervision a start near typical scene depth matters:
    depth = 1/(a + b·sigmoid(x)) is nearly flat in x at 0.2 m, so the depth loss's
    gradient there is ~100x smaller than at 10 m (the paper does not say how it
    initialises)."""
    depth_head: str = "paper"
    """'paper': one full-size inverse-depth map (paper §III-E: the losses are computed on a
    pyramid made from it); 'monodepth2': a sigmoid head at each of 4 scales, each used at
    full resolution by the losses (Monodepth2)."""
    focal_ref: float | None = None
    """Reference focal length as a fraction of the image width (fx / W), or None for no
    focal handling.  When set, depth = clamp(d_ref · (fx/W) / focal_ref, D_min, D_max) per
    image, so a camera with twice the focal length (DDAD CAMERA_01) reports twice the
    depth for the same image content (SurroundDepth's fx / f_ref rule, made
    resolution-independent by dividing by W).  Pixels whose scaled depth leaves
    [D_min, D_max] saturate there."""
    num_layers: int = 5
    """Feature levels of the ResNet-34 encoder (64@/2, 64@/4, 128@/8, 256@/16, 512@/32);
    fixed at 5, present so configs state it."""
    num_cameras: int = 6
    """N, cameras in the ring (the STST position code has one entry per frame and camera)."""
    num_frames: int = 2
    """G, frames per sample; the temporal attention and the pose net pair exactly 2."""
    stst_channels: int = 128
    """C̄: channels inside every STST."""
    stst_height: int = 12
    """H̄: grid height inside every STST (each level is resampled to H̄ x W̄)."""
    stst_width: int = 20
    """W̄: grid width inside every STST; H̄·W̄ is the attention sequence length."""
    stst_heads: int = 4
    """Attention heads in the STST (must divide stst_channels)."""
    use_stst: bool = True
    """ST switch: spatial-temporal attention; off -> identity, no STST parameters."""
    use_sam: bool = True
    """SAM switch: semantic adapter and the frozen SAM encoder (also needed by the
    semantic loss); off -> neither exists and sam_features() raises."""
    use_depth_in_pose: bool = True
    """DM switch: depth-decoder features ⊙ STST features in the pose net; off -> the
    pose net sees STST features only and has no alignment convs."""
    sam_encoder: str = "mobilesam"
    """'mobilesam' (TinyViT-5M, 1024 px, the paper's: [M,256,64,64]) or 'tiny' (small random
    stand-in at MobileSAM's proportions, 128 px: [M,256,8,8], for tests and the CPU demo)."""
    sam_input_size: int | None = None
    """Side of the SAM input square, px (a multiple of 16; the output grid is size/16).  None:
    the encoder's own (1024 MobileSAM, 128 stand-in).  Smaller is an OPTION THAT CHANGES THE
    METHOD (coarser, different features for the adapter and the semantic loss; cost falls
    with the square of the size): e.g. 512 -> a 32 x 32 grid."""
    sam_crop_to_content: bool = True
    """Run the SAM encoder on the image's content rows (plus a margin of its padding) instead
    of the whole padded square (MobileSAM: 784 of 1024 rows for 448x800 and 384x640); the
    content cells then differ from the padded square's by about 2e-5 relative (measured with
    random weights, see semismd.model.sam.MobileSAMEncoder).  False: the padded square, exactly."""
    sam_grad_checkpoint: bool = True
    """Recompute the frozen SAM encoder's activations in backward (the semantic loss's gradient
    through the warped source) instead of keeping them: about one more encoder forward per step
    for several GiB less memory.  Same values either way."""
    sam_chunk: int = 2
    """Images per SAM encoder call (0 = all at once): bounds the transient activation memory
    of the encoder (and of each block recomputed in backward).  Same values either way."""
    sam_checkpoint: str | None = None
    """Path of MobileSAM's mobile_sam.pt (for 'mobilesam').  None: random weights with a
    warning (timing and shape tests only)."""
    resnet_weights: str | None = None
    """Path of a torchvision resnet34 ImageNet state dict; None: random initialisation."""
    pose_max_rotation: float = 0.1
    """Bound of each axis-angle component of the predicted ego motion, radians per frame
    (``max · tanh``): 0.1 rad = 5.7 deg, beyond any car's yaw between adjacent frames at 10 Hz.  An
    unbounded output once ran to hundreds of metres, where every pixel leaves the view and the
    photometric loss is flat (issue 18)."""
    pose_max_translation: float = 4.0
    """Bound of each translation component of the predicted ego motion, metres per frame
    (``max · tanh``): 4 m per frame is 144 km/h at 10 Hz."""
    pose_input: str = "features"
    """'features' (the paper's): the pose net reads the depth-enhanced STST features of every level.
    'pixels': an OPTION THAT CHANGES THE METHOD: a small CNN on each camera's two raw frames
    (Monodepth2's pose input), with the same camera-aware decoder and one ego motion."""
    pose_channels: int = 64
    """P: channels per level after Convs_d in the pose net."""
    pose_correlation_radius: int = 0
    """r > 0: an OPTION THAT CHANGES THE METHOD: the pose net also compares the two frames
    explicitly: at every level, the cosine similarity of each target STST cell with the source
    cells within r cells of it (FlowNetC's cost volume, (2r+1)^2 values per cell), averaged over
    the grid, goes through a linear map of its camera into that camera's pose feature.  0: the
    paper's form (the frames only concatenated).  Only with pose_input='features'."""
    pose_correlation_levels: int = 5
    """With the cost volumes: how many of the five levels they compare, the finest first (5: every
    level, H/2 ... H/32; 2: H/2 and H/4).  At 64x96 the coarse grids (4x6, 2x3) hold few cells within
    r of each other, and a linear read of their profiles added error to the fine levels' (measured,
    docs/benchmarks.md)."""
    pose_refine: str = "direct"
    """'direct' (the default, A DEPARTURE FROM THE PAPER, docs/decisions.md): the motion is refined
    by direct alignment (``semismd.direct_alignment``: Gauss-Newton on the grey-level reprojection
    error of every camera at once, through the predicted target depth, coarse to fine), started from
    the pose net's motion and from ``pose_refine_starts``; the best per pair by its photometric
    residual.  No gradient flows through the alignment: the pose net gets the loss's gradient as if it
    had predicted the aligned motion (straight through), the depth gets it through the warp as before.
    'none' (the paper's form): the motion is the pose net's.  Measured (issue 18, the learning
    benchmark): the paper's pose net predicts one motion for every pair (45 cm/frame held out, what
    the training mean scores); with the alignment 7.6-8.2 cm, and the depth ends lower; with the
    exact depth the alignment alone recovers the synthetic motion to ~1.4 cm/frame."""
    pose_detach_features: bool = False
    """True: an OPTION THAT CHANGES THE METHOD: the pose net reads the encoder/STST and depth-decoder
    features without a gradient back into them, so its loss trains the pose net alone, not the shared
    encoder, STST and depth decoder (the paper trains them jointly).  With ``pose_refine='direct'`` the
    pose net only proposes one of the alignment's starts, and the straight-through gradient it gets is
    that of the aligned motion, not of its own; this keeps that gradient out of the depth.  The values
    of every output are the same either way."""
    pose_refine_levels: int = 4
    """Pyramid levels of the alignment (4: 1/8, 1/4, 1/2, 1 of the image)."""
    pose_refine_iters: int = 5
    """Gauss-Newton steps per pyramid level."""
    pose_refine_starts: list = field(default_factory=lambda: [0.0, 1.0, -1.0])
    """Extra starting motions of the alignment, besides the pose net's: straight along the ego's x
    axis (forward), metres per frame.  Measured (exact depth, 32 held-out pairs): from no motion alone
    4 of 32 pairs moving 1-1.5 m ended in a wrong minimum (23.5 cm mean error); from 0, +1 and -1 m, none
    (1.4 cm)."""

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"ModelConfig.{name}={getattr(self, name)!r}: {why}")

        if not (self.min_depth > 0):
            bad("min_depth", "must be > 0")
        if not (self.max_depth > self.min_depth):
            bad("max_depth", f"must be > min_depth ({self.min_depth})")
        if self.focal_ref is not None and not (self.focal_ref > 0):
            bad("focal_ref", "must be None or > 0 (a focal length as a fraction of the image width)")
        if self.num_layers != 5:
            bad("num_layers", "the ResNet-34 encoder has exactly 5 levels")
        if self.num_frames != 2:
            bad("num_frames", "the temporal attention and the pose net pair exactly 2 frames")
        if self.num_cameras < 2:
            bad("num_cameras", "spatial attention needs at least 2 cameras")
        for name in ("stst_channels", "stst_height", "stst_width", "stst_heads", "pose_channels"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(name, "must be a positive integer")
        if self.stst_channels % self.stst_heads:
            bad("stst_channels", f"must be divisible by stst_heads ({self.stst_heads})")
        for name in ("use_stst", "use_sam", "use_depth_in_pose", "pose_detach_features"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be a bool")
        if self.depth_head not in _DEPTH_HEADS:
            bad("depth_head", f"must be one of {_DEPTH_HEADS}")
        if self.sam_encoder not in _SAM_ENCODERS:
            bad("sam_encoder", f"must be one of {_SAM_ENCODERS}")
        if self.sam_checkpoint is not None and self.sam_encoder != "mobilesam":
            bad("sam_checkpoint", "only the 'mobilesam' encoder loads a checkpoint")
        if self.sam_input_size is not None:
            native = 1024 if self.sam_encoder == "mobilesam" else 128
            v = self.sam_input_size
            if not isinstance(v, int) or isinstance(v, bool) or v % 16 or not (64 <= v <= native):
                bad("sam_input_size", f"must be None or a multiple of 16 in [64, {native}] (the "
                                      f"{self.sam_encoder} encoder's own size is {native})")
        for name in ("sam_crop_to_content", "sam_grad_checkpoint"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "must be a bool")
        if not isinstance(self.sam_chunk, int) or isinstance(self.sam_chunk, bool) or self.sam_chunk < 0:
            bad("sam_chunk", "must be an integer >= 0 (0 = all images in one call)")
        for name in ("pose_max_rotation", "pose_max_translation"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0):
                bad(name, "must be a number > 0")
        if self.pose_input not in POSE_INPUTS:
            bad("pose_input", f"must be one of {POSE_INPUTS}")
        v = self.pose_correlation_radius
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            bad("pose_correlation_radius", "must be an integer >= 0 (0 = off)")
        if v and self.pose_input != "features":
            bad("pose_correlation_radius", "compares feature grids: only with pose_input='features'")
        v = self.pose_correlation_levels
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= self.num_layers:
            bad("pose_correlation_levels", f"must be an integer in [1, {self.num_layers}] (the finest levels compared)")
        if self.pose_refine not in ("none", "direct"):
            bad("pose_refine", "must be 'none' or 'direct'")
        for name in ("pose_refine_levels", "pose_refine_iters"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(name, "must be a positive integer")
        v = self.pose_refine_starts
        if not isinstance(v, (list, tuple)) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                       and math.isfinite(x) for x in v):
            bad("pose_refine_starts", "must be a list of finite numbers (metres forward per frame)")
        if self.init_depth is not None and not (self.min_depth < self.init_depth < self.max_depth):
            bad("init_depth", f"must lie strictly between min_depth and max_depth, got {self.init_depth}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"ModelConfig: unknown fields {unknown}")
        return cls(**d)


class SemiSMD(nn.Module):
    """Surround-camera metric depth and joint ego-motion network.

    Submodules (parameter-name prefixes): ``encoder`` (ResNet-34), ``sam`` (frozen
    semantic encoder, SAM switch), ``adapter`` (SAM switch), ``stst`` (ST switch),
    ``depth_decoder``, ``pose`` (``pose.align`` only with the DM switch).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if not isinstance(cfg, ModelConfig):
            raise TypeError(f"SemiSMD expects a ModelConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        chans = RESNET34_CHANNELS
        self.encoder = ResNet34(with_fc=False)
        if cfg.resnet_weights is not None:
            load_torchvision_resnet34(self.encoder, cfg.resnet_weights)
        self.sam: SemanticEncoder | None = None
        self.adapter: SemanticAdapter | None = None
        if cfg.use_sam:
            if cfg.sam_encoder == "mobilesam":
                self.sam = MobileSAMEncoder(cfg.sam_checkpoint, input_size=cfg.sam_input_size or 1024,
                                            crop_to_content=cfg.sam_crop_to_content, chunk=cfg.sam_chunk,
                                            grad_checkpoint=cfg.sam_grad_checkpoint)
            else:
                self.sam = TinySemanticEncoder(input_size=cfg.sam_input_size or 128,
                                               crop_to_content=cfg.sam_crop_to_content, chunk=cfg.sam_chunk)
            self.adapter = SemanticAdapter(chans)
        self.stst: nn.ModuleList | None = None
        if cfg.use_stst:
            self.stst = nn.ModuleList([STST(c, cfg.stst_channels, cfg.stst_height, cfg.stst_width, cfg.stst_heads,
                                            cfg.num_frames, cfg.num_cameras) for c in chans])
        self.depth_decoder = DepthDecoder(chans, num_outputs=1 if cfg.depth_head == "paper" else NUM_SCALES)
        if cfg.init_depth is not None:
            # inverse of disp_to_depth's map at the reference focal length: sigmoid(bias) = s0
            s0 = (1 / cfg.init_depth - 1 / cfg.max_depth) / (1 / cfg.min_depth - 1 / cfg.max_depth)
            for conv in self.depth_decoder.dispconv:
                nn.init.constant_(conv.bias, math.log(s0 / (1 - s0)))
        self.pose = PoseNet(chans, self.depth_decoder.level_feature_channels if cfg.use_depth_in_pose else None,
                            num_frames=cfg.num_frames, pose_channels=cfg.pose_channels,
                            max_rotation=cfg.pose_max_rotation, max_translation=cfg.pose_max_translation,
                            pose_input=cfg.pose_input, correlation_radius=cfg.pose_correlation_radius,
                            num_cameras=cfg.num_cameras, correlation_levels=cfg.pose_correlation_levels)

    def sam_features(self, images: torch.Tensor) -> torch.Tensor:
        """images [M,3,H,W] RGB in [0,1] -> frozen semantic features [M,256,g,g] (g = 64 for
        MobileSAM; the content cells top-left, see semismd.model.sam).

        Differentiable with respect to ``images`` (the SAM weights are frozen), so the
        semantic loss can push gradients through a warped image into depth and pose.
        """
        if self.sam is None:
            raise RuntimeError("SemiSMD.sam_features: the model was built with use_sam=False (no SAM encoder)")
        return self.sam(images)

    def _check_inputs(self, images: torch.Tensor, K: torch.Tensor, E: torch.Tensor,
                      ego_body: torch.Tensor | None = None) -> None:
        cfg = self.cfg
        if images.dim() != 6 or images.shape[3] != 3:
            raise ValueError(f"SemiSMD: images must be [B,G,N,3,H,W], got {tuple(images.shape)}")
        B, G, N, _, H, W = images.shape
        if (G, N) != (cfg.num_frames, cfg.num_cameras):
            raise ValueError(f"SemiSMD: images have G={G}, N={N}; the model is built for "
                             f"G={cfg.num_frames}, N={cfg.num_cameras}")
        problem = image_size_problem(H, W)
        if problem:
            raise ValueError(f"SemiSMD: {problem}; resize or crop the input")
        if K.shape != (B, G, N, 3, 3):
            raise ValueError(f"SemiSMD: K must be [B={B},G={G},N={N},3,3], got {tuple(K.shape)}")
        if E.shape != (B, N, 4, 4):
            raise ValueError(f"SemiSMD: E must be [B={B},N={N},4,4], got {tuple(E.shape)}")
        if ego_body is not None and ego_body.shape != (B, N, 1, H, W):
            raise ValueError(f"SemiSMD: ego_body must be [B={B},N={N},1,H={H},W={W}] (the batch's occ), "
                             f"got {tuple(ego_body.shape)}")
        lo, hi = torch.aminmax(images.detach())
        if lo < -1e-3 or hi > 1 + 1e-3:
            raise ValueError(f"SemiSMD: images must be RGB in [0,1], got values in [{lo.item():.3g}, {hi.item():.3g}]")

    def _refine_pose(self, axisangle: torch.Tensor, translation: torch.Tensor, images: torch.Tensor,
                     depth: torch.Tensor, K: torch.Tensor, E: torch.Tensor,
                     ego_body: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``pose_refine='direct'``: the pose net's (axisangle, translation) [B,3] -> the aligned motion's,
        each component clamped to the pose bounds, with the pose net's gradient (straight through).
        depth: the predicted [B,G,N,1,H,W] metres (frame 0, the target's, is used, without gradient).
        ego_body: [B,N,1,H,W] 1 = the ego vehicle's body (``occ``), pixels the alignment does not read.
        A pair whose alignment fails (not finite) keeps the pose net's motion."""
        cfg = self.cfg
        B = axisangle.shape[0]
        T_net = pose_vec_to_mat(axisangle.detach().double(), translation.detach().double())
        starts = [T_net] + forward_starts(B, cfg.pose_refine_starts, images.device)
        valid = None if ego_body is None else ego_body.detach()[:, :, 0] < 0.5
        T, _ = align_ego_motion(images[:, 0], images[:, 1], depth[:, 0, :, 0].detach(), K[:, 0], K[:, 1], E,
                                starts, levels=cfg.pose_refine_levels, iters=cfg.pose_refine_iters, valid=valid)
        aa = matrix_to_axis_angle(T[:, :3, :3]).clamp(-cfg.pose_max_rotation, cfg.pose_max_rotation)
        t = T[:, :3, 3].clamp(-cfg.pose_max_translation, cfg.pose_max_translation)
        ok = (torch.isfinite(aa).all(-1) & torch.isfinite(t).all(-1))[:, None]
        aa = torch.where(ok, aa.float(), axisangle.detach())
        t = torch.where(ok, t.float(), translation.detach())
        return aa + (axisangle - axisangle.detach()), t + (translation - translation.detach())

    def forward(self, images: torch.Tensor, K: torch.Tensor, E: torch.Tensor, with_pose: bool = True,
                ego_body: torch.Tensor | None = None) -> dict:
        """images [B,G,N,3,H,W] in [0,1], K [B,G,N,3,3], E [B,N,4,4] (T_ego_cam) -> dict:

        * ``disp``: list of [B,G,N,1,H/2^s,W/2^s] sigmoid disparity (float32): one full-size map
          (s = 0, ``depth_head='paper'``) or s = 0..3 (``'monodepth2'``);
        * ``depth``: same shapes, metric depth in [min_depth, max_depth] metres (float32);
        * ``axisangle``, ``translation``: [B,3] ego motion T_src_tgt (target ego -> source ego);
        * ``T_src_tgt``: [B,4,4]; ``T_cam``: [B,N,4,4] = inv(E) @ T_src_tgt @ E (float32);
        * ``sam`` (SAM switch): [B,G,N,256,g,g] the frozen semantic features of the inputs,
          without a graph, which the semantic loss reuses for the target frame.

        ``with_pose=False`` (inference of depth only) skips the pose network: the dict then has
        only ``disp`` and ``depth`` (and ``sam``), which do not depend on it.  ``ego_body`` [B,N,1,H,W]
        (optional, the batch's ``occ``; 1 = the ego vehicle's own body): the direct alignment
        (``pose_refine='direct'``) does not read those pixels; nothing else uses it.
        """
        self._check_inputs(images, K, E, ego_body)
        cfg = self.cfg
        B, G, N, _, H, W = images.shape
        M = B * G * N
        flat = images.reshape(M, 3, H, W)
        feats = self.encoder(flat)
        seg = None
        if self.adapter is not None:
            with torch.no_grad():  # frozen and its input needs no gradient here: keep no activations
                seg = self.sam(flat)
            feats = self.adapter(feats, seg, (H, W))
        if self.stst is not None:
            feats = [m(f.reshape(B, G, N, *f.shape[1:])).reshape(f.shape) for m, f in zip(self.stst, feats)]
        disps, dec_feats = self.depth_decoder(feats)
        focal_scale = None
        if cfg.focal_ref is not None:
            focal_scale = (K[..., 0, 0].float() / W / cfg.focal_ref).reshape(M)
        disp_out, depth_out = [], []
        for d in disps:
            d = d.float()
            depth = disp_to_depth(d, cfg.min_depth, cfg.max_depth, focal_scale)
            disp_out.append(d.reshape(B, G, N, *d.shape[1:]))
            depth_out.append(depth.reshape(B, G, N, *depth.shape[1:]))
        extra = {} if seg is None else {"sam": seg.reshape(B, G, N, *seg.shape[1:])}
        if not with_pose:
            return {"disp": disp_out, "depth": depth_out, **extra}
        pose_feats, pose_dec = feats, (dec_feats if cfg.use_depth_in_pose else None)
        if cfg.pose_detach_features:
            pose_feats = [f.detach() for f in pose_feats]
            pose_dec = None if pose_dec is None else [f.detach() for f in pose_dec]
        axisangle, translation = self.pose(pose_feats, pose_dec, E, (H, W),
                                           images=images if cfg.pose_input == "pixels" else None)
        with torch.autocast(device_type=images.device.type, enabled=False):
            axisangle, translation = axisangle.float(), translation.float()
            if cfg.pose_refine == "direct":
                axisangle, translation = self._refine_pose(axisangle, translation, images, depth_out[0], K, E,
                                                           ego_body)
            T_src_tgt = pose_vec_to_mat(axisangle, translation)
            T_cam = camera_motion_from_ego(T_src_tgt, E.float())
        return {"disp": disp_out, "depth": depth_out, "axisangle": axisangle, "translation": translation,
                "T_src_tgt": T_src_tgt, "T_cam": T_cam, **extra}
