"""Cost of sharding the cells over Ray workers (taichi_gem.coupling.shards), on one scene.

The reduced biaxial example (0.2 MPa, ``--mesh`` 1x2 elements = 8 Gauss points, cells of
``--disks`` disks generated from seed 1, ``--steps`` load steps) run in this process and with each
``--workers N`` on a local Ray cluster, after a warm-up run of each (kernel compilation and
the workers' start are not in the timed runs; the start is timed apart), then ``--repeat``
rounds of one run of each in turn, the fastest run of each kept.
Per configuration: the load steps' wall time, the cell trials, and per trial the array
bytes the driver sent and received (solve and tangent fan-outs), the wall time of those
fan-outs and, of it, the slowest worker's compute (the rest is what sharding costs a
trial), the bytes of a checkpoint's cell state gathered, the latency of an empty fan-out
to every worker (``--pings`` of them: median and 95th percentile), and whether the results
are the single-process bits.

    python benchmarks/bench_shards.py [--steps 12] [--workers 1 2] [--pings 200] [--disks 64]
                                      [--mesh 1x2] [--stop-after N] [--repeat 3]
"""

import argparse
import logging
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def scene_of(packing, steps, nx, ny):
    from taichi_gem.cli.example import biaxial_scene
    from taichi_gem.io.scene import parse_scene

    data = biaxial_scene(0.2, str(packing), False, size=(nx, ny, steps))
    data["run"]["figures"] = False
    return parse_scene(data, "biaxial (reduced)", Path.cwd())


def timed_run(scene, out, workers=None, stop_after=None):
    """Seconds of a whole run_scene, its trials, and the cells' seconds (convergence.csv)."""
    from taichi_gem.coupling.run import run_scene

    t0 = time.perf_counter()
    summary = run_scene(scene, out, workers=workers, progress=False, stop_after=stop_after)
    wall = time.perf_counter() - t0
    assert summary.status in ("finished", "stopped"), summary
    trials = len((out / "trials.csv").read_text().strip().splitlines()) - 1
    conv = np.genfromtxt(out / "convergence.csv", delimiter=",", names=True)
    return wall, trials, float(np.sum(conv["cell_s"]))


def pings(workers, n):
    """Latency (s) of ``n`` empty fan-outs to every worker: median, 95th percentile."""
    t = []
    every = {k: () for k in range(workers.n)}
    for _ in range(n):
        t0 = time.perf_counter()
        workers.fan_out("ping", every)
        t.append(time.perf_counter() - t0)
    return float(np.median(t)), float(np.percentile(t, 95))


def measure(scene, out, stop, workers=None) -> dict:
    """One timed run: its wall time, trials, cell time per trial and, sharded, what the
    solve and tangent fan-outs cost per trial."""
    wall, trials, cells = timed_run(scene, out, workers, stop)
    row = {"wall": wall, "trials": trials, "cells": cells / trials,
           "bits": (out / "load_displacement.csv").read_text()}
    if workers is not None:
        tr = workers.last_batch.traffic
        fan = ("solve", "tangent")
        row["moved"] = sum(tr.sent.get(m, 0) + tr.received.get(m, 0) for m in fan) / trials
        row["fan"] = sum(tr.seconds.get(m, 0.0) for m in fan) / trials
        row["busy"] = sum(tr.busy.get(m, 0.0) for m in fan) / trials
        row["calls"] = sum(tr.calls.get(m, 0) for m in fan) / trials
        row["state"] = (tr.received["state_dict"] / tr.calls["state_dict"]
                        if tr.calls.get("state_dict") else 0)
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--pings", type=int, default=200)
    ap.add_argument("--disks", type=int, default=64)
    ap.add_argument("--mesh", default="1x2", help="elements NXxNY (4 Gauss points each)")
    ap.add_argument("--stop-after", type=int, default=None, help="load steps run (default all)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds (one run of each, in turn)")
    args = ap.parse_args()
    nx, ny = (int(v) for v in args.mesh.split("x"))

    import ray

    import taichi_gem
    from taichi_gem.coupling.shards import Workers
    from taichi_gem.packing import generate
    from taichi_gem.packing.disks import write_packing

    taichi_gem.init("cpu", "float64")
    tmp = Path(tempfile.mkdtemp(prefix="bench_shards_"))
    pk, _ = generate.generate(args.disks, 0.2, 50.0, seed=1)
    write_packing(tmp / "cell.csv", pk)
    scene = scene_of(tmp / "cell.csv", args.steps, nx, ny)
    stop = args.stop_after
    ray.init(address="local", num_cpus=sum(args.workers), include_dashboard=False,
             log_to_driver=False, logging_level=logging.WARNING)
    pools, starts = {}, {}
    for n in args.workers:
        pools[n] = Workers(n)
        t0 = time.perf_counter()
        pools[n].start()
        starts[n] = time.perf_counter() - t0
    configs = [None] + list(args.workers)
    for n in configs:  # warm-up: kernels compiled in every process
        timed_run(scene, tmp / f"warm{n}", pools.get(n), stop)
    best = {}
    for r in range(args.repeat):  # in turn, so that a busy spell of the machine hits all
        for n in configs:
            row = measure(scene, tmp / f"run{n}_{r}", stop, pools.get(n))
            if n not in best or row["wall"] < best[n]["wall"]:
                best[n] = row
    lat = {n: pings(pools[n], args.pings) for n in args.workers}
    for w in pools.values():
        w.close()
    ray.shutdown()
    ref = best[None]["bits"]
    print(f"{platform.processor() or platform.machine()}, {stop or args.steps} of "
          f"{args.steps} load steps, {4 * nx * ny} Gauss points x {args.disks} disks, "
          f"best of {args.repeat}\n")
    print("| run | workers' start (s) | run (s) | trials | cells per trial (ms) | fan-outs "
          "per trial | bytes per trial | fan-outs per trial (ms) | of it compute (ms) | "
          "overhead per trial (ms) | cell state per checkpoint (kB) | empty fan-out (ms, "
          "median / p95) | same bits |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    b = best[None]
    print(f"| one process | - | {b['wall']:.2f} | {b['trials']} | {1e3 * b['cells']:.1f} | "
          "- | - | - | - | - | - | - | - |")
    for n in args.workers:
        b = best[n]
        print(f"| {n} worker{'s' if n > 1 else ''} | {starts[n]:.1f} | {b['wall']:.2f} | "
              f"{b['trials']} | {1e3 * b['cells']:.1f} | {b['calls']:.2f} | "
              f"{b['moved']:,.0f} | {1e3 * b['fan']:.1f} | {1e3 * b['busy']:.1f} | "
              f"{1e3 * (b['fan'] - b['busy']):.1f} | {b['state'] / 1e3:,.0f} | "
              f"{1e3 * lat[n][0]:.2f} / {1e3 * lat[n][1]:.2f} | "
              f"{'yes' if b['bits'] == ref else 'NO'} |")


if __name__ == "__main__":
    main()
