"""mi_nerf's classic training step against a plain PyTorch NeRF step, alternated in one process tree.

    .venv/bin/pip install -e ".[bench]"        # torch==2.13.0, the CPU build
    .venv/bin/python scripts/bench/pytorch_comparison.py --data data/blocks100 [--threads 2] [--rounds 5]
                                                          [--configs lego,cpu] [--steps-per-round 1]
                                                          [--routes rule,host]

Two configurations, the same on both sides (architecture, samples, rays per step, threads):

- ``lego``: NeRF's lego config, 8 x 256 trunk with the skip into layer 5, density head,
  128-wide view branch, L = 10 / 4, 64 coarse + 128 fine samples, 1024 rays
  (mi_nerf: ``--preset seed-double --set sampling.rays_per_step=1024 sampling.samples_coarse=64
  sampling.samples_fine=128``);
- ``cpu``: the ``cpu`` preset's network, 4 x 128 with the skip into layer 3, 64-wide view
  branch, L = 8 / 4, 32 + 64 samples, 1024 rays (``--preset cpu --set sampling.rays_per_step=1024``).

``--routes`` runs one mi_nerf worker per route of its products (``rule``: the measured route
rule of mi_nerf.fields.blas, what training uses; ``host``: every eligible product on the
host sgemm; ``drjit``: none), each against the same PyTorch worker.

The parent starts one worker process per side (``--worker mi`` / ``--worker torch``), lets
each set up and warm up, then asks them in turn for ``--steps-per-round`` steps,
``--rounds`` times, so both see the same machine state. The PyTorch step is written the way
users write it (after nerf-pytorch): ``nn.Linear`` layers, ``torch.cat`` for the skip and
the view branch, positional encoding by ``torch.cat`` of sin/cos, stratified coarse samples,
``sample_pdf`` importance samples, the fine network on the sorted coarse + fine samples,
the network run in chunks of 65,536 samples, ``raw2outputs`` compositing on white,
MSE(coarse) + MSE(fine) and ``torch.optim.Adam``. PyTorch's network runs on rays x
(Nc + Nc + Nf) samples a step; mi_nerf's on the non-empty ones only: its intervals are clipped
to the scene box, so a ray that misses the box costs no network sample (about half of them on
`blocks`). Reported: the median step time and samples per second of each side, each mi_nerf
route's speed-up per step (PyTorch's step time / mi_nerf's, the same rays and loss) and per
network sample, and the share of the wall time the worker processes got on the CPU (below 1
means other processes competed). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

CONFIGS = {
    "lego": dict(preset="seed-double", depth=8, width=256, skip=4, direction_width=128, position_frequencies=10,
                 direction_frequencies=4, samples_coarse=64, samples_fine=128, rays=1024,
                 overrides=["sampling.rays_per_step=1024", "sampling.samples_coarse=64", "sampling.samples_fine=128"]),
    "cpu": dict(preset="cpu", depth=4, width=128, skip=2, direction_width=64, position_frequencies=8,
                direction_frequencies=4, samples_coarse=32, samples_fine=64, rays=1024,
                overrides=["sampling.rays_per_step=1024"]),
}


# ---------------------------------------------------------------------- workers


def mi_worker(config: dict, data: str, threads: int, route: str):
    """Set up a mi_nerf training run; return a function that runs one step (mi_nerf.training.loop.fit)
    with its products on ``route`` and returns its sample count."""
    from mi_nerf import backend

    backend.use("llvm", threads)
    from mi_nerf import config as configuration
    from mi_nerf.training import loop

    settings = configuration.resolve(config["preset"], None, config["overrides"] + ["logging.validate_every=0"])
    field, sampling = settings.field, settings.sampling
    checks = {"depth": field.mlp_depth, "width": field.width, "skip": field.skip_layer,
              "direction_width": field.direction_width, "position_frequencies": field.position_frequencies,
              "direction_frequencies": field.direction_frequencies, "samples_coarse": sampling.samples_coarse,
              "samples_fine": sampling.samples_fine, "rays": sampling.rays_per_step}
    mismatched = {key: value for key, value in checks.items() if config[key] != value}
    if mismatched:
        raise SystemExit(f"mi_nerf's preset differs from the benchmark config: {mismatched}")
    from mi_nerf.fields import blas

    forced = blas.ROUTES[route]
    run = loop.start(loop.load_training_data(data), settings)

    def step() -> int:
        target = run.step + 1
        with blas.force(forced):
            loop.fit(run, until=lambda run: run.step >= target)
        return sum(run.last.samples)

    return step


def torch_worker(config: dict, data: str, threads: int):
    """Set up the PyTorch reference; return a function that runs one step and returns its sample count."""
    import numpy as np
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    from mi_nerf.data import splits as datasets

    torch.set_num_threads(threads)
    torch.manual_seed(0)

    class Embedder:
        def __init__(self, frequencies):
            self.bands = [2.0 ** k * math.pi for k in range(frequencies)]

        def __call__(self, x):
            return torch.cat([x] + [fn(x * band) for band in self.bands for fn in (torch.sin, torch.cos)], -1)

    class NeRF(nn.Module):
        def __init__(self, depth, width, input_ch, input_ch_views, skips, direction_width):
            super().__init__()
            self.input_ch, self.input_ch_views, self.skips = input_ch, input_ch_views, skips
            self.pts_linears = nn.ModuleList(
                [nn.Linear(input_ch, width)]
                + [nn.Linear(width + input_ch, width) if i in skips else nn.Linear(width, width) for i in range(depth - 1)])
            self.views_linears = nn.ModuleList([nn.Linear(input_ch_views + width, direction_width)])
            self.feature_linear = nn.Linear(width, width)
            self.alpha_linear = nn.Linear(width, 1)
            self.rgb_linear = nn.Linear(direction_width, 3)

        def forward(self, x):
            input_pts, input_views = torch.split(x, [self.input_ch, self.input_ch_views], dim=-1)
            h = input_pts
            for i, layer in enumerate(self.pts_linears):
                h = F.relu(layer(h))
                if i in self.skips:
                    h = torch.cat([input_pts, h], -1)
            alpha = self.alpha_linear(h)
            feature = self.feature_linear(h)
            h = torch.cat([feature, input_views], -1)
            for layer in self.views_linears:
                h = F.relu(layer(h))
            rgb = self.rgb_linear(h)
            return torch.cat([rgb, alpha], -1)

    embed, embed_views = Embedder(config["position_frequencies"]), Embedder(config["direction_frequencies"])
    input_ch, input_ch_views = 3 + 6 * config["position_frequencies"], 3 + 6 * config["direction_frequencies"]

    def make_network():
        return NeRF(config["depth"], config["width"], input_ch, input_ch_views, [config["skip"]],
                    config["direction_width"])

    coarse_network, fine_network = make_network(), make_network()
    parameters = list(coarse_network.parameters()) + list(fine_network.parameters())
    optimizer = torch.optim.Adam(parameters, lr=5e-4, betas=(0.9, 0.999))

    # All rays of the training images, as nerf-pytorch's batching path precomputes them.
    split = datasets.load_split(data, "train", with_depth=False)
    info = datasets.read_info(data) or {}
    near, far = float(info.get("near", 2.0)), float(info.get("far", 6.0))
    intrinsics = split.intrinsics
    j, i = np.meshgrid(np.arange(intrinsics.height, dtype=np.float32), np.arange(intrinsics.width, dtype=np.float32),
                       indexing="ij")
    camera_directions = np.stack([(i + 0.5 - intrinsics.cx) / intrinsics.fx, -(j + 0.5 - intrinsics.cy) / intrinsics.fy,
                                  -np.ones_like(i)], -1)
    rotations = split.camera_to_world[:, :3, :3].astype(np.float32)
    directions = np.einsum("hwc,nrc->nhwr", camera_directions, rotations).reshape(-1, 3)
    origins = np.broadcast_to(split.camera_to_world[:, None, None, :3, 3].astype(np.float32),
                              (len(split), intrinsics.height, intrinsics.width, 3)).reshape(-1, 3)
    rgba = split.images.reshape(-1, 4)
    colours = rgba[:, :3] * rgba[:, 3:] + (1.0 - rgba[:, 3:])
    rays_o, rays_d, target_all = (torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))
                                  for array in (origins, directions, colours))
    generator = torch.Generator().manual_seed(0)

    def batchify(network, inputs, chunk=1024 * 64):
        return torch.cat([network(inputs[index:index + chunk]) for index in range(0, inputs.shape[0], chunk)], 0)

    def run_network(network, points, viewdirs):
        flat = points.reshape(-1, 3)
        embedded = embed(flat)
        views = viewdirs[:, None].expand(points.shape)
        embedded = torch.cat([embedded, embed_views(views.reshape(-1, 3))], -1)
        return batchify(network, embedded).reshape(list(points.shape[:-1]) + [4])

    def raw2outputs(raw, z_vals, rays_d):
        dists = z_vals[..., 1:] - z_vals[..., :-1]
        dists = torch.cat([dists, torch.tensor([1e10]).expand(dists[..., :1].shape)], -1)
        dists = dists * torch.norm(rays_d[..., None, :], dim=-1)
        rgb = torch.sigmoid(raw[..., :3])
        alpha = 1.0 - torch.exp(-F.relu(raw[..., 3]) * dists)
        weights = alpha * torch.cumprod(torch.cat([torch.ones((alpha.shape[0], 1)), 1.0 - alpha + 1e-10], -1), -1)[:, :-1]
        rgb_map = torch.sum(weights[..., None] * rgb, -2)
        acc_map = torch.sum(weights, -1)
        return rgb_map + (1.0 - acc_map[..., None]), weights

    def sample_pdf(bins, weights, count):
        weights = weights + 1e-5
        pdf = weights / torch.sum(weights, -1, keepdim=True)
        cdf = torch.cat([torch.zeros_like(pdf[..., :1]), torch.cumsum(pdf, -1)], -1)
        u = torch.rand(list(cdf.shape[:-1]) + [count], generator=generator).contiguous()
        inds = torch.searchsorted(cdf, u, right=True)
        below = torch.max(torch.zeros_like(inds - 1), inds - 1)
        above = torch.min((cdf.shape[-1] - 1) * torch.ones_like(inds), inds)
        inds_g = torch.stack([below, above], -1)
        matched_shape = [inds_g.shape[0], inds_g.shape[1], cdf.shape[-1]]
        cdf_g = torch.gather(cdf.unsqueeze(1).expand(matched_shape), 2, inds_g)
        bins_g = torch.gather(bins.unsqueeze(1).expand(matched_shape), 2, inds_g)
        denom = cdf_g[..., 1] - cdf_g[..., 0]
        denom = torch.where(denom < 1e-5, torch.ones_like(denom), denom)
        t = (u - cdf_g[..., 0]) / denom
        return bins_g[..., 0] + t * (bins_g[..., 1] - bins_g[..., 0])

    samples_coarse, samples_fine, rays = config["samples_coarse"], config["samples_fine"], config["rays"]

    def step() -> int:
        select = torch.randint(0, rays_o.shape[0], (rays,), generator=generator)
        batch_o, batch_d, target = rays_o[select], rays_d[select], target_all[select]
        viewdirs = batch_d / torch.norm(batch_d, dim=-1, keepdim=True)
        t_vals = torch.linspace(0.0, 1.0, steps=samples_coarse)
        z_vals = (near * (1.0 - t_vals) + far * t_vals).expand([rays, samples_coarse])
        mids = 0.5 * (z_vals[..., 1:] + z_vals[..., :-1])
        upper = torch.cat([mids, z_vals[..., -1:]], -1)
        lower = torch.cat([z_vals[..., :1], mids], -1)
        z_vals = lower + (upper - lower) * torch.rand(z_vals.shape, generator=generator)
        points = batch_o[..., None, :] + batch_d[..., None, :] * z_vals[..., :, None]
        rgb_coarse, weights = raw2outputs(run_network(coarse_network, points, viewdirs), z_vals, batch_d)
        z_mids = 0.5 * (z_vals[..., 1:] + z_vals[..., :-1])
        z_samples = sample_pdf(z_mids, weights[..., 1:-1], samples_fine).detach()
        z_vals, _ = torch.sort(torch.cat([z_vals, z_samples], -1), -1)
        points = batch_o[..., None, :] + batch_d[..., None, :] * z_vals[..., :, None]
        rgb_fine, _ = raw2outputs(run_network(fine_network, points, viewdirs), z_vals, batch_d)
        loss = torch.mean((rgb_coarse - target) ** 2) + torch.mean((rgb_fine - target) ** 2)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        float(loss.detach())  # wait for the step, as the mi_nerf side evaluates its loss
        return rays * (samples_coarse + samples_coarse + samples_fine)

    return step


def serve(side: str, config_name: str, data: str, threads: int, route: str) -> None:
    """Worker loop: set up, say 'ready', then answer each 'N' on stdin with N timed steps."""
    config = CONFIGS[config_name]
    step = mi_worker(config, data, threads, route) if side == "mi" else torch_worker(config, data, threads)
    out = sys.stdout
    print(json.dumps({"ready": side}), file=out, flush=True)
    for line in sys.stdin:
        count = int(line)
        records = []
        for _ in range(count):
            wall, cpu = time.perf_counter(), time.process_time()
            samples = step()
            records.append({"seconds": time.perf_counter() - wall, "cpu_seconds": time.process_time() - cpu,
                            "samples": samples})
        print(json.dumps(records), file=out, flush=True)


# ---------------------------------------------------------------------- the parent


class Worker:
    def __init__(self, side: str, config: str, arguments, route: str = "rule"):
        command = [sys.executable, os.path.abspath(__file__), "--worker", side, "--config", config,
                   "--data", arguments.data, "--threads", str(arguments.threads), "--route", route]
        self.side = side if side == "torch" else f"mi-{route}"
        self.process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        reply = self.process.stdout.readline()
        if not reply:
            raise SystemExit(f"the {side} worker failed to start (see above)")

    def run(self, steps: int) -> list[dict]:
        self.process.stdin.write(f"{steps}\n")
        self.process.stdin.flush()
        reply = self.process.stdout.readline()
        if not reply:
            raise SystemExit(f"the {self.side} worker died (see above)")
        return json.loads(reply)

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait(timeout=60)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a Blender-format dataset (e.g. data/blocks100)")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="threads on both sides")
    parser.add_argument("--configs", default="lego,cpu")
    parser.add_argument("--rounds", type=int, default=5, help="alternations per config")
    parser.add_argument("--steps-per-round", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps per side first")
    parser.add_argument("--routes", default="rule", help="mi_nerf workers, one per route: rule, host, drjit")
    parser.add_argument("--worker", choices=("mi", "torch"), help=argparse.SUPPRESS)
    parser.add_argument("--route", default="rule", help=argparse.SUPPRESS)
    parser.add_argument("--config", help=argparse.SUPPRESS)
    arguments = parser.parse_args()
    if arguments.worker:
        serve(arguments.worker, arguments.config, arguments.data, arguments.threads, arguments.route)
        return

    from mi_nerf.fields import blas

    routes = arguments.routes.split(",")
    unknown = [route for route in routes if route not in blas.ROUTES]
    if unknown:
        parser.error(f"--routes: unknown route {unknown[0]!r} ({', '.join(blas.ROUTES)})")
    affinity = sorted(os.sched_getaffinity(0))
    print(f"threads {arguments.threads} on both sides, cores {affinity}, {arguments.rounds} rounds x "
          f"{arguments.steps_per_round} steps after {arguments.warmup} warm-up steps", flush=True)
    results = {}
    for name in arguments.configs.split(","):
        config = CONFIGS[name]
        workers = [*(Worker("mi", name, arguments, route) for route in routes), Worker("torch", name, arguments)]
        for worker in workers:
            worker.run(arguments.warmup)
        records = {worker.side: [] for worker in workers}
        for round_index in range(arguments.rounds):
            for worker in (workers if round_index % 2 == 0 else workers[::-1]):
                records[worker.side] += worker.run(arguments.steps_per_round)
        for worker in workers:
            worker.close()
        summary = {}
        for side, entries in records.items():
            seconds = statistics.median(entry["seconds"] for entry in entries)
            samples = entries[-1]["samples"]
            summary[side] = {"step_s": round(seconds, 4), "samples_per_step": samples,
                             "samples_per_s": round(samples / seconds),
                             "steps_s": [round(entry["seconds"], 4) for entry in entries],
                             "cpu_share": round(sum(entry["cpu_seconds"] for entry in entries)
                                                / sum(entry["seconds"] for entry in entries) / arguments.threads, 3)}
        torch_side = summary.pop("torch")
        ratios = {side: round(torch_side["step_s"] / entry["step_s"], 3) for side, entry in summary.items()}
        sample_ratios = {side: round(entry["samples_per_s"] / torch_side["samples_per_s"], 3)
                         for side, entry in summary.items()}
        results[name] = {"mi_nerf": summary, "pytorch": torch_side, "ratios": ratios, "sample_ratios": sample_ratios}
        mi_sides = " | ".join(f"{side} {entry['step_s']:.3f} s/step ({entry['samples_per_s']:,} samples/s, cpu share "
                              f"{entry['cpu_share']}; {ratios[side]:.2f}x a step, {sample_ratios[side]:.2f}x a sample)"
                              for side, entry in summary.items())
        print(f"{name}: {config['depth']}x{config['width']}, {config['samples_coarse']} + {config['samples_fine']} "
              f"samples, {config['rays']} rays | {mi_sides} | PyTorch {torch_side['step_s']:.3f} s/step "
              f"({torch_side['samples_per_s']:,} samples/s, cpu share {torch_side['cpu_share']}); x: PyTorch's time / "
              f"mi_nerf's", flush=True)
    print(json.dumps({"threads": arguments.threads, "cores": affinity, "rounds": arguments.rounds,
                      "ratios": {name: result["ratios"] for name, result in results.items()}, "configs": results}))


if __name__ == "__main__":
    main()
