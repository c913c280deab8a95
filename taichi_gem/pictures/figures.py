"""The figures of a finished (or stopped) run folder: curves, macro fields, probe cells.

``make_figures(OUT)`` reads only what ``taichi-gem run`` wrote (``run.json``, the CSVs, the
``fields`` series and ``probes/``) and writes PNGs into ``OUT/figures/``:

* ``specimen_curves.png``: for a specimen with ``top``, ``bottom``, ``left`` and ``right``
  node sets (a rectangle), the deviator stress q = sigma_axial - sigma_lateral and the
  volumetric strain against the axial strain (paper Fig. 10); the numbers are in
  ``specimen_curves.csv``. sigma_axial = -R_y(top) / width (compression positive, MPa per
  mm of thickness), sigma_lateral = the constant pressure on the sides, axial strain
  -(u_y(top) - u_y(bottom)) / height (compression positive), eps_vol =
  (u_y(top) - u_y(bottom)) / height + (u_x(right) - u_x(left)) / width (dilatancy
  positive).
* ``load_curve.png`` (and ``.csv``), for any other run with a displacement-controlled set:
  the load parameter |R| on that set against its displacement (Fig. 17).
* ``field_<name>_step_NNNNN.png``: the ``[run] render_fields`` (default volumetric strain
  and deviatoric-strain norm) on the deformed mesh at each render step (Figs. 11-13, 18),
  one colour scale per field for all steps.
* ``probe_<name>_{forces,motion,cracks}_step_NNNNN.png``: the probe cells (Figs. 14, 15,
  19); motion is the increment since the previous written step; cracks only for cells
  with bonds.

The render steps are the scene's ``[run] render_steps`` that were written (-1: the last
written step), or the last written step.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

SPECIMEN_SETS = ("top", "bottom", "left", "right")
NORM_FIELDS = ("dev_strain", "dev_stress")  # non-negative by definition


def _read_csv(path) -> dict:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    head, body = rows[0], np.array(rows[1:], dtype=np.float64).reshape(-1, len(rows[0]))
    return {k: body[:, i] for i, k in enumerate(head)}


def specimen_curves(out) -> dict | None:
    """Axial strain, deviator stress and volumetric strain of a rectangular specimen run
    (see the module docstring), or None when the run lacks the four side sets."""
    out = Path(out)
    info = json.loads((out / "run.json").read_text())
    sp = info.get("specimen")
    d = _read_csv(out / "load_displacement.csv")
    need = [f"{s}_{c}" for s in SPECIMEN_SETS for c in ("ux_mm", "uy_mm")] + ["top_Ry_N"]
    if sp is None or any(k not in d for k in need):
        return None
    W, H = sp["width_mm"], sp["height_mm"]
    ey = (d["top_uy_mm"] - d["bottom_uy_mm"]) / H
    ex = (d["right_ux_mm"] - d["left_ux_mm"]) / W
    s_ax = -d["top_Ry_N"] / W
    lateral = float(sp.get("lateral_MPa", 0.0))
    return {"step": d["step"], "load_factor": d["load_factor"], "eps_axial": -ey,
            "sigma_axial": s_ax, "q": s_ax - lateral, "eps_vol": ey + ex,
            "lateral_MPa": lateral}


def _save(fig, path) -> Path:
    """Write a matplotlib figure as PNG (folders made), close it, return the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def load_curve(out) -> dict | None:
    """Load parameter against displacement of the run's load set (paper Fig. 17).

    The load set is ``run.json`` ``load_set`` (``[path] unload``, else the first set with a
    prescribed non-zero displacement); load = |R|, the norm of the summed reaction on the
    set (N per mm of thickness); displacement = |u|, the norm of the set's mean
    displacement (mm). None when the run has no load set.
    """
    out = Path(out)
    info = json.loads((out / "run.json").read_text())
    name = info.get("load_set")
    d = _read_csv(out / "load_displacement.csv")
    if not name or f"{name}_Rx_N" not in d:
        return None
    R = np.hypot(d[f"{name}_Rx_N"], d[f"{name}_Ry_N"])
    u = np.hypot(d[f"{name}_ux_mm"], d[f"{name}_uy_mm"])
    return {"step": d["step"], "load_factor": d["load_factor"], "u": u, "load": R,
            "set": name}


def plot_load_curve(c, path, title=""):
    """|R| against |u| with the load steps numbered (:func:`load_curve`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.plot(c["u"], c["load"], "o-", ms=3)
    for k, x, y in zip(c["step"], c["u"], c["load"]):
        ax.annotate(str(int(k)), (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set(xlabel=f"displacement |u| of {c['set']} (mm)",
           ylabel=f"load parameter |R| on {c['set']} (N/mm)", title=title)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_specimen_curves(runs, path):
    """Deviator stress and volumetric strain against axial strain, one line per run.

    ``runs``: list of (label, curves) with curves from :func:`specimen_curves`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for label, c in runs:
        a1.plot(100 * c["eps_axial"], c["q"], marker=".", label=label)
        a2.plot(100 * c["eps_axial"], 100 * c["eps_vol"], marker=".", label=label)
    a1.set(xlabel="axial strain (%)", ylabel="deviator stress q (MPa)")
    a2.set(xlabel="axial strain (%)", ylabel="volumetric strain (%, dilatancy > 0)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend()
    return _save(fig, path)


def written_steps(out) -> list[int]:
    """Load steps of the ``fields`` series in a run folder, ascending."""
    return sorted(int(p.stem[5:]) for p in (Path(out) / "fields").glob("step_*.vtu"))


def make_figures(out, steps=None) -> list[Path]:
    """Write every figure of the run folder ``out`` (module docstring); returns the paths."""
    from taichi_gem.pictures import render
    from taichi_gem.io.probes import read_snapshot, snapshot_steps

    out = Path(out)
    if not (out / "run.json").is_file():
        raise ValueError(f"{out}: not a run folder (no run.json)")
    info = json.loads((out / "run.json").read_text())
    written = written_steps(out)
    if not written:
        raise ValueError(f"{out}: the run wrote no load step yet")
    want = list(steps) if steps else list(info.get("render_steps") or [])
    want = [written[-1] if s == -1 else s for s in want]  # -1: the last written step
    stages = sorted({s for s in want if s in written}) or [written[-1]]
    fig = out / "figures"
    paths = []
    curves = specimen_curves(out)
    if curves is not None:
        paths.append(plot_specimen_curves([(info.get("title") or out.name, curves)],
                                          fig / "specimen_curves.png"))
        _curve_csv(fig / "specimen_curves.csv", curves,
                   ("step", "load_factor", "eps_axial", "sigma_axial", "q", "eps_vol"))
    else:
        lc = load_curve(out)
        if lc is not None:
            paths.append(plot_load_curve(lc, fig / "load_curve.png", info.get("title") or ""))
            _curve_csv(fig / "load_curve.csv", lc, ("step", "load_factor", "u", "load"))
    magnify = float(info.get("magnify", 1.0))
    for field in info.get("render_fields") or ("eps_vol", "dev_strain"):
        clim = _field_range(out, stages, field)
        for s in stages:
            paths.append(render.render_field(
                out / "fields" / f"step_{s:05d}.vtu", field,
                fig / f"field_{field}_step_{s:05d}.png", magnify=magnify, clim=clim,
                title=f"{field}, load step {s} (displacements x{magnify:g})"))
    for name in sorted((info.get("probes") or {})):
        folder = out / "probes" / name
        have = snapshot_steps(folder)
        for s in stages:
            if s not in have:
                continue
            snap = read_snapshot(folder / f"step_{s:05d}.npz")
            tag = f"probe {name} (gp {snap['gp']}), load step {s}"
            paths.append(render.render_forces(snap, fig / f"probe_{name}_forces_step_{s:05d}.png",
                                              f"{tag}: normal forces"))
            prev = [p for p in have if p < s]
            if prev:
                before = read_snapshot(folder / f"step_{prev[-1]:05d}.npz")
                paths.append(render.render_motion(
                    before, snap, fig / f"probe_{name}_motion_step_{s:05d}.png",
                    f"{tag}: motion since step {prev[-1]}"))
            if np.any(snap["bond"] != 0) or len(snap["cracks"]):
                paths.append(render.render_cracks(
                    snap, fig / f"probe_{name}_cracks_step_{s:05d}.png", f"{tag}:"))
    return paths


def _curve_csv(path, curves, keys) -> None:
    """The columns ``keys`` of a curve dict as CSV (the step as an integer)."""
    from taichi_gem.io.output import write_csv

    write_csv(path, keys, [[int(r[0])] + [float(v) for v in r[1:]]
                           for r in np.column_stack([curves[k] for k in keys])])


def _field_range(out, stages, field):
    import meshio

    lo, hi = np.inf, -np.inf
    for s in stages:
        m = meshio.read(Path(out) / "fields" / f"step_{s:05d}.vtu")
        v = m.point_data[f"{field}_nodal"]
        lo, hi = min(lo, float(v.min())), max(hi, float(v.max()))
    if field in NORM_FIELDS:  # the nodal extrapolation of a norm can dip below 0
        lo = max(lo, 0.0)
    if not hi > lo:
        hi = lo + max(abs(lo), 1e-12)
    return (lo, hi)
