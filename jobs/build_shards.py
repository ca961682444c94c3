"""Pack a dataset into WebDataset frame-pair shards, or verify a shard set.

    python jobs/build_shards.py synthetic --out shards/synthetic/train --scenes 4 --frames-per-scene 8 \\
        --height 448 --width 800 --seed 0 --samples-per-shard 16 --workers 2
    python jobs/build_shards.py synthetic --split val --out shards/synthetic/val ...   # disjoint scenes
    python jobs/build_shards.py nuscenes --dataroot /data/nuscenes --version v1.0-trainval --split train \\
        --out shards/nuscenes/train [--top-aggressive 300] [--priors --depth-model DIR --sky-model DIR]
    python jobs/build_shards.py ddad --dataroot /data/ddad --split train --out shards/ddad/train [--mask-dir DIR]
    python jobs/build_shards.py synthetic --out s3://bucket/shards/synthetic/train ...   # upload to S3
    python jobs/build_shards.py verify shards/synthetic/train    # or s3://... / https://...

``--out`` is a folder or an S3 prefix (``s3://bucket/prefix``; credentials and
endpoint from the standard AWS environment variables, ``AWS_ENDPOINT_URL`` for
an S3-compatible server): each finished shard is uploaded, then the manifest
that lists it.  Image sizes must be multiples of 32 (the network's stride);
anything else is refused before anything is written.

Adding a source: write ``add_<name>_command(subparsers)`` that declares its
options and sets ``make_source`` to a function ``args -> (ShardSource,
build_args)``, add it to ``SOURCE_COMMANDS``; the shared writer options
(--out, --samples-per-shard, --workers, --no-progress) come from
``add_writer_options`` (pass ``default_out=lambda args: Path`` to make --out
optional).  ``build_args`` must hold every option that changes
the bytes and none that does not (workers, progress), since the writer refuses
to add to a set built with other build arguments.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run as a script from a checkout without the editable install
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.writer import ShardSetBusyError, ShardSetMismatchError, ManifestError, verify, write_shards  # noqa: E402

from semismd.model.semismd import image_size_problem  # noqa: E402  (the network's size rule, in one place)


def add_writer_options(p: argparse.ArgumentParser, default_out=None) -> None:
    """--out, --samples-per-shard, --workers, --no-progress, --replace-older-schema.  ``default_out``: None
    makes --out required, else a function ``args -> Path`` giving the default (DESIGN.md §2:
    shards/<dataset>/<split>)."""
    p.add_argument("--out", required=default_out is None, default=None,
                   help="output folder or s3://bucket/prefix of the shard set" + (
                       "" if default_out is None else " (default shards/<dataset>/<split> in the repository)"))
    p.add_argument("--replace-older-schema", action="store_true",
                   help="replace a shard set of an older schema version found at --out (else refused)")
    p.set_defaults(default_out=default_out)
    p.add_argument("--samples-per-shard", type=int, default=16, help="frame pairs per shard (default 16)")
    p.add_argument("--workers", type=int, default=1, help="processes building shards (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def make_synthetic_source(args: argparse.Namespace):
    from pipeline.sources.synthetic import SyntheticWorld

    world = SyntheticWorld(scenes=args.scenes, frames_per_scene=args.frames_per_scene, height=args.height,
                           width=args.width, seed=args.seed, split=args.split, lidar_beams=args.lidar_beams,
                           lidar_azimuth_steps=args.lidar_azimuth_steps, dense_depth=args.dense_depth)
    return world, world.config


def add_synthetic_command(sub) -> None:
    p = sub.add_parser("synthetic", help="render the embedded synthetic world (DESIGN.md §4)")
    p.add_argument("--scenes", type=int, default=4, help="independent worlds (default 4)")
    p.add_argument("--frames-per-scene", type=int, default=8, help="frames driven per scene = frame pairs (default 8)")
    p.add_argument("--height", type=int, default=448, help="image height in pixels (default 448)")
    p.add_argument("--width", type=int, default=800, help="image width in pixels (default 800)")
    p.add_argument("--seed", type=int, default=0, help="world seed: same seed, same bytes (default 0)")
    p.add_argument("--split", choices=("train", "val", "test"), default="train",
                   help="splits are disjoint worlds for one seed (default train)")
    p.add_argument("--lidar-beams", type=int, default=None,
                   help="LiDAR beams (default: 32 at 448 px high, scaled with the height, at least 4)")
    p.add_argument("--lidar-azimuth-steps", type=int, default=None,
                   help="LiDAR firings per turn (default: 1024 at 800 px wide, scaled with the width, at least 64)")
    p.add_argument("--dense-depth", action=argparse.BooleanOptionalAction, default=None,
                   help="carry the world's exact dense depth (member 'dense', evaluation truth; training never "
                        "reads it) (default: on for --split val and test, off for train)")
    add_writer_options(p, default_out=lambda a: REPO_ROOT / "shards" / "synthetic" / a.split)
    p.set_defaults(make_source=make_synthetic_source)


def add_prior_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--priors", action="store_true",
                   help="add the world-model members prior (Depth Anything V2) and sky (SegFormer)")
    p.add_argument("--depth-model", help="local Depth Anything V2 checkpoint directory (transformers format)")
    p.add_argument("--sky-model", help="local SegFormer Cityscapes checkpoint directory (transformers format)")
    p.add_argument("--prior-batch-size", type=int, default=12, help="images per forward pass (default 12)")
    p.add_argument("--device", default=None, help="device of the prior networks (default cuda when available)")


def make_priors(args: argparse.Namespace):
    """WorldModelPriors checked and loaded once (so a bad checkpoint fails before any work), or None."""
    if not args.priors:
        if args.depth_model or args.sky_model:
            raise ValueError("--depth-model/--sky-model given without --priors")
        return None
    from pipeline.priors import WorldModelPriors

    priors = WorldModelPriors(args.depth_model, args.sky_model, device=args.device, batch_size=args.prior_batch_size)
    priors.check_loadable()
    priors.release()  # each worker loads its own copy
    return priors


def with_priors(source, build_args: dict, priors):
    if priors is None:
        return source, build_args
    from pipeline.priors import SourceWithPriors

    return SourceWithPriors(source, priors), {**build_args, "priors": {"depth_model": priors.depth_model_dir,
                                                                       "sky_model": priors.sky_model_dir}}


def make_nuscenes_source(args: argparse.Namespace):
    from pipeline.sources.nuscenes import NuScenesSource

    priors = make_priors(args)
    source = NuScenesSource(args.dataroot, version=args.version, split=args.split, source=args.source_frame,
                            image_size=(args.height, args.width), skip_static=args.skip_static,
                            static_threshold=args.static_threshold, top_aggressive=args.top_aggressive,
                            depth_range=(args.depth_min, args.depth_max))
    if source.skipped:
        print(f"nuscenes: skipped {len(source.skipped)} keyframe(s); first: {source.skipped[0][1]}", file=sys.stderr)
    build_args = {"dataroot": str(Path(args.dataroot).resolve()), "version": args.version, "split": args.split,
                  "source_frame": args.source_frame, "image_size": [args.height, args.width],
                  "skip_static": args.skip_static, "static_threshold": args.static_threshold,
                  "top_aggressive": args.top_aggressive, "scenes": source.scene_names,
                  "depth_range": [args.depth_min, args.depth_max]}
    return with_priors(source, build_args, priors)


def add_nuscenes_command(sub) -> None:
    p = sub.add_parser("nuscenes", help="nuScenes keyframes through the nuscenes-devkit")
    p.add_argument("--dataroot", required=True, help="nuScenes root (holding v1.0-*/, samples/, sweeps/)")
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--split", default="train", help="official split of the devkit (train, val, test, mini_train, ...)")
    p.add_argument("--source-frame", choices=("prev", "next", "keyframe"), default="prev",
                   help="source frame: adjacent camera sweep (prev/next) or adjacent keyframe (default prev)")
    p.add_argument("--height", type=int, default=448)
    p.add_argument("--width", type=int, default=800)
    p.add_argument("--skip-static", action="store_true", help="drop pairs with ego translation below the threshold")
    p.add_argument("--static-threshold", type=float, default=0.1, help="metres (default 0.1)")
    p.add_argument("--top-aggressive", type=int, default=None,
                   help="keep the N scenes with the most ego motion (yaw rate + acceleration; the paper: 300)")
    p.add_argument("--depth-min", type=float, default=0.1)
    p.add_argument("--depth-max", type=float, default=80.0)
    add_prior_options(p)
    add_writer_options(p)
    p.set_defaults(make_source=make_nuscenes_source)


def make_ddad_source(args: argparse.Namespace):
    from pipeline.sources.ddad import DDADSource

    priors = make_priors(args)
    source = DDADSource(args.dataroot, split=args.split, dataset_json=args.dataset_json, scenes=args.scenes,
                        image_size=(args.height, args.width), mask_dir=args.mask_dir,
                        depth_range=(args.depth_min, args.depth_max), skip_static=args.skip_static,
                        static_threshold=args.static_threshold)
    if source.skipped:
        print(f"ddad: skipped {len(source.skipped)} frame(s); first: {source.skipped[0]}", file=sys.stderr)
    build_args = {"dataroot": str(Path(args.dataroot).resolve()), "dataset_json": source.dataset_json,
                  "split": args.split, "scenes": source.scenes, "image_size": [args.height, args.width],
                  "mask_dir": source.mask_dir, "skip_static": args.skip_static,
                  "static_threshold": args.static_threshold, "depth_range": [args.depth_min, args.depth_max]}
    return with_priors(source, build_args, priors)


def add_ddad_command(sub) -> None:
    p = sub.add_parser("ddad", help="DDAD from its DGP JSON layout")
    p.add_argument("--dataroot", required=True, help="DDAD download folder (holding ddad_train_val/ddad.json)")
    p.add_argument("--dataset-json", default=None, help="the DGP dataset JSON (default: found under --dataroot)")
    p.add_argument("--split", default="train", help="train, val or test (DGP ids 0, 1, 2)")
    p.add_argument("--scenes", nargs="+", default=None, help="only these scene folders (default all of the split)")
    p.add_argument("--mask-dir", default=None, help="self-occlusion masks, SurroundDepth layout <CAM>/<scene>/mask.png")
    p.add_argument("--height", type=int, default=448)
    p.add_argument("--width", type=int, default=800)
    p.add_argument("--skip-static", action="store_true", help="drop pairs with ego translation below the threshold")
    p.add_argument("--static-threshold", type=float, default=0.1, help="metres (default 0.1)")
    p.add_argument("--depth-min", type=float, default=0.1)
    p.add_argument("--depth-max", type=float, default=200.0)
    add_prior_options(p)
    add_writer_options(p)
    p.set_defaults(make_source=make_ddad_source)


SOURCE_COMMANDS = [add_synthetic_command, add_nuscenes_command, add_ddad_command]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in SOURCE_COMMANDS:
        add(sub)
    v = sub.add_parser("verify", help="recompute checksums, decode and validate every sample")
    v.add_argument("dir", help="shard set directory (holding manifest.json)")
    return parser


def check_image_size(args: argparse.Namespace) -> None:
    """ValueError naming the flags unless the network takes --height x --width images
    (``semismd.model.image_size_problem``: multiples of 32, at least 64)."""
    h, w = getattr(args, "height", None), getattr(args, "width", None)
    if h is None or w is None:
        return
    problem = image_size_problem(h, w)
    if problem:
        ok_h, ok_w = image_size_problem(h, 64) is None, image_size_problem(64, w) is None
        flags = " and ".join(f"--{n} {v}" for n, v, ok in (("height", h, ok_h), ("width", w, ok_w)) if not ok)
        raise ValueError(f"{flags}: {problem} (training would fail at its first step)")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "verify":
        report = verify(args.dir)
        print(report.summary())
        return 0 if report.ok else 1
    if args.out is None:
        args.out = str(args.default_out(args))
    try:
        check_image_size(args)  # before anything is read or written
        source, build_args = args.make_source(args)
        manifest = write_shards(source, args.out, samples_per_shard=args.samples_per_shard, workers=args.workers,
                                build_args=build_args, progress=not args.no_progress,
                                replace_older_schema=args.replace_older_schema)
    except (ShardSetMismatchError, ShardSetBusyError, ManifestError, ValueError) as e:
        print(f"build_shards {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # object storage or disk failing after retries: not the user's input
        print(f"build_shards {args.command}: error: {e}", file=sys.stderr)
        return 1
    print(f"{args.out}: {len(manifest['shards'])} shards, {manifest['total_samples']} samples "
          f"({manifest['source']['name']} {manifest['source']['version']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
