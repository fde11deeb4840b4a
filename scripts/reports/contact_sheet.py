"""Render every built-in scene (colour and exact depth) into one contact sheet, and time it.

    .venv/bin/python scripts/reports/contact_sheet.py [--out scenes/contact_sheet.png] [--res 200] [--spp 64]
        [--views 3]

For each scene it renders ``--views`` test-path views at ``--res`` px and ``--spp`` samples
per pixel with the dataset generator's renderer (colour + per-pixel-centre depth), and
prints a markdown table of the median seconds per view. The sheet shows each scene's
first view composited on white above its ground-truth z-depth map.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="scenes/contact_sheet.png")
    parser.add_argument("--res", type=int, default=200)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--views", type=int, default=3)
    arguments = parser.parse_args()

    from mi_nerf import backend

    backend.use("llvm")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mi_nerf.data import cameras, generate, scenes

    figure, axes = plt.subplots(2, len(scenes.SCENES), figsize=(2.2 * len(scenes.SCENES), 4.6))
    print(f"| scene | seconds per {arguments.res}x{arguments.res} view at {arguments.spp} spp, with depth (median of {arguments.views}) | pixels hit |")
    print("|---|---|---|")
    for column, name in enumerate(scenes.SCENES):
        loaded = generate.load_scene(name)
        intrinsics = cameras.Intrinsics.from_fov_x(arguments.res, arguments.res, generate.BLENDER_CAMERA_ANGLE_X)
        distance, near, _ = generate.camera_distance(loaded.bounding_box, intrinsics.camera_angle_x, 1.0)
        poses = cameras.orbit_poses(arguments.views, loaded.bounding_box.mean(axis=0), distance, "z")
        renderer = generate.ViewRenderer(loaded, intrinsics, arguments.spp, near)
        renderer.render(poses[0], seed=0)  # compile the kernels outside the timing
        seconds, first = [], None
        for index, pose in enumerate(poses):
            start = time.perf_counter()
            image, depth, mask = renderer.render(pose, seed=index)
            seconds.append(time.perf_counter() - start)
            if first is None:
                first = (image, depth, mask)
        image, depth, mask = first
        straight = generate.straight_srgb(image)
        on_white = straight[..., :3] * straight[..., 3:] + (1 - straight[..., 3:])
        axes[0, column].imshow(np.clip(on_white, 0, 1))
        axes[0, column].set_title(name)
        shown = np.ma.masked_where(mask < 0.5, depth)
        axes[1, column].imshow(shown, cmap="viridis")
        axes[1, column].set_title(f"z {depth[mask > 0].min():.2f}-{depth[mask > 0].max():.2f}", fontsize=8)
        for row in range(2):
            axes[row, column].axis("off")
        print(f"| {name} | {np.median(seconds):.2f} | {100 * mask.mean():.1f}% |")
    figure.suptitle(f"built-in scenes: colour (top) and exact ground-truth z-depth (bottom), "
                    f"{arguments.res} px, {arguments.spp} spp")
    figure.tight_layout()
    figure.savefig(arguments.out, dpi=90)
    print(f"wrote {arguments.out}")


if __name__ == "__main__":
    main()
