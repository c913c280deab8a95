"""Qualification of unit cells as RVEs (paper section 4.1, Figs. 7 and 8).

Series A (aspect 1) and Series B (aspect 2) sub-cells are cut from the reference cell
A100 (1600 disks, 0.2 MPa, kn = 50 N/mm) and re-equilibrated at 0.2 MPa with
:func:`taichi_gem.packing.generate.subcell_batch`. Every cell, A100 included, is loaded twice in
ONE :class:`taichi_gem.cell.batch.CellBatch`: once under E_V = xi diag(1, 0) and once under
E_H = xi diag(0, 1), compressive (xi < 0 in the tension-positive convention of the code;
the paper's xi is quoted as a positive magnitude). The indicators are (43)-(46):

    S_I = sqrt(Sigma : Sigma),  S_bar = (S_V + S_H) / 2,
    Sigma_dim = |S_bar0 - S_bar| / S_bar0   (S_bar0: Model A100),
    Sigma_iso = |S_V - S_H| / S_bar,

and the geometrical deviation from isotropy is Pi1 / Pi2 - 1 of the fabric tensor (42)
in the equilibrated initial state (Fig. 7).

Choices not fixed by the paper (see docs/validation.md): the windows all start at the
origin of the reference cell (one window per model, as in Fig. 5, no averaging over
positions); Series B windows are taller than wide (L2 = 2 L1) and exist only for
lambda <= 0.75 (a 1:2 window with larger lambda does not fit in A100); lambda = 0.1
is skipped (its re-equilibration does not meet the default tolerances).

Usage::

    python examples/rve_qualification.py [--reduced] [--out DIR] [--arch cpu]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
from taichi_gem.cell import solver as cell_solver

LAMBDAS_A = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
LAMBDAS_B = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
LAMBDAS_REDUCED = (0.2, 0.3, 0.4)
DXI = 1.0e-3  # loading increment of |xi|
XI_RECORD = (0.01, 0.03)
XI_MAX = 0.03
XI_MAX_REDUCED = 0.003
MIN_STEP = DXI / 16.0  # smallest sub-step before a cell is declared failed
MIN_STEP_REDUCED = DXI / 4.0  # (reduced run: give up sooner, keeps the test short)

KN, KT, PHI = 50.0, 35.0, 25.0
PRESSURE = 0.2


def _models(lams_a, lams_b):
    """[(name, series, lam)] with A100 first."""
    out = [("A100", "A", 1.0)]
    out += [(f"A{round(100 * l):03d}", "A", l) for l in lams_a]
    out += [(f"B{round(100 * l):03d}", "B", l) for l in lams_b]
    return out


def _ensure_init(arch="cpu"):
    import taichi_gem

    try:
        taichi_gem.init(arch, "float64")
    except Exception as exc:  # already initialised in this process
        if "already" not in str(exc).lower():
            raise


_LOOP_VARS = ("xi", "h", "failed", "n_fail", "n_sub", "n_newton", "stresses", "fabrics")


def _save_progress(path, b, done, key, loop):
    """Write the batch state and the loop variables after ``done`` targets (atomic)."""
    arrays = {f"batch_{k}": v for k, v in b.state_dict().items()}
    arrays.update({f"loop_{k}": np.asarray(loop[k]) for k in _LOOP_VARS})
    arrays.update(done=np.array(done), key=np.array(key))
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    tmp.replace(path)


def _load_progress(path, b, key):
    """Restore a :func:`_save_progress` file into ``b``; (done, loop) or None when absent.

    A file written for another study (``key``: models, xi targets, disk counts) is ignored.
    """
    if path is None or not Path(path).exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        if str(z["key"]) != key:
            return None
        b.load_state({k[6:]: z[k] for k in z.files if k.startswith("batch_")})
        loop = {k: z[f"loop_{k}"] for k in _LOOP_VARS}
        done = int(z["done"])
    loop["stresses"] = list(loop["stresses"])
    loop["fabrics"] = list(loop["fabrics"])
    return done, loop


def _load_path(b, dirs, xi_targets, log, failed0=None, min_step=MIN_STEP,
               progress=None, key=""):
    """Drive every cell c along xi * dirs[c] to each target in xi_targets.

    Cells advance with their own sub-steps (start DXI; halved for a cell whose step did not
    converge, doubled back after a success); a target is reached by every cell before any
    moves on. Returns stresses (T, C, 2, 2) at the targets, the per-cell count of failed
    sub-steps, of sub-steps, of Newton iterations, and a failure mask.

    progress: a path; after every target the batch state and the loop variables are
    written there, and a run that finds the file (same ``key``) resumes after the last
    target it holds, bitwise as if never stopped.
    """
    C = b.C
    xi = np.zeros(C)
    h = np.full(C, DXI)
    failed = np.zeros(C, dtype=bool) if failed0 is None else failed0.copy()
    n_fail = np.zeros(C, dtype=int)
    n_sub = np.zeros(C, dtype=int)
    n_newton = np.zeros(C, dtype=int)
    stresses, fabrics = [], []
    start = 0
    resumed = _load_progress(progress, b, key)
    if resumed is not None:
        start, loop = resumed
        xi, h, failed = loop["xi"].copy(), loop["h"].copy(), loop["failed"].copy()
        n_fail, n_sub, n_newton = (loop[k].copy() for k in ("n_fail", "n_sub", "n_newton"))
        stresses, fabrics = loop["stresses"], loop["fabrics"]
        log(f"  resumed after |xi| = {xi_targets[start - 1]:.4f} from {progress}")
    for target in xi_targets[start:]:
        while True:
            todo = (~failed) & (xi < target - 1e-12)
            if not todo.any():
                break
            step = np.where(todo, np.minimum(h, target - xi), 0.0)
            dE = -step[:, None, None] * dirs  # compressive: xi < 0 (tension-positive)
            rep = cell_solver.solve_step(b, dE, todo)
            conv = np.asarray(rep.converged, dtype=bool) & todo
            bad = todo & ~conv
            n_newton[todo] += np.asarray(rep.iterations)[todo]
            if conv.any():
                b.commit(cells=conv)
                xi[conv] += step[conv]
                n_sub[conv] += 1
                h[conv] = np.minimum(DXI, 2.0 * h[conv])
            if bad.any():
                b.revert(cells=bad)
                n_fail[bad] += 1
                h[bad] *= 0.5
                newly = bad & (h < min_step)
                if newly.any():
                    failed |= newly
                    log(f"  cells {np.flatnonzero(newly).tolist()} failed at xi={xi[newly]}")
        Sg = b.stress()
        Sg[failed] = np.nan  # a failed cell's stress is stale: not at this xi
        stresses.append(Sg)
        fabrics.append(b.fabric_tensor())
        log(f"  |xi| = {target:.4f}: sub-steps so far {int(n_sub.sum())}, "
            f"failed {int(n_fail.sum())}")
        if progress is not None:
            _save_progress(progress, b, len(stresses), key, dict(
                xi=xi, h=h, failed=failed, n_fail=n_fail, n_sub=n_sub, n_newton=n_newton,
                stresses=stresses, fabrics=fabrics))
    return np.array(stresses), np.array(fabrics), n_fail, n_sub, n_newton, failed


def run(reduced: bool = False, arch: str = "cpu", log=print, progress=None) -> dict:
    """Prepare the cells, load them, and return the results (plain lists, JSON-able).

    progress: optional path of a progress file (see :func:`_load_path`): a killed run
    started again with the same file resumes at the last |xi| target it reached.
    """
    _ensure_init(arch)
    from taichi_gem.packing import disks as packing, generate
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams, SolverSettings

    lams_a = LAMBDAS_REDUCED if reduced else LAMBDAS_A
    lams_b = LAMBDAS_REDUCED if reduced else LAMBDAS_B
    xi_max = XI_MAX_REDUCED if reduced else XI_MAX
    n_steps = int(round(xi_max / DXI))
    xi_targets = [DXI * (k + 1) for k in range(n_steps)]
    timings = {}

    t0 = time.perf_counter()
    ref = packing.read_packing(generate.reference_packing_path())
    models = _models(lams_a, lams_b)
    specs = [generate.SubcellSpec(lam, 1.0 if s == "A" else 2.0) for _, s, lam in models[1:]]
    subs = generate.subcell_batch(ref, specs, pressure=PRESSURE, kn=KN)
    packs = [ref] + [p for p, _ in subs]
    reports = [None] + [r for _, r in subs]
    timings["subcells_s"] = time.perf_counter() - t0
    log(f"sub-cells: {len(subs)} in {timings['subcells_s']:.1f} s")

    # one batch: every model twice (V then H)
    M = len(packs)
    t0 = time.perf_counter()
    b = CellBatch(packs + packs, ContactParams(kn=KN, kt=KT, phi_deg=PHI),
                  SolverSettings(tol_eq=1e-6))
    rep = cell_solver.solve_step(b, np.zeros((2, 2)))
    init_failed = ~np.asarray(rep.converged, dtype=bool)
    if init_failed.any():
        log(f"initial equilibrium failed for cells {np.flatnonzero(init_failed).tolist()}"
            " (left out of the loading)")
    b.commit()
    S_init = b.stress()
    P0 = b.fabric_tensor()
    timings["equilibrate_s"] = time.perf_counter() - t0

    dirs = np.zeros((2 * M, 2, 2))
    dirs[:M, 0, 0] = 1.0  # E_V
    dirs[M:, 1, 1] = 1.0  # E_H
    t0 = time.perf_counter()
    S, F, n_fail, n_sub, n_newton, failed = _load_path(
        b, dirs, xi_targets, log, init_failed,
        MIN_STEP_REDUCED if reduced else MIN_STEP, progress=progress,
        key=json.dumps([[m[0] for m in models], xi_targets, [int(p.n) for p in packs]]))
    timings["loading_s"] = time.perf_counter() - t0
    log(f"loading: {n_steps} steps x {2 * M} cells in {timings['loading_s']:.1f} s")

    # indicators
    SI = np.sqrt(np.einsum("tcab,tcab->tc", S, S))  # (T, 2M)
    SV, SH = SI[:, :M], SI[:, M:]
    Sbar = 0.5 * (SV + SH)
    # reference S_bar0: A100; where A100 did not reach xi (solver failure, see docs), the
    # largest Series A cell that did, recorded in "reference_model"
    order = [i for i in np.argsort([-m[2] for m in models]) if models[i][1] == "A"]
    ref_idx = []
    for t in range(len(xi_targets)):
        ok = [i for i in order if np.isfinite(Sbar[t, i])]
        ref_idx.append(ok[0] if ok else 0)
    S0 = Sbar[np.arange(len(xi_targets)), ref_idx][:, None]
    Sdim = np.abs(S0 - Sbar) / S0
    Siso = np.abs(SV - SH) / Sbar
    ev = np.linalg.eigvalsh(P0[:M])  # ascending
    fab_aniso = ev[:, 1] / ev[:, 0] - 1.0
    ev_h = np.linalg.eigvalsh(P0[M:])
    fab_aniso_h = ev_h[:, 1] / ev_h[:, 0] - 1.0  # the H copy: identical cells

    out = {
        "reduced": bool(reduced),
        "xi": xi_targets,
        "models": [m[0] for m in models],
        "series": [m[1] for m in models],
        "lam": [m[2] for m in models],
        "n_disks": [int(p.n) for p in packs],
        "cell_mm": [[float(v) for v in p.cell] for p in packs],
        "void_ratio": [float(p.void_ratio()) for p in packs],
        "pressure_init": (-0.5 * np.trace(S_init[:M], axis1=1, axis2=2)).tolist(),
        "n_contacts_init": np.asarray(b.contact_counts())[:M].tolist(),
        "fabric_anisotropy": fab_aniso.tolist(),
        "fabric_anisotropy_copy": fab_aniso_h.tolist(),
        "generator_fabric_anisotropy": [float(ref.meta.get("fabric_anisotropy", "nan"))]
        + [float(r.fabric_anisotropy) for r in reports[1:]],
        "stress_V": S[:, :M].tolist(),  # (T, M, 2, 2) MPa
        "stress_H": S[:, M:].tolist(),
        "S_V": SV.tolist(),
        "S_H": SH.tolist(),
        "S_bar": Sbar.tolist(),
        "Sigma_dim": Sdim.tolist(),
        "reference_model": [models[i][0] for i in ref_idx],
        "Sigma_iso": Siso.tolist(),
        "failed_substeps_V": n_fail[:M].tolist(),
        "failed_substeps_H": n_fail[M:].tolist(),
        "substeps_V": n_sub[:M].tolist(),
        "substeps_H": n_sub[M:].tolist(),
        "newton_V": n_newton[:M].tolist(),
        "newton_H": n_newton[M:].tolist(),
        "init_failed": (init_failed[:M] | init_failed[M:]).tolist(),
        "failed_V": failed[:M].tolist(),
        "failed_H": failed[M:].tolist(),
        "timings_s": timings,
    }
    return out


def _at(results, xi):
    """Index of the recorded |xi| closest to xi (or None when not reached)."""
    x = np.asarray(results["xi"])
    k = int(np.argmin(np.abs(x - xi)))
    return k if abs(x[k] - xi) < 1e-9 else None


def write_csv(results, path):
    xis = [x for x in XI_RECORD if _at(results, x) is not None] or [results["xi"][-1]]
    cols = ["model", "series", "lambda", "n_disks", "void_ratio", "fabric_anisotropy"]
    for x in xis:
        tag = f"{x:g}"
        cols += [f"S_V@{tag}", f"S_H@{tag}", f"Sigma_dim@{tag}", f"Sigma_iso@{tag}"]
    cols += ["failed_substeps_V", "failed_substeps_H", "newton_V", "newton_H"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i, name in enumerate(results["models"]):
            row = [name, results["series"][i], results["lam"][i], results["n_disks"][i],
                   f"{results['void_ratio'][i]:.5f}", f"{results['fabric_anisotropy'][i]:.5f}"]
            for x in xis:
                k = _at(results, x)
                if k is None:
                    k = len(results["xi"]) - 1
                row += [f"{results['S_V'][k][i]:.6f}", f"{results['S_H'][k][i]:.6f}",
                        f"{results['Sigma_dim'][k][i]:.5f}", f"{results['Sigma_iso'][k][i]:.5f}"]
            row += [results["failed_substeps_V"][i], results["failed_substeps_H"][i],
                    results["newton_V"][i], results["newton_H"][i]]
            w.writerow(row)


def render(results, out_dir):
    """Write fig7_fabric.png, fig8_xi*.png, rve_qualification.csv/.json to out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ser = np.array(results["series"])
    lam = np.array(results["lam"])
    srt = np.argsort(lam, kind="stable")  # plot each series in order of lambda
    a = srt[ser[srt] == "A"]
    bs = srt[ser[srt] == "B"]
    files = []

    fa = 100.0 * np.array(results["fabric_anisotropy"])
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.plot(lam[a], fa[a], "o-", label="Series A (aspect 1)")
    ax.plot(lam[bs], fa[bs], "s--", label="Series B (aspect 2)")
    ax.axhline(0.8, color="grey", lw=0.8, ls=":", label="0.8 % (paper, $\\lambda>0.4$)")
    ax.set_xlabel("characteristic length $\\lambda$")
    ax.set_ylabel("$\\Pi_1/\\Pi_2 - 1$ (%)")
    ax.set_title("Deviation from geometrical isotropy (cf. Fig. 7)")
    ax.set_xlim(0, 1.05)
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "fig7_fabric.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(p)

    xis = [x for x in XI_RECORD if _at(results, x) is not None] or [results["xi"][-1]]
    for x in xis:
        k = _at(results, x)
        if k is None:
            k = len(results["xi"]) - 1
        sd = 100.0 * np.array(results["Sigma_dim"][k])
        si = 100.0 * np.array(results["Sigma_iso"][k])
        fig, ax = plt.subplots(figsize=(5, 3.6))
        ax.plot(lam[a], sd[a], "o-", color="C0", label="$\\Sigma^{dim}$, Series A")
        ax.plot(lam[bs], sd[bs], "s-", color="C1", label="$\\Sigma^{dim}$, Series B")
        ax.plot(lam[a], si[a], "o--", color="C0", mfc="none", label="$\\Sigma^{iso}$, Series A")
        ax.plot(lam[bs], si[bs], "s--", color="C1", mfc="none",
                label="$\\Sigma^{iso}$, Series B")
        ax.axhline(5.0, color="grey", lw=0.8, ls=":", label="5 %")
        ax.set_xlabel("characteristic length $\\lambda$")
        ax.set_ylabel("relative value (%)")
        ref = results.get("reference_model", ["A100"] * len(results["xi"]))[k]
        ax.set_title(f"$\\Sigma^{{dim}}$, $\\Sigma^{{iso}}$ at $|\\xi|$ = {x:g} (cf. Fig. 8)\n"
                     f"reference $\\bar S^0$: {ref}; cells that did not reach $\\xi$ omitted",
                     fontsize=9)
        ax.set_xlim(0, 1.05)
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"fig8_xi{x:g}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)

    # the stress norms themselves, per direction (shows which cells reached xi)
    fig, axs = plt.subplots(1, len(xis), figsize=(5 * len(xis), 3.6), squeeze=False)
    for ax, x in zip(axs[0], xis):
        k = _at(results, x)
        if k is None:
            k = len(results["xi"]) - 1
        for key, mk, lab in (("S_V", "o", "$S_V$"), ("S_H", "s", "$S_H$")):
            v = np.array(results[key][k])
            ax.plot(lam[a], v[a], mk + "-", color="C0", mfc="none" if key == "S_H" else None,
                    label=lab + ", Series A")
            ax.plot(lam[bs], v[bs], mk + "--", color="C1",
                    mfc="none" if key == "S_H" else None, label=lab + ", Series B")
        ax.set_xlabel("characteristic length $\\lambda$")
        ax.set_ylabel("$\\sqrt{\\Sigma:\\Sigma}$ (MPa)")
        ax.set_title(f"stress norms at $|\\xi|$ = {x:g}", fontsize=9)
        ax.set_xlim(0, 1.05)
        ax.legend(fontsize=7)
    fig.tight_layout()
    p = out / "stress_norms.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(p)

    p = out / "rve_qualification.csv"
    write_csv(results, p)
    files.append(p)
    p = out / "rve_qualification.json"
    if not p.exists() or json.loads(p.read_text()) != results:
        p.write_text(json.dumps(results, indent=1))
    files.append(p)
    return files


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reduced", action="store_true",
                    help=f"lambdas {LAMBDAS_REDUCED}, |xi| up to {XI_MAX_REDUCED}")
    ap.add_argument("--out", default="examples/out/rve_qualification")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--render-only", action="store_true",
                    help="re-draw the figures from OUT/rve_qualification.json")
    args = ap.parse_args(argv)
    if args.render_only:
        res = json.loads((Path(args.out) / "rve_qualification.json").read_text())
        for f in render(res, args.out):
            print(f"wrote {f}")
        return 0
    t0 = time.perf_counter()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    res = run(reduced=args.reduced, arch=args.arch,
              progress=Path(args.out) / "progress.npz")
    res["timings_s"]["total_s"] = time.perf_counter() - t0
    files = render(res, args.out)
    print(f"total {res['timings_s']['total_s']:.1f} s")
    for f in files:
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
