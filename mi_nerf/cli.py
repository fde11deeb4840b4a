"""The ``mi-nerf`` command: one sub-command per stage of the workflow.

User mistakes (:class:`~mi_nerf.errors.UserError`) print ``error: <message>`` on one line
and exit with status 2; Ctrl-C exits with 130. Both leave no traceback.
"""

from __future__ import annotations

import argparse
import sys

from mi_nerf.errors import UserError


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


def _backend_options() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--backend", choices=("llvm", "cuda"), default="llvm",
                        help="Dr.Jit backend: llvm (CPU, default) or cuda (NVIDIA GPU)")
    return parent


def _add_generate(commands, parent) -> None:
    from mi_nerf import scenes

    command = commands.add_parser(
        "generate", parents=[parent], help="render a Blender-style dataset with exact depth",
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
    command.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    command.set_defaults(run=_run_generate)


def _run_generate(arguments) -> None:
    from mi_nerf import generate

    options = generate.GenerateOptions(scene=arguments.scene, width=arguments.res[0], height=arguments.res[1],
                                       views=arguments.views, spp=arguments.spp, seed=arguments.seed,
                                       up_axis=arguments.up)
    info = generate.generate(options, arguments.out, overwrite=arguments.overwrite)
    views = info["views"]
    print(f"wrote {arguments.out}: scene {info['scene']}, {views['train']}/{views['val']}/{views['test']} "
          f"train/val/test views at {options.width}x{options.height}, "
          f"{info['seconds_per_view_median']:.2f} s per view (median)")


def _add_inspect(commands, parent) -> None:
    command = commands.add_parser("inspect", parents=[parent], help="validate a dataset and summarise it",
                                  description="Load every split of a dataset, checking every file, "
                                              "and print what it holds.")
    command.add_argument("data", help="dataset folder")
    command.set_defaults(run=_run_inspect)


def _run_inspect(arguments) -> None:
    from mi_nerf import data

    info = data.read_info(arguments.data)
    if info is not None:
        print(f"scene {info.get('scene')}: bounding box {info.get('bounding_box')}, "
              f"near {info.get('near'):.3f}, far {info.get('far'):.3f}, spp {info.get('spp')}")
    for name in data.SPLITS:
        split = data.load_split(arguments.data, name)
        camera = split.intrinsics
        depth = "with depth" if split.depth is not None else "no depth"
        coverage = f", {100 * split.depth_mask.mean():.1f}% pixels hit" if split.depth_mask is not None else ""
        print(f"{name}: {len(split)} views, {camera.width}x{camera.height}, fx {camera.fx:.2f}, {depth}{coverage}")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command."""
    parser = argparse.ArgumentParser(prog="mi-nerf", description="NeRF on Mitsuba 3 and Dr.Jit.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    parent = _backend_options()
    _add_generate(commands, parent)
    _add_inspect(commands, parent)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mi-nerf`` console script; returns the exit status."""
    parser = build_parser()
    arguments = parser.parse_args(argv)
    try:
        from mi_nerf import backend

        backend.use(arguments.backend)
        arguments.run(arguments)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # disk full, permission denied: name the file, no traceback
        where = f"{error.filename}: " if error.filename else ""
        print(f"error: {where}{error.strerror or error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
