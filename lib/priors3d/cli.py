"""Command line: ``python -m priors3d <command> [options]``.

Commands:
    bench fusion    time priors3d's TSDF fusion against Open3D's on the same frames and grid
    reproduce       the main job: run every pipeline step into a results folder (resumable)
    student         write student copies of the notebooks (exercise solutions replaced by stubs)
    make-sample     regenerate the committed data sample (data_small/)
    make-data       generate a synthetic train/val/test dataset (parallel, resumable) and print its summary
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main"]


def _bench(args) -> int:
    from .benchmark.fusion import run_fusion_benchmark
    from .io import write_json

    result = run_fusion_benchmark(num_frames=args.frames, width=args.width, height=args.height,
                                  voxel_size=args.voxel_size, rounds=args.rounds, profile=args.profile)
    s = result["settings"]
    print(f"TSDF fusion, demo room, {s['frames']} frames of {s['image'][0]}x{s['image'][1]}, "
          f"{s['voxel_size'] * 100:g} cm voxels, grid {s['grid_shape']} ({s['grid_voxels']:,} voxels), "
          f"best of {s['rounds']} alternating rounds, {s['torch_threads']} torch threads")
    print(f"{'integrator':<44}{'frames/s':>10}")
    labels = {
        "priors3d": "priors3d.fusion.TSDFVolume (dense, culled)",
        "open3d_uniform": f"Open3D UniformTSDFVolume ({s['uniform_voxels']:,} voxels)",
        "open3d_block": "Open3D VoxelBlockGrid (sparse, near surface)",
    }
    for name, fps in result["fps"].items():
        print(f"{labels[name]:<44}{fps:>10.1f}")
    print(f"ratio ours / Open3D UniformTSDFVolume: {result['ratio_vs_open3d_uniform']:.2f}")
    print(f"ratio ours / Open3D VoxelBlockGrid:    {result['ratio_vs_open3d_block']:.2f}")
    if args.profile:
        print("profile of priors3d (top operators by self CPU time):")
        for row in result["profile"]:
            print(f"  {row['op']:<28}{row['share'] * 100:6.1f} %  {row['ms_per_frame']:.2f} ms/frame")
    if args.json:
        write_json(args.json, result)
    return 0


def _reproduce(args) -> int:
    from .reproduce import reproduce

    return reproduce(Path(args.out), quick=args.quick, force=args.force, data_dir=args.data_dir)


def _student(args) -> int:
    from .teaching import write_student_copies

    counts = write_student_copies(args.notebooks, args.out)
    for name, n in counts.items():
        print(f"{Path(args.out) / name}: {n} exercises stubbed")
    return 0


def _make_sample(args) -> int:
    from .data.sample import make_sample

    manifest = make_sample(args.out)
    print(json.dumps(json.loads(Path(manifest).read_text()), indent=2))
    return 0


def _make_data(args) -> int:
    from .synth.dataset import format_summary, generate_dataset

    try:
        summary = generate_dataset(args.out, preset=args.preset, seed=args.seed, counts=args.counts,
                                   workers=args.workers, progress=not args.no_progress)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_summary(summary, args.out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m priors3d", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="benchmarks that print ratios against a reference")
    bench_sub = bench.add_subparsers(dest="which", required=True)
    fusion = bench_sub.add_parser("fusion", help="priors3d vs Open3D TSDF integration")
    fusion.add_argument("--frames", type=int, default=100)
    fusion.add_argument("--width", type=int, default=320)
    fusion.add_argument("--height", type=int, default=240)
    fusion.add_argument("--voxel-size", type=float, default=0.04)
    fusion.add_argument("--rounds", type=int, default=3)
    fusion.add_argument("--profile", action="store_true", help="also print where priors3d spends its time")
    fusion.add_argument("--json", type=Path, help="write the figures to this JSON file")
    fusion.set_defaults(run=_bench)

    rep = sub.add_parser("reproduce", help="the main job: every step into --out, resumable")
    rep.add_argument("--out", default="results")
    rep.add_argument("--quick", action="store_true", help="QUICK sizes everywhere (a smoke run)")
    rep.add_argument("--force", action="store_true", help="redo every step even if done")
    rep.add_argument("--data-dir", default=None,
                     help="where the make-data step writes the dataset (default: $PRIORS3D_DATA_DIR or "
                          "~/.cache/priors3d/datasets/<preset>-seed0)")
    rep.set_defaults(run=_reproduce)

    stu = sub.add_parser("student", help="student copies of the notebooks")
    stu.add_argument("--notebooks", default="notebooks")
    stu.add_argument("--out", default="student")
    stu.set_defaults(run=_student)

    sample = sub.add_parser("make-sample", help="regenerate data_small/")
    sample.add_argument("--out", default="data_small")
    sample.set_defaults(run=_make_sample)

    data = sub.add_parser("make-data", help="generate a synthetic train/val/test dataset")
    data.add_argument("--preset", default="compact", help="compact (training data) or tiny (tests)")
    data.add_argument("--out", required=True, help="folder to write the scans and dataset.json into")
    data.add_argument("--seed", type=int, default=0)
    data.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    data.add_argument("--counts", default=None, help="scans per split as train,val,test (default: the preset's)")
    data.add_argument("--no-progress", action="store_true", help="no progress bar")
    data.set_defaults(run=_make_data)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("frames", "width", "height", "rounds"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            print(f"error: --{name}={value} must be a positive integer", file=sys.stderr)
            return 2
    if getattr(args, "voxel_size", None) is not None and args.voxel_size <= 0:
        print(f"error: --voxel-size={args.voxel_size} must be positive (metres)", file=sys.stderr)
        return 2
    return args.run(args)
