"""Time packing generation: single cells of 200, 1600 and 6400 disks, and a batch of 64 x 200.

Usage::

    python benchmarks/bench_pack.py [--arch cpu] [--precision float64] [--sizes 200,1600,6400]
                                    [--batch 64] [--batch-n 200] [--mode cells|flat]

Every run uses the defaults of ``taichi_gem.packing.generate`` (p = 0.2 MPa, kn = 50 N/mm,
tolerances 1e-4 on stress and force balance, 1e-2 on |Sigma12|/p, 2e-2 on the aspect),
so the iteration counts include the re-jamming attempts. Kernel compilation is done by a
warm-up run first and is not timed. "us/disk/it" is wall time divided by the sum over
cells of disks x FIRE iterations; "CPU s" is the process CPU time (all threads), which
shows whether both cores were used.
"""

import argparse
import platform
import subprocess
import sys
import time


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown"


def run_case(gen, specs, mode):
    t0 = time.perf_counter()
    c0 = time.process_time()
    results = gen.generate_batch(specs, mode=mode)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    its = [rep.iterations for _, rep in results]
    work = sum(pk.n * rep.iterations for pk, rep in results)
    attempts = [rep.attempts for _, rep in results]
    return wall, cpu, its, work, attempts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--precision", default="float64")
    ap.add_argument("--sizes", default="200,1600,6400")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batch-n", type=int, default=200)
    ap.add_argument("--mode", default=None, choices=["cells", "flat"])
    args = ap.parse_args(argv)

    import os

    import taichi_gem
    from taichi_gem.packing import generate as gen

    rt = taichi_gem.init(arch=args.arch, precision=args.precision)
    gen.generate(16, seed=1, tol_shear=1.0, tol_aspect=1.0, mode=args.mode)  # compile
    cases = [(int(n), 1) for n in args.sizes.split(",") if n]
    if args.batch:
        cases.append((args.batch_n, args.batch))
    rows = []
    for n, cells in cases:
        specs = [gen.PackingSpec(n, seed=s) for s in range(1, cells + 1)]
        wall, cpu, its, work, attempts = run_case(gen, specs, args.mode)
        rows.append((n, cells, wall, cpu, its, work, attempts))
        print(f"  done n={n} cells={cells} in {wall:.1f} s", file=sys.stderr, flush=True)

    print(f"# taichi-gem packing benchmark, {time.strftime('%Y-%m-%d')}")
    print(f"# machine: {cpu_name()}, {os.cpu_count()} logical CPUs; arch {rt.arch} "
          f"({rt.resolved_arch}), {rt.precision}, mode {args.mode or 'default'}")
    print("| n | cells | wall s | CPU s | FIRE iterations (per cell) | attempts "
          "| us per disk per iteration |")
    print("|---:|---:|---:|---:|---|---|---:|")
    for n, cells, wall, cpu, its, work, attempts in rows:
        if cells == 1:
            it_s, at_s = f"{its[0]}", f"{attempts[0]}"
        else:
            it_s = f"mean {sum(its) / len(its):.0f}, max {max(its)}"
            at_s = f"mean {sum(attempts) / len(attempts):.1f}, max {max(attempts)}"
        print(f"| {n} | {cells} | {wall:.2f} | {cpu:.2f} | {it_s} | {at_s} "
              f"| {1e6 * wall / work:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
