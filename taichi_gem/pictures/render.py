"""Offscreen pyvista renders: granular cells (force networks, motion, cracks) and macro fields.

No display is needed (``pyvista.Plotter(off_screen=True)``); every function writes one PNG
and returns its path. The geometry builders (:func:`force_network`, :func:`disk_polygons`)
are plain numpy so that tests can check what is drawn, not only that something is.

Conventions: the cell is drawn in its current shape (cell matrix H), disks wrapped into the
primary cell; a contact is a segment from disk i's centre along its branch vector l (so
chains that leave the cell end at the periodic image of their partner).

* **force network** (paper Fig. 15): one filled bar per compressed contact, width
  proportional to the normal force, ``width_max`` (default 0.6 mean radius) at the largest
  force of the frame; bonded contacts in tension are drawn thin and red.
* **motion** (Fig. 14): arrows of the non-affine displacement increment H (s - s_prev)
  between two snapshots, disks coloured by their rotation (rad).
* **cracks** (Fig. 19): broken bonds at their break position, tension (red) and shear
  (blue) marked apart, over a faint force network.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

N_SEG = 24  # polygon sides of a disk


def wrapped_centres(snap: dict) -> np.ndarray:
    """(n, 2) disk centres wrapped into the primary cell, mm."""
    s = np.asarray(snap["s"], dtype=np.float64)
    return (np.mod(s, 1.0)) @ np.asarray(snap["H"]).T


def disk_polygons(x: np.ndarray, r: np.ndarray, nseg: int = N_SEG):
    """Points (n*nseg, 3) and pyvista face array of one polygon per disk."""
    ang = np.linspace(0.0, 2.0 * np.pi, nseg, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    pts = (x[:, None, :] + r[:, None, None] * ring[None]).reshape(-1, 2)
    ids = np.arange(len(x) * nseg).reshape(len(x), nseg)
    faces = np.column_stack([np.full(len(x), nseg), ids]).ravel()
    return np.column_stack([pts, np.zeros(len(pts))]), faces


def force_network(x, ci, l, N, width_max, z=0.01):
    """Bars of the compressed contacts: width proportional to N (largest N -> width_max).

    Returns (points (4k, 3), faces, widths (k,), kept contact indices (k,)).
    """
    N = np.asarray(N, dtype=np.float64)
    keep = np.nonzero(N > 0)[0]
    if len(keep) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0), keep
    a = x[ci[keep]]
    d = np.asarray(l)[keep]
    length = np.linalg.norm(d, axis=1)
    t = d / np.maximum(length, 1e-300)[:, None]
    nrm = np.column_stack([-t[:, 1], t[:, 0]])
    w = width_max * N[keep] / N[keep].max()
    h = 0.5 * w[:, None] * nrm
    quad = np.stack([a - h, a + h, a + d + h, a + d - h], axis=1).reshape(-1, 2)
    pts = np.column_stack([quad, np.full(len(quad), z)])
    ids = np.arange(4 * len(keep)).reshape(-1, 4)
    faces = np.column_stack([np.full(len(keep), 4), ids]).ravel()
    return pts, faces, w, keep


def _plotter(size):
    """An offscreen plotter. Without an X display (``DISPLAY`` unset or empty) VTK >= 9.4
    is asked for its EGL window first (``VTK_DEFAULT_OPENGL_WINDOW``, unless the user set
    it): it would try X first, print "bad X server connection" and then fall back to EGL
    anyway; an unavailable EGL still falls back (to OSMesa, then X)."""
    import os

    import pyvista as pv

    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    return pv.Plotter(off_screen=True, window_size=size)


def _outline(H):
    import pyvista as pv

    c = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], dtype=np.float64) @ np.asarray(H).T
    return pv.lines_from_points(np.column_stack([c, np.full(len(c), 0.03)]))


def _finish(pl, path, title):
    pl.add_text(title, font_size=10, color="black")
    pl.view_xy()
    pl.enable_parallel_projection()
    pl.camera.zoom(1.0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pl.screenshot(str(path))
    pl.close()
    return path


def render_forces(snap: dict, path, title: str = "", width_max: float | None = None,
                  size=(800, 800), faint: bool = False):
    """Normal-force network of a cell snapshot (see the module docstring)."""
    import pyvista as pv

    x = wrapped_centres(snap)
    r = np.asarray(snap["r"])
    pl = _plotter(size)
    pl.set_background("white")
    pts, faces = disk_polygons(x, r)
    pl.add_mesh(pv.PolyData(pts, faces), color="#e6e6e6", show_edges=True,
                edge_color="#b0b0b0", line_width=0.5)
    wmax = 0.6 * r.mean() if width_max is None else width_max
    cp, cf, _, _ = force_network(x, snap["ci"], snap["l"], snap["N"], wmax)
    if len(cf):
        pl.add_mesh(pv.PolyData(cp, cf), color="#9a9a9a" if faint else "black")
    tens = np.nonzero(np.asarray(snap["N"]) < 0)[0]
    if len(tens) and not faint:
        a = x[snap["ci"][tens]]
        seg = np.stack([a, a + np.asarray(snap["l"])[tens]], axis=1).reshape(-1, 2)
        pl.add_mesh(pv.line_segments_from_points(np.column_stack([seg, np.full(len(seg), 0.02)])),
                    color="red", line_width=1)
    pl.add_mesh(_outline(snap["H"]), color="black", line_width=2)
    return _finish(pl, path, title)


def motion_increment(prev: dict, snap: dict):
    """Non-affine displacement increments H (s - s_prev) (n, 2) mm and rotation increments
    (n,) rad between two snapshots of the same cell."""
    du = (np.asarray(snap["s"]) - np.asarray(prev["s"])) @ np.asarray(snap["H"]).T
    return du, np.asarray(snap["theta"]) - np.asarray(prev["theta"])


def render_motion(prev: dict, snap: dict, path, title: str = "", size=(800, 800)):
    """Disk motion between two snapshots: non-affine displacement arrows, disks coloured
    by their rotation increment (rad, counter-clockwise positive)."""
    import pyvista as pv

    x = wrapped_centres(snap)
    r = np.asarray(snap["r"])
    du, dth = motion_increment(prev, snap)
    pl = _plotter(size)
    pl.set_background("white")
    pts, faces = disk_polygons(x, r)
    disks = pv.PolyData(pts, faces)
    disks.cell_data["rotation (rad)"] = dth
    lim = max(float(np.abs(dth).max()), 1e-300)
    pl.add_mesh(disks, scalars="rotation (rad)", cmap="coolwarm", clim=(-lim, lim),
                show_edges=True, edge_color="#808080", line_width=0.5,
                scalar_bar_args={"color": "black", "vertical": True})
    mag = np.linalg.norm(du, axis=1)
    if mag.max() > 0:
        scale = 3.0 * r.mean() / mag.max()
        pl.add_arrows(np.column_stack([x, np.full(len(x), 0.02)]),
                      np.column_stack([du, np.zeros(len(du))]), mag=scale, color="black")
    pl.add_mesh(_outline(snap["H"]), color="black", line_width=2)
    return _finish(pl, path, title)


def render_cracks(snap: dict, path, title: str = "", size=(800, 800)):
    """Broken bonds of a snapshot: tension (red squares) and shear (blue triangles)."""
    import pyvista as pv

    pl = _plotter(size)
    pl.set_background("white")
    x = wrapped_centres(snap)
    r = np.asarray(snap["r"])
    pts, faces = disk_polygons(x, r)
    pl.add_mesh(pv.PolyData(pts, faces), color="#eeeeee", show_edges=True,
                edge_color="#c0c0c0", line_width=0.5)
    cp, cf, _, _ = force_network(x, snap["ci"], snap["l"], snap["N"], 0.5 * r.mean())
    if len(cf):
        pl.add_mesh(pv.PolyData(cp, cf), color="#b0b0b0")
    cr = np.asarray(snap["cracks"]).reshape(-1, 6)
    H = np.asarray(snap["H"])
    for mode, color in ((1, "red"), (2, "blue")):
        sel = cr[cr[:, 3] == mode]
        if len(sel):
            p = np.mod(sel[:, 4:6] @ np.linalg.inv(H).T, 1.0) @ H.T
            pl.add_points(np.column_stack([p, np.full(len(p), 0.04)]), color=color,
                          point_size=9, render_points_as_spheres=False)
    pl.add_mesh(_outline(H), color="black", line_width=2)
    n_t = int(np.sum(cr[:, 3] == 1))
    n_s = int(np.sum(cr[:, 3] == 2))
    return _finish(pl, path, f"{title}  broken bonds: {n_t} tension (red), {n_s} shear (blue)")


def render_field(vtu_path, field: str, path, magnify: float = 1.0, title: str = "",
                 size=(700, 900), clim=None):
    """A nodal field (``<field>_nodal`` of the ``fields`` series) on the deformed mesh,
    displacements magnified ``magnify`` times; the undeformed mesh as a thin outline."""
    import pyvista as pv

    m = pv.read(str(vtu_path))
    name = field if field in m.point_data else f"{field}_nodal"
    if name not in m.point_data:
        raise ValueError(f"{vtu_path}: no field {field!r} (has {', '.join(m.point_data)})")
    warped = m.warp_by_vector("displacement", factor=magnify)
    pl = _plotter(size)
    pl.set_background("white")
    pl.add_mesh(m.extract_all_edges(), color="#b0b0b0", line_width=1)
    pl.add_mesh(warped, scalars=name, cmap="viridis", show_edges=True, edge_color="#404040",
                clim=clim, scalar_bar_args={"title": field + "\n", "color": "black",
                                                "n_labels": 4, "fmt": "%.3g"})
    return _finish(pl, path, title)
