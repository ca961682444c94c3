"""Run a trained network: colourised depth, 16-bit metric depth and a fused point cloud per frame.

    python jobs/infer.py --run runs/ddad/NAME --shards shards/ddad --split val [--limit 20] --out out/
    python jobs/infer.py --run runs/ddad/NAME --shards shards/ddad/val [--limit 20] --out out/
    python jobs/infer.py --checkpoint exports/ddad-best --images my_frame/ [--size 448x800] --out out/

Per frame (a shard sample's key, or the --images folder's name), in ``--out/<key>/``:

* ``<CAMERA>_depth.png``: predicted depth, colourised on a fixed log scale with a colour bar in metres;
* ``<CAMERA>_depth16.png``: metric depth as a 16-bit PNG, value / 256 = metres (0 = none);
* ``mosaic.png``: the six cameras in ring order: images, depth (and LiDAR error when the shards
  have LiDAR), each with its colour bar;
* ``cloud.ply``: one coloured point cloud in the ego frame (x forward, y left, z up, metres) from
  all six cameras (binary PLY: x y z, red green blue, camera = ring index), without ego-body,
  sky and saturated (>= --cloud-max-depth) pixels; every --cloud-stride-th pixel.

With shards the images are the shards' (the network's size); with --images they are resized to
--size for the network and the depth pictures are resized back to the input size.  The folder
layout of --images (six images and calibration.json) is in docs/evaluation.md.  Only the depth path of
the network runs (no pose head, no losses, torch.inference_mode).  Bad input (unknown run, no
complete checkpoint, shards of another dataset, camera ring or depth range, a bad calibration)
is refused before anything is written (exit 2); each frame's folder appears whole or not at all.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


class UsageError(ValueError):
    pass


def parse_size(s: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {s!r}: expected HxW, e.g. 448x800") from None
    return h, w


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    p.add_argument("--run", help="run folder runs/<job>/<name> (its newest complete checkpoint)")
    p.add_argument("--checkpoint", help="a checkpoint folder or a model export")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--shards", help="a shard set (a folder with manifest.json), or a root holding <split>/ "
                                      "(as jobs/evaluate.py)")
    p.add_argument("--split", default=None, help="--shards ROOT: the split to read (default: the run's "
                                                 "data.val_split)")
    src.add_argument("--images", help="a folder with six camera images and calibration.json")
    p.add_argument("--limit", type=int, default=0, help="at most N frames from the shards (0 = all)")
    p.add_argument("--size", type=parse_size, default=None, help="--images: network input HxW (multiples of 32)")
    p.add_argument("--out", required=True, help="output folder (new or empty)")
    p.add_argument("--cloud-stride", type=int, default=2, help="every N-th pixel into the point cloud (default 2)")
    p.add_argument("--cloud-max-depth", type=float, default=None,
                   help="leave out points at or beyond this depth, metres (default 0.99 x model.max_depth)")
    p.add_argument("--no-cloud", action="store_true", help="no point clouds")
    p.add_argument("--num-workers", type=int, default=1, help="loader workers for --shards")
    p.add_argument("--cpu", action="store_true", help="run on the CPU even when a GPU is present")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--weights", choices=("auto", "ema", "raw"), default="auto",
                   help="a checkpoint's weight average (train.ema_decay) or its raw weights (default auto: the "
                        "average when the checkpoint has one)")
    return p.parse_args(argv)


def frames_from_shards(shard_dir: Path, cfg, limit: int, num_workers: int):
    """Yield (key, images uint8 [2,N,H,W,3], K [2,N,3,3], E [N,4,4], exclude [N,H,W] bool | None,
    lidar [N,H,W] | None, depth_range) per sample, in manifest order."""
    import numpy as np

    from pipeline.loader import LoaderConfig, batch_to_device, build_loader

    loader = build_loader(LoaderConfig(shards=str(shard_dir), batch_size=1, num_workers=num_workers,
                                       seed=cfg.train.seed, train=False), rank=0, world_size=1)
    n = 0
    for batch in loader:
        batch = batch_to_device(batch, "cpu")  # the documented float batch
        for b, key in enumerate(batch["key"]):
            if limit and n >= limit:
                return
            images = np.round(batch["images"][b].permute(0, 1, 3, 4, 2).numpy() * 255).astype(np.uint8)
            excl = None
            if bool(batch["has_occ"][b]):
                excl = batch["occ"][b, :, 0].numpy() > 0.5
            if bool(batch["has_sky"][b]):
                sky = batch["sky"][b, 0, :, 0].numpy() > 0.5
                excl = sky if excl is None else (excl | sky)
            lidar = batch["depth"][b, 0, :, 0].numpy() if bool(batch["has_depth"][b]) else None
            yield (key, images, batch["K"][b].numpy(), batch["E"][b].numpy(), excl, lidar,
                   tuple(float(v) for v in batch["depth_range"][b]))
            n += 1


def count_frames(shard_dir: Path, limit: int) -> int:
    from pipeline.writer import read_manifest

    total = read_manifest(shard_dir)["total_samples"]
    return min(total, limit) if limit else total


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from pipeline.export import ModelSourceError, load_model
    from pipeline.infer import InferInputError, read_image_folder
    from pipeline.schema import CAMERA_RINGS
    from pipeline.train.evaluate import ShardMismatchError, check_shards, split_dir

    try:
        if args.run is None and args.checkpoint is None:
            raise UsageError("give --run runs/<job>/<name> or --checkpoint PATH")
        if args.limit < 0 or args.cloud_stride < 1 or args.num_workers < 0:
            raise UsageError("--limit and --num-workers must be >= 0, --cloud-stride >= 1")
        out = Path(args.out)
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise UsageError(f"--out {str(out)!r} already exists and is not empty: choose a new folder")
        loaded = load_model(args.run, args.checkpoint, args.weights)
        cfg = loaded.cfg
        cameras = list(CAMERA_RINGS[cfg.data.dataset])
        if args.split is not None and not args.shards:
            raise UsageError("--split goes with --shards ROOT")
        if args.shards:
            shard_dir = split_dir(args.shards, args.split or cfg.data.val_split)
            check_shards(cfg, shard_dir, args.split)
            total = count_frames(shard_dir, args.limit)
            frames = frames_from_shards(shard_dir, cfg, args.limit, args.num_workers)
        else:
            frame = read_image_folder(args.images, cameras, cfg.data.dataset, args.size)
            total = 1
            frames = iter([(frame.key, frame.images, frame.K, frame.E, frame.occ, None,
                            (cfg.model.min_depth, cfg.model.max_depth))])
    except (UsageError, ModelSourceError, ShardMismatchError, InferInputError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.images and not frame.paired:
        print("note: no prev_image in calibration.json: the frame is paired with itself for the network's "
              "temporal attention (depth from a real pair of frames is what the model was trained on)", flush=True)
    return _run(args, loaded, cameras, frames, total, out, input_size=None if args.shards else frame.input_size)


def _run(args, loaded, cameras, frames, total: int, out: Path, input_size) -> int:
    import contextlib

    import torch
    from tqdm import tqdm

    from pipeline.fileio import write_atomic
    from pipeline.infer import predict_depth

    cfg = loaded.cfg
    cuda = torch.cuda.is_available() and not args.cpu
    device = torch.device("cuda" if cuda else "cpu")
    autocast = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if cuda else contextlib.nullcontext
    model = loaded.model.to(device)
    d_min, d_max = max(cfg.model.min_depth, 0.1), cfg.model.max_depth
    cloud_max = args.cloud_max_depth if args.cloud_max_depth is not None else 0.99 * cfg.model.max_depth
    out.mkdir(parents=True, exist_ok=True)
    index = []
    bar = tqdm(total=total, unit="frame", desc="infer", disable=args.no_progress or not sys.stderr.isatty())
    try:
        for key, images, K, E, excl, lidar, _ in frames:
            x = torch.from_numpy(images).permute(0, 1, 4, 2, 3).float().div(255.0)[None].to(device)
            depth = predict_depth(model, x, torch.from_numpy(K).float()[None].to(device),
                                  torch.from_numpy(E).float()[None].to(device), autocast)[0].cpu().numpy()  # [N,H,W]
            tmp = Path(tempfile.mkdtemp(dir=out, prefix=f".tmp-{key}-"))
            try:
                files = _write_frame(tmp, cameras, images[0], depth, K[0], E, excl, lidar, d_min, d_max, cloud_max,
                                     args, input_size)
                os.chmod(tmp, 0o755)
                os.replace(tmp, out / key)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            index.append({"key": key, "files": files})
            bar.update(1)
    finally:
        bar.close()
    write_atomic(out / "frames.json", json.dumps({
        "model": {"kind": loaded.kind, "path": str(loaded.source.resolve()), "step": loaded.step},
        "source": args.shards or args.images, "cameras": cameras, "depth_png16_scale": 256.0,
        "depth_colour_range_m": [d_min, d_max], "cloud": None if args.no_cloud else
        {"frame": "ego (x forward, y left, z up)", "stride": args.cloud_stride, "max_depth_m": cloud_max},
        "frames": index}, indent=1))
    print(f"wrote {len(index)} frame(s) to {out}", flush=True)
    return 0


def _write_frame(folder: Path, cameras, images, depth, K, E, excl, lidar, d_min, d_max, cloud_max, args,
                 input_size) -> list[str]:
    """All files of one frame into ``folder``: images uint8 [N,H,W,3] and depth [N,H,W] metres at the
    network's size, K [N,3,3], E [N,4,4], excl [N,H,W] bool | None, lidar [N,H,W] | None.  Returns the names."""
    import cv2
    import numpy as np

    from pipeline.infer import fuse_cloud, write_ply
    from pipeline.vis import depth_image, depth_mosaic, write_depth_png16, write_png

    files = []
    shown_imgs, shown_depth = images, depth
    if input_size is not None and tuple(input_size) != depth.shape[1:]:  # --images: back to the input size
        h, w = input_size
        shown_depth = np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR) for d in depth])
        shown_imgs = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_LINEAR) for im in images])
    for c, name in enumerate(cameras):
        write_png(folder / f"{name}_depth.png", depth_image(shown_depth[c], d_min, d_max))
        write_depth_png16(folder / f"{name}_depth16.png", shown_depth[c])
        files += [f"{name}_depth.png", f"{name}_depth16.png"]
    mosaic = depth_mosaic(shown_imgs.transpose(0, 3, 1, 2).astype(np.float32) / 255.0, shown_depth,
                          lidar if input_size is None else None, d_min, d_max, cameras=cameras)
    write_png(folder / "mosaic.png", mosaic)
    files.append("mosaic.png")
    if not args.no_cloud:
        cloud = fuse_cloud(images, depth, K, E, exclude=excl, max_depth=cloud_max, stride=args.cloud_stride)
        write_ply(folder / "cloud.ply", cloud, comments=["Semi-SMD fused cloud, ego frame (x forward, y left, z up), m",
                                                         "camera = index in the ring: " + " ".join(cameras)])
        files.append("cloud.ply")
    return files


if __name__ == "__main__":
    sys.exit(main())
