"""The MLP's matrix products, Dr.Jit's ``@`` against mi_nerf.fields.blas's host sgemm, side by side.

    .venv/bin/python scripts/bench/gemm_speed.py [--threads 1] [--widths 64,128,256] [--columns 65536,131072]
                                                 [--repeats 7] [--thin]

For each width w and batch N it times, alternating the two routes in every repeat:

- forward  Y  = W X       (w x w)(w x N)
- dX       dX = W^T G     (w x w)^T (w x N)
- dW       dW = G X^T     (w x N)(w x N)^T, inner dimension N

Dr.Jit's side is ``dr.matmul`` with the same transposes (what its AD runs); the host side is
``mi_nerf.fields.blas.host_product``, timed from its call to the evaluated output tensor, so the
evaluation of the inputs, the host sync, the views and the wrapping of the result are all
included. Both inputs are evaluated beforehand. ``--clock cpu`` times by the process's CPU
time instead of the wall clock, which other processes on the same core do not inflate. ``--thin`` adds the MLP's narrow shapes (the
density and colour heads, the encoding inputs, small batches) that decide the route rule.
GFLOP/s are 2 m k n / time; the FMA ceiling of the development machine is ~310 GFLOP/s
(PLATFORM.md), and ``peak`` is a 2048^3 sgemm measured in the same run, which shows what the
core gives right now (it is shared with a second hyper-thread). The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

CEILING = 310.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="Dr.Jit and OpenBLAS threads")
    parser.add_argument("--widths", default="64,128,256")
    parser.add_argument("--columns", default="65536,131072")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--thin", action="store_true", help="also the narrow shapes behind the route rule")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="wall time, or the process's CPU time (robust when other processes share the "
                             "core; with one thread, GFLOP/s per CPU-second)")
    arguments = parser.parse_args()

    from mi_nerf import backend

    backend.use("llvm")
    import drjit as dr
    import numpy as np

    from mi_nerf.backend import TensorXf
    from mi_nerf.fields import blas

    dr.set_thread_count(arguments.threads)
    generator = np.random.default_rng(0)

    def tensor(shape):
        value = TensorXf(generator.standard_normal(shape, dtype=np.float32))
        dr.eval(value)
        return value

    def drjit_route(role, left, right):
        if role == "dX":
            return dr.matmul(left, right, At=True)
        if role == "dW":
            return dr.matmul(left, right, Bt=True)
        return left @ right

    def host_route(role, left, right):
        return blas.host_product(left, right, role, transpose_a=role == "dX", transpose_b=role == "dW")

    clock = time.perf_counter if arguments.clock == "wall" else time.process_time

    def seconds(function):
        start = clock()
        value = function()
        dr.eval(value)
        dr.sync_thread()
        return clock() - start

    def compare(rows, inner, columns, role):
        """Median seconds of both routes for one product, alternating them."""
        if role == "forward":
            left, right = tensor((rows, inner)), tensor((inner, columns))
        elif role == "dX":  # (rows x inner) is W^T: W is (inner x rows)
            left, right = tensor((inner, rows)), tensor((inner, columns))
        else:  # dW (rows x columns) = G (rows x inner) X^T, X (columns x inner)
            left, right = tensor((rows, inner)), tensor((columns, inner))
        reference = drjit_route(role, left, right).numpy()
        host = host_route(role, left, right).numpy()
        error = float(np.max(np.abs(host - reference)) / max(1e-30, float(np.max(np.abs(reference)))))
        times = {"drjit": [], "host": []}
        for _ in range(arguments.repeats):
            times["drjit"].append(seconds(lambda: drjit_route(role, left, right)))
            times["host"].append(seconds(lambda: host_route(role, left, right)))
        flop = 2.0 * rows * inner * columns
        result = {name: flop / statistics.median(values) / 1e9 for name, values in times.items()}
        result["speedup"] = result["host"] / result["drjit"]
        result["relative_error"] = error
        return result

    square = tensor((2048, 2048))
    peak_times = [seconds(lambda: blas.host_product(square, square, "peak")) for _ in range(3)]
    peak = 2.0 * 2048**3 / statistics.median(peak_times) / 1e9
    print(f"threads {arguments.threads}, {arguments.clock} clock; {blas.info()['blas']}; 2048^3 sgemm now: {peak:.0f} GFLOP/s "
          f"(ceiling {CEILING:.0f})")

    rows_out = []
    for width in [int(value) for value in arguments.widths.split(",")]:
        for columns in [int(value) for value in arguments.columns.split(",")]:
            shapes = {"forward": (width, width, columns), "dX": (width, width, columns), "dW": (width, columns, width)}
            for role, (m, k, n) in shapes.items():
                result = compare(m, k, n, role)
                rows_out.append({"width": width, "N": columns, "role": role, "m": m, "k": k, "n": n, **result})
                print(f"w {width:4d} N {columns:7d} {role:8s} drjit {result['drjit']:6.1f}  host {result['host']:6.1f} "
                      f"GFLOP/s ({100 * result['host'] / CEILING:3.0f}% of {CEILING:.0f})  x{result['speedup']:.2f}  "
                      f"rel.err {result['relative_error']:.1e}", flush=True)
    if arguments.thin:
        thin = []
        for columns in (1024, 4096, 16384, 65536):
            for rows, inner in ((1, 128), (3, 64), (16, 128), (64, 27), (128, 51), (64, 128)):
                thin.append((rows, inner, columns, "forward"))
                thin.append((inner, rows, columns, "dX"))
                thin.append((rows, columns, inner, "dW"))
        for m, k, n, role in thin:
            result = compare(m, k, n, role)
            rows_out.append({"role": role, "m": m, "k": k, "n": n, **result})
            print(f"thin {role:8s} m {m:4d} k {k:6d} n {n:6d}: drjit {result['drjit']:6.1f}  host {result['host']:6.1f}"
                  f"  x{result['speedup']:.2f}", flush=True)
    print(json.dumps({"threads": arguments.threads, "clock": arguments.clock, "peak_now": round(peak, 1), "ceiling": CEILING,
                      "blas": blas.info(), "results": [{key: (round(value, 4) if isinstance(value, float) else value)
                                                        for key, value in row.items()} for row in rows_out]}))


if __name__ == "__main__":
    main()
