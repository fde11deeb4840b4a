"""The ``mi-nerf`` command: one sub-command per stage of the workflow.

User mistakes (:class:`~mi_nerf.errors.UserError`, which includes what Mitsuba and Dr.Jit
refuse of the user's input, mi_nerf.errors.library_errors) and file-system errors (a full
disk, a denied permission) print ``error: <message>`` on one line and exit with status 2;
Ctrl-C exits with 130. None leaves a traceback unless ``--debug`` asks for it (then with the
library's own error it came from); a programming error always shows its traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from mi_nerf.errors import UserError, fault_point, library_errors


def parse_resolution(text: str) -> tuple[int, int]:
    """'200' -> (200, 200); '320x240' -> (320, 240) as (width, height)."""
    parts = text.lower().split("x")
    try:
        values = [int(part) for part in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be N or WxH, got {text!r}") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or min(values) <= 0:
        raise argparse.ArgumentTypeError(f"resolution must be N or WxH with positive sizes, got {text!r}")
    return values[0], values[1]


def parse_views(text: str) -> tuple[int, int, int]:
    """'100,100,200' -> (100, 100, 200) train, val and test views."""
    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"views must be TRAIN,VAL,TEST counts, got {text!r}") from None
    if len(values) != 3 or min(values) < 0 or values[0] == 0:
        raise argparse.ArgumentTypeError(
            f"views must be three non-negative counts TRAIN,VAL,TEST with TRAIN > 0, got {text!r}")
    return values  # type: ignore[return-value]


def positive_int(text: str) -> int:
    """An integer > 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def positive_minutes(text: str) -> float:
    """A finite number of minutes > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of minutes, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of minutes, got {text}")
    return value


def script_parser(doc: str, set_help: str = "config override for every run") -> argparse.ArgumentParser:
    """The argument parser of a script in scripts/: its docstring's first line as the
    description, and the options every script shares: --set, --backend, --threads."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--set", action="append", default=[], metavar="GROUP.KEY=VALUE", help=set_help)
    parser.add_argument("--backend", default="llvm", choices=("llvm", "cuda"))
    parser.add_argument("--threads", type=positive_int, help="Dr.Jit worker threads (default: one per core)")
    return parser


def use_backend(arguments) -> None:
    """Start the backend a script's --backend and --threads ask for."""
    from mi_nerf import backend

    backend.use(arguments.backend, arguments.threads)


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad argument is reported like every other mistake: one line starting
    with ``error:`` and exit status 2 (instead of the usage text and ``prog: error:``)."""

    def error(self, message):
        print(f"error: {self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def _backend_options(suppress: bool) -> argparse.ArgumentParser:
    """--backend, --threads and --debug, accepted before the sub-command and after it.

    The main parser holds the defaults; the sub-commands' copies default to SUPPRESS, so a
    value given after the sub-command overrides one given before it and nothing else does.
    """
    parent = argparse.ArgumentParser(add_help=False)
    default = {"default": argparse.SUPPRESS} if suppress else {}
    parent.add_argument("--backend", choices=("llvm", "cuda"), **({"default": "llvm"} | default),
                        help="Dr.Jit backend: llvm (CPU, default) or cuda (NVIDIA GPU)")
    parent.add_argument("--threads", type=positive_int, **({"default": None} | default),
                        help="Dr.Jit worker threads on the CPU (default: one per core)")
    parent.add_argument("--debug", action="store_true", **({"default": False} | default),
                        help="print the traceback of an error (and the library error it came from) above its line")
    return parent


def _command(commands, name: str, handler, uses_drjit: bool = True, **options) -> argparse.ArgumentParser:
    """Add sub-command ``name`` (``options`` go to argparse's add_parser) that runs ``handler(arguments)``;
    ``uses_drjit=False`` for a command that only reads files (Dr.Jit is then not loaded)."""
    command = commands.add_parser(name, **options)
    command.set_defaults(handler=handler, uses_drjit=uses_drjit)
    return command


def _add_generate(commands, parent) -> None:
    from mi_nerf.data import scenes, surface

    command = _command(commands, "generate", _run_generate, parents=[parent],
        help="render a Blender-style dataset with exact depth",
        description="Render posed RGBA images and exact ground-truth depth (EXR) of a built-in "
                    f"scene ({', '.join(scenes.SCENES)}) or a Mitsuba XML scene file.")
    command.add_argument("scene", help="built-in scene name or path of a Mitsuba .xml scene")
    command.add_argument("--out", required=True, help="dataset folder to create")
    command.add_argument("--res", type=parse_resolution, default=(200, 200), metavar="N|WxH",
                         help="image size (default 200)")
    command.add_argument("--views", type=parse_views, default=(100, 100, 200), metavar="TRAIN,VAL,TEST",
                         help="views per split (default 100,100,200)")
    command.add_argument("--spp", type=positive_int, default=64, help="samples per pixel (default 64)")
    command.add_argument("--seed", type=int, default=0, help="seed of the camera poses and renders (default 0)")
    command.add_argument("--up", choices=("z", "y"), default="z",
                         help="up axis of the camera hemisphere: z (built-in scenes, Blender; default) or y")
    command.add_argument("--surface-points", type=int, default=surface.DEFAULT_POINTS, metavar="N",
                         help="ground-truth surface points for mesh-eval, written to surface.npz "
                              f"(default {surface.DEFAULT_POINTS}; 0 = none)")
    command.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")


def _run_generate(arguments) -> None:
    from mi_nerf import memory
    from mi_nerf.data import generate

    width, height = arguments.res
    memory.check(memory.generate_estimate(width, height, sum(arguments.views), max(0, arguments.surface_points)))
    options = generate.GenerateOptions(scene=arguments.scene, width=width, height=height,
                                       views=arguments.views, spp=arguments.spp, seed=arguments.seed,
                                       up_axis=arguments.up, surface_points=arguments.surface_points)
    info = generate.generate(options, arguments.out, overwrite=arguments.overwrite)
    views = info["views"]
    print(f"wrote {arguments.out}: scene {info['scene']}, {views['train']}/{views['val']}/{views['test']} "
          f"train/val/test views at {options.width}x{options.height}, "
          f"{info['seconds_per_view_median']:.2f} s per view (median)")


def _add_inspect(commands, parent) -> None:
    command = _command(commands, "inspect", _run_inspect, parents=[parent],
        help="validate a dataset and summarise it",
        description="Load every split of a dataset, checking every file, and print what it holds.")
    command.add_argument("data", help="dataset folder")


def _run_inspect(arguments) -> None:
    from mi_nerf.data import splits, surface

    info = splits.read_info(arguments.data)
    if info is not None:
        print(f"scene {info.get('scene')}: bounding box {info.get('bounding_box')}, "
              f"near {info.get('near'):.3f}, far {info.get('far'):.3f}, spp {info.get('spp')}")
    surface_path = Path(arguments.data) / surface.SURFACE_FILE
    if surface_path.exists():
        samples = surface.read(surface_path)
        print(f"surface: {len(samples)} points, {100 * samples.seen.mean():.1f}% seen by a training camera")
    for name in splits.SPLITS:
        split = splits.load_split(arguments.data, name)
        camera = split.intrinsics
        depth = "with depth" if split.depth is not None else "no depth"
        coverage = f", {100 * split.depth_mask.mean():.1f}% pixels hit" if split.depth_mask is not None else ""
        print(f"{name}: {len(split)} views, {camera.width}x{camera.height}, fx {camera.fx:.2f}, {depth}{coverage}")


def _add_train(commands, parent) -> None:
    from mi_nerf.config.presets import DEFAULT_PRESET, PRESETS

    presets = "\n".join(f"  {name:<12} {preset.description}" for name, preset in PRESETS.items())
    command = _command(commands, "train", _run_train, parents=[parent],
        help="train a NeRF on a dataset",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=f"Train a NeRF on a dataset folder.\n\npresets:\n{presets}\n\n"
                    "Config keys are group.key (field, sampling, optimisation, loss, "
                    "logging) or seed, deterministic, chunk; see mi_nerf/config/__init__.py.")
    command.add_argument("data", help="dataset folder")
    command.add_argument("--out", required=True, help="run folder (config, metrics.jsonl, checkpoint)")
    command.add_argument("--preset", help=f"named configuration (default: {DEFAULT_PRESET})")
    command.add_argument("--config", help="TOML file of config keys, tables [field], [sampling], ... "
                                          "(applied after the preset)")
    command.add_argument("--set", action="append", default=[], metavar="GROUP.KEY=VALUE",
                         help="override one config key, e.g. sampling.rays_per_step=512 (repeatable; applied last)")
    command.add_argument("--iters", type=positive_int, help="shorthand for --set optimisation.iterations=N")
    command.add_argument("--minutes", type=positive_minutes, metavar="M",
                         help="train for about M minutes: the run times its own steps after the grid's warm-up, "
                              "decides its step count from their speed (three times) and stretches the rest of its "
                              "schedule to it (recorded in config.json; --resume and rerunning the command continue "
                              "to that step count)")
    command.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    command.add_argument("--downscale", type=positive_int, metavar="N",
                         help="train on the images at 1/N of their resolution, box-filtered (default 1; a resumed "
                              "run keeps its own)")
    _add_train_view(command)


def _add_train_view(command) -> None:
    """train's --view, --view-share, --port and --host."""
    from mi_nerf.viewer import serve

    command.add_argument("--view", action="store_true",
                         help="serve the web viewer of the training (as mi-nerf view does) from its current "
                              "parameters; it renders between steps; Ctrl-C then writes the checkpoint and stops")
    command.add_argument("--view-share", type=_share, metavar="F",
                         help="with --view: the largest share of the training's time the viewer may render "
                              f"(default {serve.DEFAULT_SHARE})")
    _view_address_options(command, serve, with_defaults=False)  # None: refused without --view


def _run_train(arguments) -> None:
    from mi_nerf.training import loop, run_folder
    from mi_nerf import config as configuration
    from mi_nerf.config import presets

    out = Path(arguments.out)
    overrides = list(arguments.set) + ([f"optimisation.iterations={arguments.iters}"] if arguments.iters else [])
    downscale = arguments.downscale or 1
    resume = arguments.resume
    if arguments.minutes and arguments.iters:
        raise UserError("--minutes decides the step count; drop --iters")
    viewer_options = [option for option, value in (("--port", arguments.port), ("--host", arguments.host),
                                                   ("--view-share", arguments.view_share)) if value is not None]
    if viewer_options and not arguments.view:
        raise UserError(f"{viewer_options[0]} sets up the viewer of --view; add --view, or drop {viewer_options[0]}")
    if resume:
        stored, _ = run_folder.open_run(out)
        if arguments.preset or arguments.config or arguments.downscale:
            raise UserError("--resume continues the stored configuration; drop --preset, --config and --downscale")
        if arguments.minutes:
            raise UserError("--resume continues to the recorded step count; drop --minutes")
        config = configuration.resolve(None, None, overrides, base=stored)
        downscale = run_folder.trained_downscale(out)
    else:
        config = configuration.resolve(arguments.preset or presets.DEFAULT_PRESET, arguments.config, overrides)
        if (out / run_folder.CHECKPOINT).exists():
            if not _is_the_same_run(out, arguments.data, config, downscale, arguments.minutes):
                raise UserError(f"{out}: already holds a training run of another dataset or configuration (or "
                                "time budget); pass --resume to continue it with its own configuration, or choose "
                                "another --out")
            print(f"{out}: continuing the run this same command started, from its checkpoint")
            resume = True
            config, _ = run_folder.open_run(out)
    _check_training_sizes(arguments.data, config, downscale)
    hooks = []
    if arguments.view:
        from mi_nerf.viewer import serve, training_view

        hooks.append(training_view.TrainingView(
            out, serve.DEFAULT_HOST if arguments.host is None else arguments.host,
            serve.DEFAULT_PORT if arguments.port is None else arguments.port,
            serve.DEFAULT_SHARE if arguments.view_share is None else arguments.view_share))
    from mi_nerf.training.budget import Budget

    time_budget = Budget(arguments.minutes) if arguments.minutes else None
    run, last = loop.train_in_folder(arguments.data, out, config, resume_run=resume, announce=print,
                                      downscale=downscale, time_budget=time_budget, hooks=hooks)
    print(f"trained {out}: step {run.step}, loss {last.get('loss', float('nan')):.5f}, "
          f"train PSNR {last.get('psnr', float('nan')):.2f} dB")


def _is_the_same_run(out: Path, dataset, config, downscale: int, minutes: float | None) -> bool:
    """Whether run folder ``out`` was started by this same ``train`` command: the same dataset
    folder, resolved configuration, downscale factor and time budget (a budgeted run's
    configuration stretched to its recorded steps, once they are fixed), so that rerunning
    a killed command continues it, as ``--resume`` would."""
    from mi_nerf.training import budget, run_folder

    stored, stored_dataset = run_folder.open_run(out)
    recorded = run_folder.recorded_budget(out)
    if (None if recorded is None else recorded.minutes) != minutes:
        return False
    if recorded is not None and recorded.decided:
        config = budget.stretched(config, recorded.steps)
    return (stored == config and stored_dataset.resolve() == Path(dataset).resolve()
            and run_folder.trained_downscale(out) == downscale)


def _check_training_sizes(dataset, config, downscale: int) -> None:
    """Refuse a training that cannot fit memory, and warn about a step larger than the
    training pixels, from the dataset's sizes before anything is loaded."""
    from mi_nerf import memory
    from mi_nerf.data import splits

    views, width, height = splits.split_size(dataset, "train", downscale)
    memory.check(memory.training_estimate(config, views, width, height, downscale))
    pixels = views * (width // downscale) * (height // downscale)
    # With the samples-per-step rule a step may draw up to max_rays_per_step rays.
    key = "max_rays_per_step" if config.sampling.samples_per_step > 0 else "rays_per_step"
    rays = getattr(config.sampling, key)
    memory.warn_if_pointless(rays, pixels, f"sampling.{key}={rays} is more than the {pixels} training "
                                           "pixels: each step draws every pixel many times over; lower it to at "
                                           f"most {pixels}")


def _check_rendering_sizes(arguments, config, dataset, downscale: int, chunk: int, frames: int = 0) -> None:
    """Refuse a render, eval or path render that cannot fit memory, from the split's sizes
    before anything is loaded; warn about a --chunk larger than a view."""
    from mi_nerf import memory
    from mi_nerf.data import splits

    views, width, height = splits.split_size(dataset, arguments.split, downscale)
    memory.check(memory.render_estimate(config, views, width, height, downscale, chunk, frames))
    pixels = (width // downscale) * (height // downscale)
    if arguments.chunk:
        memory.warn_if_pointless(arguments.chunk, pixels, f"--chunk {arguments.chunk} is more than the {pixels} "
                                                          "pixels of a view; a view renders in one chunk")


def _rendering_errors(chunk: int):
    """Dr.Jit's allocation failures while rendering in chunks of ``chunk`` rays, as UserErrors."""
    return library_errors(f"rendering in chunks of {chunk} rays", "lower --chunk", allocations_only=True)


def _run_command(commands, parent, name: str, handler, help: str, description: str, out_help: str,
                 views_help: str) -> argparse.ArgumentParser:
    """Add sub-command ``name`` that renders a trained run, with the arguments every such command takes:
    RUN, --split, --views, --out, --chunk, --depth, --downscale, --render-threshold."""
    command = _command(commands, name, handler, parents=[parent], help=help, description=description)
    command.add_argument("run", help="run folder written by mi-nerf train")
    command.add_argument("--split", default="test", choices=("train", "val", "test"))
    command.add_argument("--views", type=positive_int, help=views_help)
    command.add_argument("--out", help=out_help)
    command.add_argument("--chunk", type=positive_int, help="rays per chunk (default: what the memory budget allows)")
    command.add_argument("--depth", choices=("expected", "median", "surface"),
                         help="depth estimator of the EXRs' Z: expected (sum w z / sum w), median (where the "
                              "transmittance crosses 1/2) or surface (the first zero crossing of an sdf run's "
                              "signed distance); default: surface for sdf runs, else expected; recorded in "
                              "render.json and metrics.json")
    command.add_argument("--downscale", type=positive_int, metavar="N",
                         help="render (and score) at 1/N of the dataset's resolution (default: the run's own)")
    command.add_argument("--render-threshold", type=_unit_interval, metavar="E",
                         help="a single-field model's rays stop below transmittance E and samples lighter than E "
                              "go uncoloured; 0 = the full evaluation (default: the run's sampling.render_threshold)")
    return command


def _load_for_rendering(arguments, frames: int = 0):
    """(model, config, dataset, downscale, chunk) of ``arguments.run`` for render, eval and
    render --path: ``--depth`` resolved to the run's default when not given (and refused when
    the run lacks it), ``--render-threshold`` applied, the downscale and chunk chosen, and the
    sizes checked (:func:`_check_rendering_sizes`) before any image is loaded or folder made."""
    from mi_nerf import config as configuration
    from mi_nerf import memory
    from mi_nerf.training import checkpoint, run_folder

    from mi_nerf.rendering import images

    model, config, dataset = checkpoint.load_trained_model(arguments.run)
    arguments.depth = images.chosen_estimator(model, arguments.depth)
    if arguments.render_threshold is not None:
        config = configuration.replace(config, sampling={"render_threshold": arguments.render_threshold})
        model.config = config
    downscale = arguments.downscale or run_folder.trained_downscale(arguments.run)
    chunk = arguments.chunk or memory.render_chunk(config)
    _check_rendering_sizes(arguments, config, dataset, downscale, chunk, frames)
    return model, config, dataset, downscale, chunk


def _number_within(text: str, inside, interval: str) -> float:
    """``float(text)`` when ``inside(value)`` holds (NaN never does), else an argparse error
    naming ``interval``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in {interval}, got {text!r}") from None
    if not inside(value):
        raise argparse.ArgumentTypeError(f"expected a number in {interval}, got {text}")
    return value


def _share(text: str) -> float:
    """A number in (0, 1]."""
    return _number_within(text, lambda value: 0 < value <= 1, "(0, 1]")


def _unit_interval(text: str) -> float:
    """A number in [0, 1)."""
    return _number_within(text, lambda value: 0 <= value < 1, "[0, 1)")


def _add_render(commands, parent) -> None:
    command = _run_command(commands, parent, "render", _run_render, help="render a split with a trained model",
        description="Write r_{i}.png (RGB on white) and r_{i}_depth.exr (Z = z-depth of the --depth "
                    "estimator, A = accumulated opacity) for every view, and render.json.",
        out_help="output folder (default RUN/SPLIT); with --path, the video FILE.mp4",
        views_help="render only the first N views")
    command.add_argument("--path", choices=("orbit", "spiral"),
                         help="render a video along this camera path instead of the split's views: FILE.mp4, "
                              "FILE_depth.mp4 and the frames in FILE.frames/ (an interrupted run resumes); the "
                              "path takes the distance and elevation of the --split cameras")
    command.add_argument("--frames", type=positive_int, default=120, help="frames of the --path video (default 120)")
    command.add_argument("--fps", type=positive_int, default=30, help="frames per second of the video (default 30)")


def _run_render(arguments) -> None:
    import time

    from mi_nerf.data import splits, files
    from mi_nerf.rendering import images
    from mi_nerf import memory

    if arguments.path is not None:
        _run_render_path(arguments)
        return

    model, config, dataset, downscale, chunk = _load_for_rendering(arguments)
    split = splits.load_split(dataset, arguments.split, with_depth=False, downscale=downscale)
    if arguments.views:
        split = splits.first_views(split, arguments.views)
    out = files.make_output_folder(arguments.out or Path(arguments.run) / arguments.split)
    start = time.perf_counter()
    with _rendering_errors(chunk):
        for _ in images.render_split(model, split, out, chunk, depth=arguments.depth):
            fault_point("view")
    print(f"wrote {len(split)} views of {split.intrinsics.width}x{split.intrinsics.height} to {out} in "
          f"{time.perf_counter() - start:.1f} s; peak memory {memory.peak_resident_gb():.1f} GB")


def _run_render_path(arguments) -> None:
    import numpy as np

    from mi_nerf.geometry import camera_path, field_functions, video
    from mi_nerf.data import splits, files

    if arguments.out is None or Path(arguments.out).suffix.lower() != ".mp4":
        raise UserError("--path needs --out FILE.mp4, the video to write")
    out = Path(arguments.out)
    files.make_output_folder(out.parent)
    model, config, dataset, downscale, chunk = _load_for_rendering(arguments, arguments.frames)
    reference = splits.load_split(dataset, arguments.split, with_depth=False, downscale=downscale)
    centre = 0.5 * (np.asarray(model.box_min) + np.asarray(model.box_max))
    up_axis = (splits.read_info(dataset) or {}).get("up_axis", "z")
    poses = camera_path.camera_path(arguments.path, arguments.frames, reference.camera_to_world, centre, up_axis)
    render = field_functions.render_frame_function(model, reference.intrinsics, chunk)
    with _rendering_errors(chunk):
        result = video.write_video(out, poses, render, (model.near, model.far), fps=arguments.fps)
    print(f"wrote {result.video} and {result.depth_video}: {len(poses)} frames ({result.rendered} rendered in "
          f"{result.render_seconds:.1f} s, {result.reused} reused from {video.frames_folder(out)}), encoded in "
          f"{result.encode_seconds:.1f} s")


def _threshold(text: str):
    """'auto' or a positive number."""
    if text == "auto":
        return text
    try:
        return _positive_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a positive density, got {text!r}") from None


def _add_mesh(commands, parent) -> None:
    from mi_nerf.geometry import mesh

    command = _command(commands, "mesh", _run_mesh, parents=[parent],
        help="extract a coloured triangle mesh from a trained model",
        description="Evaluate the trained density on a lattice over the scene box (skipping cells the "
                    "occupancy grid marks empty), run marching cubes at the threshold (an sdf run: at the zero "
                    "level set of its signed distance, with normals from its gradient), colour each vertex as "
                    "seen along its normal, and write a binary PLY.")
    command.add_argument("run", help="run folder written by mi-nerf train")
    command.add_argument("--out", required=True, metavar="FILE.ply", help="the mesh to write")
    command.add_argument("--resolution", type=positive_int, default=mesh.DEFAULT_RESOLUTION,
                         help=f"lattice points per axis (default {mesh.DEFAULT_RESOLUTION})")
    command.add_argument("--threshold", type=_threshold, metavar="auto|NUMBER",
                         help="density of the surface; auto (default): the median density where training rays' "
                              "transmittance falls to 1/2. Not for sdf runs, whose surface is the zero level set")
    command.add_argument("--chunk", type=positive_int,
                         help=f"points per field evaluation (bounds memory; default {mesh.DEFAULT_CHUNK})")
    command.add_argument("--cull", action="store_true",
                         help="keep only the faces a training camera sees (drops interior sheets the field was "
                              "never told about)")


def _run_mesh(arguments) -> None:
    import time

    from mi_nerf import memory
    from mi_nerf.training import checkpoint
    from mi_nerf.geometry import field_functions, mesh, ply, visibility
    from mi_nerf.data import files

    out = Path(arguments.out)
    if out.suffix.lower() != ".ply":
        raise UserError(f"{out}: the mesh must be a .ply file")
    model, config, dataset = checkpoint.load_trained_model(arguments.run)
    if model.has_surface and arguments.threshold is not None:
        raise UserError(f"{arguments.run} is an sdf run: its mesh is the zero level set of the signed distance; "
                        "drop --threshold")
    files.make_output_folder(out.parent)
    chunk = arguments.chunk or mesh.DEFAULT_CHUNK
    memory.check(memory.mesh_estimate(config, arguments.resolution, chunk))
    lattice = arguments.resolution ** 3
    if arguments.chunk:
        memory.warn_if_pointless(chunk, lattice, f"--chunk {chunk} is more than the {lattice} lattice points; "
                                                 "the lattice is evaluated in one chunk")
    start = time.perf_counter()
    result, threshold = field_functions.model_mesh(model, dataset, arguments.resolution, arguments.threshold or "auto",
                                                   chunk)
    written, culled = result.mesh, ""
    if arguments.cull:
        cull_start = time.perf_counter()
        written = visibility.seen_faces(result.mesh, dataset)
        if not len(written.faces):
            raise UserError(f"no face of the mesh is seen by a training camera of {dataset}; mesh without --cull")
        culled = (f", {len(result.mesh.faces) - len(written.faces)} faces no training camera sees culled in "
                  f"{time.perf_counter() - cull_start:.1f} s")
    ply.write(out, written)
    level = "the zero level set of the signed distance" if model.has_surface else f"threshold {threshold:.4g}"
    print(f"wrote {out}: {len(written.faces)} faces, {len(written.vertices)} vertices at {level}, "
          f"resolution {arguments.resolution}; {time.perf_counter() - start:.1f} s "
          f"({result.lattice_seconds:.1f} s lattice with {result.evaluated_points} points evaluated, "
          f"{result.marching_seconds:.1f} s marching cubes{culled})")


def _add_eval(commands, parent) -> None:
    _run_command(commands, parent, "eval", _run_eval, help="score a trained model on a split",
        description="Render a split and write metrics.json: per-view and mean PSNR, "
                    "SSIM and depth errors on the ground-truth hit mask.",
        out_help="output folder for images and metrics.json (default RUN/SPLIT)",
        views_help="score only the first N views")


def _run_eval(arguments) -> None:
    from mi_nerf.data import splits, files
    from mi_nerf.evaluation import scoring
    from mi_nerf import memory

    model, config, dataset, downscale, chunk = _load_for_rendering(arguments)
    split = splits.load_split(dataset, arguments.split, downscale=downscale)
    if arguments.views:
        split = splits.first_views(split, arguments.views)
    out = files.make_output_folder(arguments.out or Path(arguments.run) / arguments.split)
    with _rendering_errors(chunk):
        result = scoring.score_split(model, split, out, chunk, depth=arguments.depth)
    print(scoring.format_summary(result))
    print(f"peak memory {memory.peak_resident_gb():.1f} GB")
    print(f"wrote {out / 'metrics.json'}")


def _positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _add_depth_eval(commands) -> None:
    command = _command(commands, "depth-eval", _run_depth_eval, uses_drjit=False,
        help="score predicted depth EXRs against ground truth",
        description="Depth metrics (AbsRel, SqRel, RMSE, RMSE-log, MAE, delta < 1.01/1.05/1.25, mask IoU) "
                    "of predicted r_{i}_depth.exr files against ground-truth ones, per view and mean. "
                    "NaN, inf and <= 0 depths in the mask are counted and excluded.")
    command.add_argument("prediction", metavar="PRED", help="predicted depth EXR, or a folder of r_{i}_depth.exr")
    command.add_argument("ground_truth", metavar="GT", help="ground-truth depth EXR, or a folder (e.g. DATA/test)")
    command.add_argument("--mask", choices=("gt", "both"), default="gt",
                         help="pixels scored: gt = ground-truth A > 0.5 (default); both = also predicted A > 0.5")
    command.add_argument("--json", metavar="OUT", help="write the per-view and mean metrics to this JSON file")
    command.add_argument("--plots", metavar="DIR",
                         help="write r_{i}_abs_rel.png heat maps and error_histogram.png here "
                              "(default: the folder of --json, if given)")
    command.add_argument("--no-plots", action="store_true", help="write no plots, even with --json")
    command.add_argument("--plot-max", type=_positive_float, default=0.1, metavar="X",
                         help="relative error at the top of the heat maps' colour scale (default 0.1 = 10%%)")


def _run_depth_eval(arguments) -> None:
    from mi_nerf.evaluation import depth_eval

    plots = arguments.plots
    if plots is None and arguments.json is not None:
        plots = Path(arguments.json).parent
    if arguments.no_plots:
        plots = None
    evaluation = depth_eval.run(arguments.prediction, arguments.ground_truth, arguments.mask,
                                json_path=arguments.json, plot_folder=plots, scale=arguments.plot_max)
    print(depth_eval.format_table(evaluation.report))
    if plots is not None:
        print(f"wrote {len(evaluation.pairs)} heat map(s) and error_histogram.png to {plots}")
    if arguments.json is not None:
        print(f"wrote {arguments.json}")


def _add_mesh_eval(commands, parent) -> None:
    command = _command(commands, "mesh-eval", _run_mesh_eval, parents=[parent],
        help="score a mesh against a dataset's ground-truth surface",
        description="Accuracy, completeness, Chamfer-L1, precision/recall/F-score at 0.5%% and 1%% of the box "
                    "diagonal and normal consistency of a PLY mesh against DATA/surface.npz (written by "
                    "mi-nerf generate), on points sampled uniformly by area on the mesh; by default only the "
                    "samples a training camera sees (the mesh occluding) are scored.")
    command.add_argument("mesh", metavar="FILE.ply", help="triangle mesh (PLY, e.g. from mi-nerf mesh)")
    command.add_argument("data", metavar="DATA", help="dataset folder with dataset.json and surface.npz")
    command.add_argument("--json", metavar="OUT", required=True, help="write the metrics to this JSON file")
    command.add_argument("--picture", metavar="PNG", help="draw the mesh coloured by its distance to the truth")
    command.add_argument("--samples", type=positive_int, metavar="N",
                         help="points sampled on the mesh (default: as many as the ground truth has)")
    command.add_argument("--seed", type=int, default=0, help="seed of the mesh samples (default 0)")
    command.add_argument("--no-cull", action="store_true",
                         help="score every mesh sample, also those no training camera sees (interior sheets)")


def _run_mesh_eval(arguments) -> None:
    from mi_nerf import memory
    from mi_nerf.data import splits
    from mi_nerf.evaluation import mesh_eval

    info = splits.read_info(arguments.data) if Path(arguments.data).is_dir() else None
    truth_points = int((info or {}).get("surface_points") or 0)
    memory.check(memory.mesh_eval_estimate(arguments.samples or truth_points, truth_points))
    report = mesh_eval.run(arguments.mesh, arguments.data, json_path=arguments.json, picture=arguments.picture,
                           samples=arguments.samples, seed=arguments.seed, cull=not arguments.no_cull)
    print(mesh_eval.format_summary(report))
    print(f"wrote {arguments.json}" + (f" and {arguments.picture}" if arguments.picture else ""))


def _add_view(commands, parent) -> None:
    from mi_nerf.viewer import serve

    command = _command(commands, "view", _run_view, parents=[parent],
        help="look at a trained run in a web browser",
        description="Serve a web viewer of a trained run: its renders at the browser's camera (colour, depth, "
                    "opacity, depth error at a dataset camera), the dataset's cameras and the scene box. "
                    "Ctrl-C stops it.")
    command.add_argument("run", help="run folder written by mi-nerf train")
    _view_address_options(command, serve)


def _view_address_options(command, serve, with_defaults: bool = True) -> None:
    """--port and --host of the viewer (view, train --view); without ``with_defaults`` they
    are None when not given (the caller applies serve's defaults)."""
    command.add_argument("--port", type=positive_int, default=serve.DEFAULT_PORT if with_defaults else None,
                         help=f"port of the viewer (default {serve.DEFAULT_PORT})")
    command.add_argument("--host", default=serve.DEFAULT_HOST if with_defaults else None,
                         help=f"address the viewer listens on (default {serve.DEFAULT_HOST}: this machine only)")


def _run_view(arguments) -> None:
    from mi_nerf.viewer import serve

    serve.check_address(arguments.host, arguments.port)
    serve.serve(serve.run_source(arguments.run), arguments.host, arguments.port)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command."""
    parser = _Parser(prog="mi-nerf", description="NeRF on Mitsuba 3 and Dr.Jit.", parents=[_backend_options(False)])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    parent = _backend_options(True)
    _add_generate(commands, parent)
    _add_inspect(commands, parent)
    _add_train(commands, parent)
    _add_render(commands, parent)
    _add_eval(commands, parent)
    _add_mesh(commands, parent)
    _add_depth_eval(commands)
    _add_mesh_eval(commands, parent)
    _add_view(commands, parent)
    return parser


def _report(error: BaseException, message: str, debug: bool) -> None:
    """Print ``error: message`` on stderr; with ``debug``, the traceback (its causes included) first."""
    if debug:
        import traceback

        traceback.print_exception(error)
    print(f"error: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mi-nerf`` console script; returns the exit status."""
    parser = build_parser()
    arguments = parser.parse_args(argv)
    try:
        if arguments.uses_drjit:
            from mi_nerf import backend

            backend.use(arguments.backend, arguments.threads)
        arguments.handler(arguments)
    except UserError as error:
        _report(error, str(error), arguments.debug)
        return 2
    except OSError as error:  # disk full, permission denied: name the file, no traceback
        where = f"{error.filename}: " if error.filename else ""
        _report(error, f"{where}{error.strerror or error}", arguments.debug)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
