"""Command line: ``python -m priors3d <command> [options]``.

Commands:
    bench fusion    time priors3d's TSDF fusion against Open3D's on the same frames and grid
    bench backprojection  time the back-projection layer, all views at once vs one view at a time
    bench sparse    time the sparse 3^3 submanifold convolution against spconv's CPU forward (if installed)
    bench sis-step  where a 3D-SIS training step spends its time, the 2D features computed vs cached
    bench memory    3D-SIS training steps with glibc's default malloc against freed memory kept
    reproduce       the main job: run every pipeline step into a results folder (resumable)
    student         write student copies of the notebooks (exercise solutions replaced by stubs)
    make-sample     regenerate the committed data sample (data_small/)
    make-data       generate a synthetic train/val/test dataset (parallel, resumable) and print its summary
    train enet      pre-train the 2D colour encoder on a dataset's frames, report its val mIoU (resumable)
    train sis       train 3D-SIS variants (geo, geo+1view, geo+3views, geo+5views) in stages (resumable)
    eval sis        evaluate trained 3D-SIS variants on whole test scans: AP tables, benchmark files
    train revealnet train RevealNet variants (revealnet, no-color, no-proxy, no-compl) jointly (resumable)
    train completion  train the scene / shape completion networks of RevealNet's decoupled baselines
    eval revealnet  evaluate trained RevealNet variants on whole test scans: completion, detection, segmentation AP
    train csc       pre-train PointContrast / Contrastive Scene Contexts on frame pairs, no labels (resumable)
    eval csc        frozen pre-trained features against random init: correspondence retrieval, linear probe
    eval finetune   pre-trained backbones against random init, fine-tuned with few labelled points per scene
    eval-instances  instance AP of a ScanNet-benchmark-format prediction folder against a GT folder
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from .memory import keep_freed_memory

__all__ = ["main"]

#: Values of ``--device``.
DEVICES = ("auto", "cpu", "cuda")


def _bench(args) -> int:
    from .bench.fusion import run_fusion_benchmark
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


def _bench_sis_step(args) -> int:
    from .bench.sis_step import run_sis_step_benchmark
    from .io import write_json

    try:
        result = run_sis_step_benchmark(data_dir=args.data_dir, variant=args.variant, steps=args.steps,
                                        batch=args.batch, threads=args.threads)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    s = result["settings"]
    print(f"3D-SIS training step (mask stage, all losses), {s['batch']} chunks of {s['chunk_shape']} voxels, "
          f"{s['views']} views per chunk, mean of {s['steps']} steps, {s['threads']} torch thread(s); chunk reading "
          f"{result['chunk_reading_s']:.2f} s per step (not in the rows)")
    parts = ("forward", "2D features", "back-projection", "backward_update", "step")
    print(f"{'mode':<48}" + "".join(f"{p.replace('_', ' + '):>19}" for p in parts))
    for mode, m in result["modes"].items():
        print(f"{mode:<48}" + "".join(f"{m[p]:>19.3f}" for p in parts))
    r = result["ratios"]
    print(f"step ratios: colour / geo {r['colour_computed_over_geo']:.2f} (features computed), "
          f"{r['colour_cached_over_geo']:.2f} (cached); computed / cached {r['computed_over_cached']:.2f}; "
          f"default layout / channels-last: geo {r['geo_default_over_channels_last']:.2f}, "
          f"colour {r['colour_default_over_channels_last']:.2f}")
    w = result["whole_scan_colour_volume_s"]
    print(f"colour volume of the whole scan {s['whole_scan']} with its {s['whole_scan_frames']} frames: {w['computed']:.3f} s "
          f"computed, {w['cached']:.3f} s cached (ratio {result['whole_scan_computed_over_cached']:.2f})")
    if args.json:
        write_json(args.json, result)
    return 0


def _bench_memory(args) -> int:
    from .bench.memory import run_memory_benchmark
    from .io import write_json

    try:
        result = run_memory_benchmark(data_dir=args.data_dir, variant=args.variant, steps=args.steps,
                                      rounds=args.rounds)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    s = result["settings"]
    print(f"3D-SIS {s['variant']} training steps (mask stage, all losses), {s['batch']} chunks, one torch thread, "
          f"{s['rounds']} rounds of two child processes, {s['steps']} timed steps each")
    for mode, m in result["means"].items():
        print(f"  malloc {mode:<8} {m['step_s']:.3f} s per step, {m['faults_per_step']:,.0f} page faults per step")
    print(f"ratio kept / default: {result['kept_over_default']:.2f} (same losses: {result['same_losses']})")
    if args.json:
        write_json(args.json, result)
    return 0


def _bench_backprojection(args) -> int:
    from .bench.backprojection import run_backprojection_benchmark
    from .io import write_json

    try:
        result = run_backprojection_benchmark(data_dir=args.data_dir, channels=args.channels, stride=args.stride,
                                              rounds=args.rounds, crop_voxels=args.crop_voxels)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    s = result["settings"]
    print(f"back-projection of 2D features, scan {s['scan']} ({s['source']}), grid {s['grid_shape']} "
          f"({s['voxels']:,} voxels of {s['voxel_size'] * 100:g} cm), {s['views']} views of {s['image'][0]}x"
          f"{s['image'][1]}, features {s['channels']} x {s['feature_map'][0]}x{s['feature_map'][1]} (stride "
          f"{s['stride']}), best of {s['rounds']} alternating rounds, {s['torch_threads']} torch threads")
    print(f"visible (view, voxel) pairs: {result['visible_pairs']:,}; "
          f"voxels seen by some view: {result['voxels_seen']:,}")
    print(f"{'method':<44}{'seconds':>10}")
    print(f"{'all views at once':<44}{result['seconds']['all_views']:>10.3f}")
    print(f"{'one view at a time, running max':<44}{result['seconds']['per_view']:>10.3f}")
    print(f"ratio one-at-a-time / all-at-once: {result['ratio_per_view_over_all_views']:.2f}")
    c = result["reference_crop"]
    print(f"slow per-voxel reference on a {c['grid_shape']} crop ({c['visible_pairs']:,} visible pairs): "
          f"{c['reference_s']:.3f} s vs {c['vectorised_s']:.4f} s vectorised, ratio "
          f"{c['ratio_reference_over_vectorised']:.1f}, agree: {c['agree']}")
    d = result["dissertation_table_4_8"]
    print(f"dissertation Table 4.8: colour projection {d['color_projection_s']} s for {d['images']} images at "
          f"{d['voxel_resolution'][0]} x {d['voxel_resolution'][1]} voxels ({d['voxel_size_cm']} cm), sequential")
    if args.json:
        write_json(args.json, result)
    return 0


def _bench_sparse(args) -> int:
    from .bench.sparse import run_sparse_benchmark
    from .io import write_json

    try:
        result = run_sparse_benchmark(data_dir=args.data_dir, channels=args.channels, voxel_size=args.voxel_size,
                                      rounds=args.rounds, threads=args.threads)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    s, t = result["settings"], result["seconds"]
    print(f"submanifold 3^3 convolution on scan {s['scan']}: {s['voxels']:,} voxels of {s['voxel_size'] * 100:g} cm, "
          f"{s['channels']} -> {s['channels']} channels, {s['torch_threads']} torch thread(s), best of {s['rounds']} "
          f"alternating rounds")
    print(f"{'method':<44}{'ms':>10}")
    names = {"priors3d_with_map": "priors3d, kernel map built in the call", "priors3d_cached_map": "priors3d, kernel map reused",
             "priors3d_forward_backward": "priors3d forward + backward (map reused)",
             "spconv_with_map": "spconv, indices built in the call", "spconv_cached_map": "spconv, indices reused"}
    for key, label in names.items():
        if key in t:
            print(f"{label:<44}{1000 * t[key]:>10.1f}")
    if result["ratios"]:
        r = result["ratios"]
        print(f"priors3d's speed relative to spconv {s['spconv']}: {r['cached_map']:.2f}x with maps reused, "
              f"{r['with_map']:.2f}x with maps built (1.0 = as fast); outputs differ by at most "
              f"{result['max_abs_difference']:.1e}")
    print(f"spconv backward on the CPU: {result['spconv_backward']}")
    if args.json:
        write_json(args.json, result)
    return 0


def _reproduce(args) -> int:
    from .reproduce import reproduce

    try:
        return reproduce(Path(args.out), quick=args.quick, force=args.force, data_dir=args.data_dir, seeds=args.seeds,
                         jobs=args.jobs, experiment=args.experiment)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _student(args) -> int:
    from .teaching import write_student_copies

    refresh = "all" if args.refresh == ["all"] else (args.refresh or ())
    try:
        status = write_student_copies(args.notebooks, args.out, refresh=refresh)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name, note in status.items():
        print(f"{Path(args.out) / name}: {note}")
    if "kept" in status.values():
        print(f"copies that exist are kept with your answers; start one afresh with --refresh NAME "
              f"(its old copy goes to {Path(args.out) / 'backups'})")
    return 0


def _make_sample(args) -> int:
    from .synth.sample import make_sample

    manifest = make_sample(args.out)
    print(json.dumps(json.loads(Path(manifest).read_text()), indent=2))
    return 0


def _make_data(args) -> int:
    import os
    import shlex
    import shutil

    def python_command() -> str:
        # How to start this interpreter from the current folder: a path inside it (.venv/bin/python),
        # `python` when that is this interpreter on PATH, else its absolute path.
        exe = os.path.abspath(sys.executable or "python")
        relative = os.path.relpath(exe)
        if not relative.startswith(os.pardir):
            return relative if os.sep in relative else os.path.join(os.curdir, relative)
        on_path = shutil.which("python")
        return "python" if on_path and os.path.abspath(on_path) == exe else exe

    # This very command line, shell-quoted: what resumes an interrupted run.
    argv = [python_command(), "-m", "priors3d", "make-data", "--preset", str(args.preset), "--out", str(args.out),
            "--seed", str(args.seed), "--workers", str(args.workers)]
    argv += ["--counts", str(args.counts)] if args.counts is not None else []
    argv += ["--no-progress"] if args.no_progress else []
    argv += ["--force"] if args.force else []
    command = shlex.join(argv)
    try:
        from .synth.dataset import DatasetMismatchError, format_summary, generate_dataset
    except KeyboardInterrupt:
        print("interrupted before make-data started; nothing was written", file=sys.stderr)
        return 130
    try:
        summary = generate_dataset(args.out, preset=args.preset, seed=args.seed, counts=args.counts,
                                   workers=args.workers, progress=not args.no_progress, overwrite=args.force)
    except KeyboardInterrupt as exc:  # GenerationInterrupted says how many scans are done
        done, total = getattr(exc, "done", None), getattr(exc, "total", None)
        count = f"{done} of {total} scans are done" if done is not None else "the finished scans are kept"
        print(f"interrupted: {count} in {args.out}; resume with: {command}", file=sys.stderr)
        return 130
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if isinstance(exc, DatasetMismatchError):
            print(f"to rebuild it with these settings, type: {command} --force", file=sys.stderr)
        return 2
    print(format_summary(summary, args.out))
    return 0


def _train_enet(args) -> int:
    from .train.enet import train_enet

    defaults = {k: v for k, v in (("steps", args.steps), ("lr", args.lr)) if v is not None}
    try:
        m = train_enet(args.data_dir, args.out, batch_size=args.batch_size, seed=args.seed, resume=args.resume,
                       overwrite=args.force, progress=not args.no_progress, device=_training_device(args.device),
                       **defaults)
    except ValueError as exc:  # bad arguments, a missing dataset, a checkpoint of another run
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def pct(v):
        return "-" if v is None else f"{100 * v:.1f}"

    _report(f"2D encoder: {m['steps']} steps (resumed from {m['resumed_from']}) in {m['seconds']['total']:.0f} s; "
            f"val mIoU {pct(m['miou'])}, pixel accuracy {pct(m['pixel_accuracy'])} over {m['frames']} frames",
            *(f"  {name:<12}{pct(iou):>6}" for name, iou in m["iou"].items()), f"checkpoint {m['checkpoint']}")
    return 0


def _data_dir(args) -> Path:
    from .data.datasets import default_data_dir

    return Path(args.data_dir) if args.data_dir else default_data_dir(quick=args.preset == "quick")


def _stage_steps(text: str, stages) -> tuple:
    """``--steps`` "A,B,C" -> (A, B, C): one positive integer per stage of the model."""
    try:
        steps = tuple(int(v) for v in text.split(","))
    except ValueError:
        steps = ()
    if len(steps) != len(stages) or min(steps, default=0) < 1:
        raise ValueError(f"--steps={text!r}; expected {len(stages)} positive integers "
                         f"{','.join(s.upper() for s in stages)}, one per training stage")
    return steps


def _device(name: str) -> str:
    """``--device``: "auto" is CUDA when torch sees a GPU, else the CPU; "cuda" without a GPU is refused."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device=cuda, but torch sees no CUDA device (torch.cuda.is_available() is False); "
                         "use --device cpu or auto")
    return name


def _training_device(name: str) -> str:
    """``--device`` of a trainer; under torchrun it also joins the process group (one device per rank)."""
    from .train.distributed import init_from_env

    return init_from_env(_device(name))


def _report(*lines) -> None:
    """Print a trainer's result lines, once (on rank 0 when torchrun started several processes)."""
    from .train.distributed import ranks

    if ranks().is_main:
        for line in lines:
            print(line)


def _variant_names(value: str, known) -> list[str]:
    """``--variant``: "all" -> every name of ``known``, else a comma-separated list of them; raises ValueError
    naming the unknown ones before anything runs."""
    names = list(known) if value == "all" else value.split(",")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"--variant={value!r}: unknown {unknown}; expected 'all' or a comma-separated list of "
                         f"{list(known)}")
    return names


def _train_variants(args, label: str, stages, recipes: dict, variants: dict, train, stage_times: bool) -> int:
    """``train sis`` / ``train revealnet``: each of ``--variant`` (or all) with ``--preset``'s recipe."""
    enet = Path(args.enet) if args.enet else Path(args.out) / "enet.pt"
    try:
        names = _variant_names(args.variant, variants)
        if args.preset not in recipes:
            raise ValueError(f"--preset={args.preset!r}; expected one of {sorted(recipes)}")
        recipe = recipes[args.preset]
        if args.steps is not None:
            recipe = dataclasses.replace(recipe, steps=_stage_steps(args.steps, stages))
        for variant in names:
            s = train(_data_dir(args), args.out, variant=variant, recipe=recipe, enet_path=enet, seed=args.seed,
                      resume=args.resume, overwrite=args.force, progress=not args.no_progress,
                      device=_training_device(args.device))
            stages_text = f" ({', '.join(f'{k} {v:.0f} s' for k, v in s['stage_seconds'].items())})" if stage_times else ""
            _report(f"{label} {variant}: {s['steps']} steps (resumed from {s['resumed_from']}) in "
                    f"{s['train_seconds']:.0f} s{stages_text} -> {s['checkpoint']}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def _train_sis(args) -> int:
    from .models.sis import STAGES
    from .train.sis import RECIPES, VARIANTS, train_sis

    return _train_variants(args, "3D-SIS", STAGES, RECIPES, VARIANTS, train_sis, stage_times=True)


def _train_revealnet(args) -> int:
    from .models.revealnet import STAGES
    from .train.revealnet import RECIPES, VARIANTS, train_revealnet

    return _train_variants(args, "RevealNet", STAGES, RECIPES, VARIANTS, train_revealnet, stage_times=False)


def _train_completion(args) -> int:
    from .train.completion import NETWORKS, RECIPES, train_completion

    networks = list(NETWORKS) if args.network == "all" else [args.network]
    try:
        for network in networks:
            if args.preset not in RECIPES.get(network, {}):
                raise ValueError(f"--network={network!r} / --preset={args.preset!r}; expected networks "
                                 f"{list(NETWORKS)} and presets {sorted(RECIPES['scene'])}")
            recipe = RECIPES[network][args.preset]
            if args.steps is not None:
                recipe = dataclasses.replace(recipe, steps=_stage_steps(args.steps, (network,)))
            s = train_completion(_data_dir(args), args.out, network=network, recipe=recipe, seed=args.seed,
                                 resume=args.resume, overwrite=args.force, progress=not args.no_progress,
                                 device=_training_device(args.device))
            _report(f"{network} completion: {s['steps']} steps (resumed from {s['resumed_from']}) in "
                    f"{s['train_seconds']:.0f} s -> {s['checkpoint']}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def _train_csc(args) -> int:
    from .train.csc import RECIPES, STAGES, VARIANTS, train_csc

    names = list(VARIANTS) if args.variant == "all" else [args.variant]
    try:
        if args.preset not in RECIPES:
            raise ValueError(f"--preset={args.preset!r}; expected one of {sorted(RECIPES)}")
        recipe = RECIPES[args.preset]
        if args.steps is not None:
            recipe = dataclasses.replace(recipe, steps=_stage_steps(args.steps, STAGES))
        if args.lr is not None:
            recipe = dataclasses.replace(recipe, lr=args.lr)
        for variant in names:
            s = train_csc(_data_dir(args), args.out, variant=variant, recipe=recipe, seed=args.seed,
                          num_matches=args.num_matches, temperature=args.temperature, resume=args.resume,
                          overwrite=args.force,
                          progress=not args.no_progress, device=_training_device(args.device))
            _report(f"pre-training {variant}: {s['steps']} steps on {s['pairs']} frame pairs (resumed from "
                    f"{s['resumed_from']}) in {s['train_seconds']:.0f} s, final PointInfoNCE "
                    f"{s['final_losses'].get('loss_nce', float('nan')):.3f} -> {s['checkpoint']}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def _eval_csc(args) -> int:
    from .train.csc import RECIPES, VARIANTS, evaluate_pretraining, readout_tables

    try:
        variants = _variant_names(args.variant, VARIANTS)
        if args.preset not in RECIPES:
            raise ValueError(f"--preset={args.preset!r}; expected one of {sorted(RECIPES)}")
        results = evaluate_pretraining(_data_dir(args), args.models, args.out, variants, seeds=tuple(args.seeds),
                                       random_seeds=tuple(args.random_seeds), num_matches=tuple(args.num_matches),
                                       temperatures=tuple(args.temperatures), split=args.split,
                                       min_overlap=RECIPES[args.preset].min_overlap, progress=not args.no_progress,
                                       device=_device(args.device))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(readout_tables(results, args.split))
    print(f"tables: {Path(args.out) / 'csc_tables.md'}")
    return 0


def _eval_finetune(args) -> int:
    from .train.csc import VARIANTS
    from .train.finetune import RECIPES, finetune_readout, finetune_tables

    try:
        variants = _variant_names(args.variant, VARIANTS)
        if args.preset not in RECIPES:
            raise ValueError(f"--preset={args.preset!r}; expected one of {sorted(RECIPES)}")
        recipe = RECIPES[args.preset]
        if args.steps is not None:
            recipe = dataclasses.replace(recipe, steps=(args.steps,))
        results = finetune_readout(_data_dir(args), args.models, args.out, variants, seeds=tuple(args.seeds),
                                   random_seeds=tuple(args.random_seeds), points_per_scene=tuple(args.points),
                                   recipe=recipe, split=args.split, train_scans=args.train_scans, task=args.task,
                                   overwrite=args.force, progress=not args.no_progress, device=_training_device(args.device))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(finetune_tables(results, args.split))
    print(f"tables: {Path(args.out) / 'finetune_tables.md'}")
    return 0


def _eval_sis(args) -> int:
    from .train.sis import VARIANTS, evaluate_variants

    try:
        variants = _variant_names(args.variant, VARIANTS)
        results = evaluate_variants(_data_dir(args), args.models, args.out, variants, split=args.split,
                                    progress=not args.no_progress, device=_device(args.device),
                                    seeds=tuple(args.seeds))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for variant, r in results.items():
        print(r["box"].format(title=f"3D-SIS {variant}: detection AP (box IoU), {args.split} scans"))
        if r["mask"] is not None:
            print(r["mask"].format(title=f"3D-SIS {variant}: instance segmentation AP (mask IoU)"))
        print(f"forward pass: {r['seconds_per_scan']:.2f} s per whole scan\n")
    print(f"tables: {Path(args.out) / 'sis_tables.md'}")
    return 0


def _eval_revealnet(args) -> int:
    from .io import read_json
    from .train.revealnet import VARIANTS, claims_table, evaluate_revealnet_variants

    try:
        variants = _variant_names(args.variant, VARIANTS)
        results = evaluate_revealnet_variants(_data_dir(args), args.models, args.out, variants, split=args.split,
                                              progress=not args.no_progress, seeds=tuple(args.seeds),
                                              device=_device(args.device))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for row, r in results.items():
        name = f"RevealNet {row}" if row.split(" seed ")[0] in VARIANTS else row  # else 3D-SIS or a baseline
        if r["completion"] is not None:
            print(r["completion"].format(title=f"{name}: semantic instance completion AP, {args.split} scans"))
        print(r["box"].format(title=f"{name}: detection AP (amodal boxes)"))
        print(f"forward pass: {r['seconds_per_scan']:.2f} s per whole scan\n")
    print(claims_table(read_json(Path(args.out) / "revealnet_claims.json"), args.split))
    print(f"tables: {Path(args.out) / 'revealnet_tables.md'}")
    return 0


def _eval_instances(args) -> int:
    import warnings

    from .classes import CLASSES, THING_NAMES
    from .eval.benchmark_files import MissingPredictionsWarning, evaluate_folders
    from .eval.instances import SCANNET_BENCHMARK_CLASS_IDS, SCANNET_BENCHMARK_CLASS_NAMES, SCANNET_MIN_REGION_SIZE
    from .io import write_json

    if args.classes == "priors3d":  # our eight thing classes, voxel masks: every voxel counts
        ids, names, default_min = [c.id for c in CLASSES if c.is_thing], THING_NAMES, 1
    else:  # the official 18 NYU40 classes on mesh vertices, with the benchmark's 100-vertex minimum
        ids, names, default_min = SCANNET_BENCHMARK_CLASS_IDS, SCANNET_BENCHMARK_CLASS_NAMES, SCANNET_MIN_REGION_SIZE
    min_region_size = default_min if args.min_region_size is None else args.min_region_size
    with warnings.catch_warnings(record=True) as caught:  # each warning printed as one "warning: ..." line
        warnings.simplefilter("always", MissingPredictionsWarning)
        try:
            table = evaluate_folders(args.pred, args.gt, ids, min_region_size=min_region_size, class_names=names)
        except (ValueError, OSError) as exc:
            error = exc
        else:
            error = None
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    if error is not None:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(table.format(title=f"Instance AP ({args.classes} classes): {args.pred} vs {args.gt}"))
    if args.json:
        write_json(args.json, {**table.to_dict(), "pred": str(args.pred), "gt": str(args.gt), "classes": args.classes})
    return 0


def _detector_training_arguments(parser, model: str, variants: str | None, default_variant: str | None,
                                 steps_help: str) -> None:
    parser.add_argument("--preset", default="compact", help="training recipe: compact (full budget) or quick")
    parser.add_argument("--data-dir", default=None, help="dataset folder (default: $PRIORS3D_DATA_DIR or "
                                                         "~/.cache/priors3d/datasets/compact-seed0)")
    parser.add_argument("--out", default="results/models", help=f"folder for {model}_<variant>.pt (and enet.pt)")
    if variants:  # the detectors; the completion networks have neither variants nor colour
        parser.add_argument("--variant", default=default_variant, help=variants)
        parser.add_argument("--enet", default=None, help="trained 2D encoder (default: --out/enet.pt)")
    parser.add_argument("--steps", default=None, help=steps_help)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", action="store_true", help=f"continue from --out/{model}_<variant>.pt if it exists")
    parser.add_argument("--force", action="store_true", help=f"replace an existing --out/{model}_<variant>.pt "
                                                             "(a fresh run)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--device", choices=DEVICES, default="auto", help="auto: CUDA when present, else the CPU")


def _detector_eval_arguments(parser, model: str, out: str, writes: str) -> None:
    parser.add_argument("--preset", default="compact", help="which default dataset folder: compact or quick")
    parser.add_argument("--data-dir", default=None, help=f"dataset folder (default as for train {model})")
    parser.add_argument("--models", default="results/models", help=f"folder with {model}_<variant>.pt and enet.pt")
    parser.add_argument("--out", default=out, help=f"folder for {writes}")
    parser.add_argument("--variant", default="all", help="'all' or a comma-separated list of variants")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--device", choices=DEVICES, default="auto", help="auto: CUDA when present, else the CPU")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="SEED",
                        help=f"training seeds of each variant to score (train {model} --seed SEED; default 0); with "
                             "several, the tables add each variant's mean and spread over them")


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
    backproj = bench_sub.add_parser("backprojection", help="back-projection layer: all views at once vs one at a time")
    backproj.add_argument("--data-dir", default=None,
                          help="dataset folder whose first test scan is used (default: $PRIORS3D_DATA_DIR or "
                               "~/.cache/priors3d/datasets/compact-seed0; without one a compact scan is built)")
    backproj.add_argument("--channels", type=int, default=32)
    backproj.add_argument("--stride", type=int, default=8)
    backproj.add_argument("--rounds", type=int, default=3)
    backproj.add_argument("--crop-voxels", type=int, default=10, help="edge of the crop the slow reference runs on")
    backproj.add_argument("--json", type=Path, help="write the figures to this JSON file")
    backproj.set_defaults(run=_bench_backprojection)
    step = bench_sub.add_parser("sis-step", help="where a 3D-SIS training step spends its time; 2D features "
                                                "computed vs cached")
    step.add_argument("--data-dir", default=None, help="dataset folder (default: $PRIORS3D_DATA_DIR or "
                                                       "~/.cache/priors3d/datasets/compact-seed0)")
    step.add_argument("--variant", default="geo+5views", help="the colour variant to time against geo")
    step.add_argument("--steps", type=int, default=5, help="timed steps per mode")
    step.add_argument("--batch", type=int, default=2, help="chunks per step")
    step.add_argument("--threads", type=int, default=1, help="torch threads, pinned for the run")
    step.add_argument("--json", type=Path, help="write the figures to this JSON file")
    step.set_defaults(run=_bench_sis_step)
    memory = bench_sub.add_parser("memory", help="3D-SIS training steps with glibc's default malloc against freed "
                                                 "memory kept (priors3d.memory)")
    memory.add_argument("--data-dir", default=None, help="dataset folder (as for bench sis-step)")
    memory.add_argument("--variant", default="geo+5views", help="the colour variant whose steps are timed")
    memory.add_argument("--steps", type=int, default=6, help="timed steps per child process")
    memory.add_argument("--rounds", type=int, default=3, help="pairs of child processes, the order alternating")
    memory.add_argument("--json", type=Path, help="write the figures to this JSON file")
    memory.set_defaults(run=_bench_memory)
    sparse = bench_sub.add_parser("sparse", help="sparse 3^3 submanifold convolution: priors3d vs spconv's CPU forward")
    sparse.add_argument("--data-dir", default=None, help="dataset folder whose first test scan is used (as for "
                                                         "bench backprojection)")
    sparse.add_argument("--channels", type=int, default=32)
    sparse.add_argument("--voxel-size", type=float, default=0.04, help="metres")
    sparse.add_argument("--rounds", type=int, default=5)
    sparse.add_argument("--threads", type=int, default=1, help="torch threads, pinned for the run")
    sparse.add_argument("--json", type=Path, help="write the figures to this JSON file")
    sparse.set_defaults(run=_bench_sparse)

    rep = sub.add_parser("reproduce", help="the main job: every step into --out, resumable")
    rep.add_argument("--out", default="results")
    rep.add_argument("--quick", action="store_true", help="QUICK sizes everywhere (a smoke run)")
    rep.add_argument("--force", action="store_true", help="redo every step even if done")
    rep.add_argument("--data-dir", default=None,
                     help="where the make-data step writes the dataset (default: $PRIORS3D_DATA_DIR or "
                          "~/.cache/priors3d/datasets/<preset>-seed0)")
    rep.add_argument("--seeds", type=int, default=1,
                     help="train every model with seeds 0 .. SEEDS-1 and report each row's mean and spread "
                          "(default 1; the runs of earlier seeds are kept)")
    rep.add_argument("--jobs", type=int, default=None,
                     help="notebooks executed at once, each with cores/JOBS torch threads (default: the cores, "
                          "at most 2; 1 runs every step after the other)")
    rep.add_argument("--experiment", default="main",
                     help="main (the main job; default), lookalike (bookshelves built as cabinets: geo against "
                          "geo+5views, docs/3d-sis.md §7), partitions (pre-training with 1, 2, 4 and 8 "
                          "partitions x 256, 1024 and 2048 matches, Fig. 5.3, docs/csc.md §9), dense-clouds "
                          "(CSC, the released partitions and PointContrast on frame clouds at 2 cm, docs/csc.md §10) "
                          "or finetune (random init, PointContrast and CSC fine-tuned with 20 and 200 labelled "
                          "points per scan, and for instances on 12 fully labelled scans, docs/csc.md §11)")
    rep.set_defaults(run=_reproduce)

    stu = sub.add_parser("student", help="student copies of the notebooks")
    stu.add_argument("--notebooks", default="notebooks")
    stu.add_argument("--out", default="student")
    stu.add_argument("--refresh", nargs="+", metavar="NAME", default=None,
                     help="replace these copies (e.g. 02_tsdf_fusion.ipynb, or 'all'), keeping a backup")
    stu.set_defaults(run=_student)

    sample = sub.add_parser("make-sample", help="regenerate data_small/")
    sample.add_argument("--out", default="data_small")
    sample.set_defaults(run=_make_sample)

    data = sub.add_parser("make-data", help="generate a synthetic train/val/test dataset")
    data.add_argument("--preset", default="compact", help="compact (training data), tiny (tests) or lookalike "
                                                         "(compact with bookshelves shaped as cabinets)")
    data.add_argument("--out", required=True, help="folder to write the scans and dataset.json into")
    data.add_argument("--seed", type=int, default=0)
    data.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    data.add_argument("--counts", default=None, help="scans per split as train,val,test (default: the preset's)")
    data.add_argument("--no-progress", action="store_true", help="no progress bar")
    data.add_argument("--force", action="store_true",
                      help="rebuild every scan, also over a dataset made with another preset or seed "
                           "(overwrite=True); a folder of other files is never written into")
    data.set_defaults(run=_make_data)

    train = sub.add_parser("train", help="train a model on a make-data dataset (resumable)")
    train_sub = train.add_subparsers(dest="model", required=True)
    enet = train_sub.add_parser("enet", help="pre-train the 2D colour encoder (Section 3.5.1)")
    enet.add_argument("--data-dir", required=True, help="dataset folder made by make-data")
    enet.add_argument("--out", required=True, help="folder for enet.pt and enet_metrics.json")
    enet.add_argument("--steps", type=int, default=None, help="optimisation steps (default: the compact budget)")
    enet.add_argument("--batch-size", type=int, default=16)
    enet.add_argument("--lr", type=float, default=None, help="Adam's peak learning rate")
    enet.add_argument("--seed", type=int, default=0)
    enet.add_argument("--resume", action="store_true", help="continue from --out/enet.pt if it exists")
    enet.add_argument("--force", action="store_true", help="replace an existing --out/enet.pt (a fresh run)")
    enet.add_argument("--no-progress", action="store_true", help="no progress bars")
    enet.add_argument("--device", choices=DEVICES, default="auto", help="auto: CUDA when present, else the CPU")
    enet.set_defaults(run=_train_enet)

    sis = train_sub.add_parser("sis", help="train 3D-SIS (Section 3.6: RPN, then classifier, then masks)")
    _detector_training_arguments(sis, "sis", "geo, geo+1view, geo+3views, geo+5views, a comma-separated list of them, "
                                 "or all", "all",
                                 "steps per stage as RPN,CLASSIFIER,MASK, one per stage (default: the preset's, see "
                                 "priors3d.train.sis.RECIPES; the preset's last lr_decay_steps steps run at lr / 10)")
    sis.set_defaults(run=_train_sis)
    reveal = train_sub.add_parser("revealnet", help="train RevealNet (Section 4.5: jointly, end to end)")
    _detector_training_arguments(reveal, "revealnet", "revealnet, no-color, no-proxy, no-compl, a comma-separated "
                                 "list of them, or all", "revealnet",
                                 "steps of the one joint stage (default: the preset's, see "
                                 "priors3d.train.revealnet.RECIPES)")
    reveal.set_defaults(run=_train_revealnet)
    compl = train_sub.add_parser("completion", help="train the completion networks of RevealNet's decoupled "
                                                    "baselines (SC + IS, IS + SC; Table 4.1)")
    _detector_training_arguments(compl, "<network>_completion", None, None, "steps of its one stage (default: the preset's, "
                                 "see priors3d.train.completion.RECIPES)")
    compl.add_argument("--network", default="all", help="scene, shape or all")
    compl.set_defaults(run=_train_completion)

    csc = train_sub.add_parser("csc", help="pre-train PointContrast / Contrastive Scene Contexts on frame pairs "
                                           "(Section 5.3, no labels)")
    _detector_training_arguments(csc, "csc", None, None, "steps of the one pre-training stage (default: the "
                                 "preset's, see priors3d.train.csc.RECIPES)")
    csc.add_argument("--variant", default="csc", help="pointcontrast, csc-p2, csc-p4, csc (8 partitions), "
                                                      "csc-released (the released scripts' fast 4) or all")
    csc.add_argument("--num-matches", type=int, default=None, help="matched voxels sampled per scene (default 1024)")
    csc.add_argument("--temperature", type=float, default=None,
                     help="PointInfoNCE temperature (default 0.4, the released scripts'; the paper's configs: 0.07)")
    csc.add_argument("--lr", type=float, default=None,
                     help="SGD learning rate (default the preset's, 0.1 as the public code; the checkpoint name does "
                          "not record it, so give each rate its own --out)")
    csc.set_defaults(run=_train_csc)

    evaluate = sub.add_parser("eval", help="evaluate a trained model")
    eval_sub = evaluate.add_subparsers(dest="model", required=True)
    esis = eval_sub.add_parser("sis", help="3D-SIS AP tables on whole scans (Tables 3.3 / 3.5 in miniature)")
    _detector_eval_arguments(esis, "sis", "results/sis", "the tables, metrics and benchmark files")
    esis.set_defaults(run=_eval_sis)
    erev = eval_sub.add_parser("revealnet", help="RevealNet AP tables on whole scans (Tables 4.1 / 4.3 in miniature)")
    _detector_eval_arguments(erev, "revealnet", "results/revealnet", "the tables and metrics")
    erev.set_defaults(run=_eval_revealnet)

    ecsc = eval_sub.add_parser("csc", help="frozen pre-trained features against random init: correspondence "
                                           "retrieval and a linear probe on held-out scans")
    ecsc.add_argument("--preset", default="compact", help="which default dataset folder: compact or quick")
    ecsc.add_argument("--data-dir", default=None, help="dataset folder (default as for train csc)")
    ecsc.add_argument("--models", default="results/models", help="folder with csc_<variant>.pt")
    ecsc.add_argument("--out", default="results/csc", help="folder for csc_metrics.json and csc_tables.md")
    ecsc.add_argument("--variant", default="pointcontrast,csc", help="'all' or a comma-separated list of variants")
    ecsc.add_argument("--seeds", type=int, nargs="*", default=[0], metavar="SEED", help="pre-training seeds to score")
    ecsc.add_argument("--random-seeds", type=int, nargs="*", default=[0, 1], metavar="SEED",
                      help="seeds of the randomly initialised networks scored as the baseline")
    ecsc.add_argument("--num-matches", type=int, nargs="*", default=[None], metavar="N",
                      help="also score runs trained with these matches per scene (train csc --num-matches N)")
    ecsc.add_argument("--temperatures", type=float, nargs="*", default=[None], metavar="T",
                      help="also score runs trained with these temperatures (train csc --temperature T)")
    ecsc.add_argument("--split", default="val", choices=("val", "test"))
    ecsc.add_argument("--no-progress", action="store_true")
    ecsc.add_argument("--device", choices=DEVICES, default="auto", help="auto: CUDA when present, else the CPU")
    ecsc.set_defaults(run=_eval_csc)

    eft = eval_sub.add_parser("finetune", help="fine-tune pre-trained backbones and random init for semantic "
                                               "or instance segmentation with few labelled points per scene "
                                               "(Section 5.4)")
    eft.add_argument("--preset", default="compact", help="dataset folder and recipe: compact or quick")
    eft.add_argument("--data-dir", default=None, help="dataset folder (default as for train csc)")
    eft.add_argument("--models", default="results/models", help="folder with csc_<variant>.pt")
    eft.add_argument("--out", default="results/finetune",
                     help="folder for finetune_metrics.json (resumed row by row) and finetune_tables.md")
    eft.add_argument("--variant", default="pointcontrast,csc", help="'all' or a comma-separated list of variants")
    eft.add_argument("--seeds", type=int, nargs="*", default=[0], metavar="SEED", help="pre-training seeds")
    eft.add_argument("--random-seeds", type=int, nargs="*", default=[0], metavar="SEED",
                     help="seeds of the randomly initialised networks fine-tuned as the baseline")
    eft.add_argument("--points", type=int, nargs="*", default=[20, 200], metavar="K",
                     help="labelled points per train scan, one row set each (0: every point)")
    eft.add_argument("--steps", type=int, default=None, help="fine-tuning steps (default: the preset's, 300)")
    eft.add_argument("--train-scans", type=int, default=None, help="the first N train scans only (default: all)")
    eft.add_argument("--split", default="val", choices=("val", "test"))
    eft.add_argument("--task", default="semantic", choices=("semantic", "instance"),
                     help="semantic: mIoU; instance: an offset head too, scored by mask mAP (and mIoU)")
    eft.add_argument("--force", action="store_true", help="start afresh (default: keep the rows --out holds)")
    eft.add_argument("--no-progress", action="store_true")
    eft.add_argument("--device", choices=DEVICES, default="auto", help="auto: CUDA when present, else the CPU")
    eft.set_defaults(run=_eval_finetune)

    ev = sub.add_parser("eval-instances", help="instance AP@0.25/0.5 of benchmark-format prediction files")
    ev.add_argument("--pred", type=Path, required=True, help="folder with <scene>.txt prediction files")
    ev.add_argument("--gt", type=Path, required=True, help="folder with <scene>.txt GT files (label*1000+instance)")
    ev.add_argument("--classes", choices=("priors3d", "scannet18"), default="priors3d",
                    help="priors3d: our thing ids 3..10; scannet18: the benchmark's 18 NYU40 ids")
    ev.add_argument("--min-region-size", type=int, default=None,
                    help="skip GT and predictions with fewer elements (default 1 for priors3d, 100 for scannet18)")
    ev.add_argument("--json", type=Path, help="also write the table to this JSON file")
    ev.set_defaults(run=_eval_instances)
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
    keep_freed_memory()  # one command per process: its steps reuse their pages (priors3d.memory)
    finished = False
    try:
        code = args.run(args)
        finished = True
        return code
    finally:  # a trainer under torchrun joined a process group (only trainers import the module)
        if "priors3d.train.distributed" in sys.modules:
            sys.modules["priors3d.train.distributed"].shutdown(wait_for_others=finished)
