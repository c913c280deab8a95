"""Scenes: a two-scale run described in a TOML file, parsed once into frozen dataclasses.

Every key is checked: an unknown key, a wrong type or a non-physical value is a one-line
:class:`ValueError` naming the file, the table, the key, the value and its unit. Units are
in the key names (``_mm``, ``_MPa``, ``_N_per_mm``, ``_deg``). The keys are listed in
``docs/fe2.md``; a minimal scene::

    [mesh]
    kind = "rectangle"
    width_mm = 1.0
    height_mm = 2.0
    nx = 1
    ny = 2

    [cells]
    packing = "default"          # the shipped 200-disk cell at 0.2 MPa

    [path]
    waypoints = [1.0, 0.0]       # load factor 0 -> 1 -> 0 (loading, unloading)
    steps = [4, 4]

    [[displacement]]
    set = "bottom"
    component = "y"
    value_mm = 0.0

    [[pressure]]
    set = "left"
    p_MPa = 0.2
    follow = "constant"

No Taichi here: :func:`load_scene` only reads and checks text (and hashes the packing
file); building the mesh and the cells is :mod:`taichi_gem.cli.run`'s job.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "Scene",
    "RunSpec",
    "MeshSpec",
    "CellSpec",
    "SolverSpec",
    "PathSpec",
    "DisplacementBC",
    "EdgeLoad",
    "ProbeSpec",
    "load_scene",
    "parse_scene",
]


# --------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class RunSpec:
    """``[run]``: output cadence (optional table).

    Attributes
    ----------
    title : str
        Label of the progress bar and of the figures (empty: the scene's file name).
    output_every : int
        Write the field series every that many load steps (and step 0 and the last).
    checkpoint_every : int
        Write the checkpoint every that many load steps (and at the last, and at
        ``--stop-after``).
    checkpoint_minutes : float
        Inside a load step, also checkpoint a committed sub-step once this many minutes
        have passed since the last checkpoint (0: every committed sub-step), so a killed
        run loses at most the sub-step it was in.
    gauss_output : bool
        Also write the Gauss-point series ``gauss.pvd``.
    figures : bool
        At the end of the run, write the PNGs of ``figures/``.
    render_steps : tuple of int
        Load steps whose fields and probe cells are rendered (-1: the last written step;
        empty: the last written step).
    magnify : float
        Displacement magnification of the deformed-mesh renders.
    render_fields : tuple of str
        Gauss-point fields drawn on the deformed mesh: ``eps_vol``, ``dev_strain``,
        ``dev_stress``, ``mean_stress``.
    """

    title: str = ""
    output_every: int = 1
    checkpoint_every: int = 1
    checkpoint_minutes: float = 10.0
    gauss_output: bool = True
    figures: bool = True
    render_steps: tuple = ()
    magnify: float = 1.0
    render_fields: tuple = ("eps_vol", "dev_strain")


@dataclass(frozen=True)
class ProbeSpec:
    """``[[probe]]``: a Gauss point (the nearest to x_mm, y_mm) whose cell is saved.

    Attributes
    ----------
    name : str
        The probe's name: its cell is saved at every written step to
        ``probes/<name>/step_NNNNN.npz`` and rendered. Probes do not change the results.
    x_mm, y_mm : float
        A position in the reference configuration; the probe is the Gauss point nearest
        to it.
    """

    name: str
    x_mm: float
    y_mm: float


@dataclass(frozen=True)
class MeshSpec:
    """``[mesh]``: a structured rectangle or a Gmsh file of 4-node quads.

    Attributes
    ----------
    kind : str
        ``"rectangle"`` (the keys below) or ``"gmsh"`` (``file``).
    width_mm, height_mm : float
        Rectangle: the specimen's size. It names the node and edge sets ``left``,
        ``right``, ``bottom``, ``top``.
    nx, ny : int
        Rectangle: elements along x and y.
    origin_mm : tuple of float
        Rectangle: its lower-left corner.
    file : Path
        Gmsh: a ``.msh`` file of 4-node quads; its physical groups become node and edge
        sets.
    """

    kind: str
    width_mm: float = 0.0
    height_mm: float = 0.0
    nx: int = 0
    ny: int = 0
    origin_mm: tuple = (0.0, 0.0)
    file: Path | None = None


@dataclass(frozen=True)
class CellSpec:
    """``[cells]``: the periodic cell at every Gauss point and its contact law.

    Attributes
    ----------
    packing : str
        ``"default"`` (the shipped 200-disk cell at 0.2 MPa, ``taichi_gem/data/rve200.csv``),
        ``"hexagonal"`` (the ``hex_*`` keys), or a packing CSV. The same cell is copied to
        every Gauss point.
    path : Path or None
        The packing CSV resolved against the scene's folder (not a key).
    cell_mm : tuple of float or None
        Cell lengths [L1, L2] for a packing CSV without a ``# cell`` line, or overriding it.
    hex_nx, hex_ny : int
        Hexagonal cell: disks per row and rows (touching disks; rows even, for periodicity).
    hex_radius_mm : float
        Hexagonal cell: the disks' radius.
    kn_N_per_mm, kt_N_per_mm : float
        Normal and tangential contact springs (per 1 mm of thickness; paper (A.2)).
    phi_deg : float
        Friction angle (A.4).
    cn_MPa, ct_MPa : float
        Bond strengths (A.6); a bond's force limit is c times 2 r_min times 1 mm.
    bonds : str
        ``"none"``; ``"initial"``: bond every touching pair of the equilibrated cell (it keeps
        its prestress); ``"initial_stress_free"``: the overlap at bonding is the bond's zero
        (a stress-free bonded cell).
    bond_spread : float
        Bond strengths times random factors uniform in [1 - s, 1 + s].
    seed : int
        Seed of those random factors.
    tol_eq : float
        Cell equilibrium (40): every disk's out-of-balance force below this fraction of the
        cell's mean contact force.
    tol_stall : float
        A cell whose Newton iteration stalls or runs out of iterations is still accepted
        (flagged, counted as ``loose_cell_solves`` in ``run.json``) when its largest disk
        residual is below this fraction of its mean contact force; ``tol_stall = tol_eq``
        turns that off.
    max_newton : int
        Newton iterations per cell solve.
    pcg_rtol : float
        Relative tolerance of the inner Krylov solve of each cell Newton iteration.
    tangent_rtol : float
        Relative tolerance of the tangent's three condensation solves.
    tangent_lu : bool
        A cell whose condensation solves miss ``tangent_rtol`` gets its tangent from a sparse
        LU of its Jacobian where that has the smaller residual.
    """

    packing: str
    path: Path | None = None
    cell_mm: tuple | None = None
    hex_nx: int = 4
    hex_ny: int = 4
    hex_radius_mm: float = 0.5
    kn_N_per_mm: float = 50.0
    kt_N_per_mm: float = 35.0
    phi_deg: float = 25.0
    cn_MPa: float = 0.0
    ct_MPa: float = 0.0
    bonds: str = "none"
    bond_spread: float = 0.0
    seed: int = 0
    tol_eq: float = 1e-8
    tol_stall: float = 1e-3
    max_newton: int = 200
    pcg_rtol: float = 0.3
    tangent_rtol: float = 1e-6
    tangent_lu: bool = True


@dataclass(frozen=True)
class SolverSpec:
    """``[solver]``: macro Newton and bisection (optional table).

    Every retry mechanism is on by default with one set of values for every scene; one
    that a run never needs costs it nothing.

    Attributes
    ----------
    rtol : float
        Macro Newton tolerance on the residual, as a fraction of the reference force.
    utol : float
        Macro Newton tolerance on the correction, as a fraction of the displacement.
    max_iter : int
        Newton iterations per sub-step.
    grow : float
        A converged sub-step lets the next one grow by this factor.
    max_bisections : int
        The bisection floor: a sub-step may not be shorter than the load step over
        2^max_bisections.
    initial_imbalance : float
        At step 0, the largest out-of-balance force of u = 0 under the step-0 loads, as a
        fraction of the reference force; above it the run stops (a missing confining load).
    rescue_restarts : int
        The rescue at the bisection floor, second stage: equilibrium restarts per cell.
    rescue_substeps : int
        The rescue at the bisection floor, first stage: cell sub-steps.
    rescue_tol_stall : float
        The rescue's last stage: a stalled cell is accepted out of balance ("flows") when no
        disk's residual exceeds this fraction of its mean contact force, and the run says so
        (``flowed_cells``, ``max_flow_residual`` in ``run.json``); 0 off, else above
        ``[cells] tol_stall``.
    cell_substeps : int
        A cell that fails its whole step strain is solved again alone in up to that many
        sub-steps, in every trial; 1 off.
    cell_restarts : int
        Equilibrium restarts per cell in every trial (at the finest cell sub-step).
    backtracks : int
        When the cells fail at a corrected Newton iterate, the correction is halved up to
        that many times before the sub-step fails.
    max_strain_growth : float
        The strain trust region: a Newton correction is shortened before its trial so that
        no Gauss point's step strain exceeds that many times the predictor's largest (the
        radius widens while iterates on it succeed); 0 off.
    strain_tol : float
        A local convergence test beside ``rtol`` and ``utol``: the next correction may
        change no Gauss point's strain by more than this fraction of the sub-step's largest
        step strain; 0 off.
    path_following : int
        A sub-step that fails at the bisection floor is taken under indirect displacement
        control of the Gauss point that softened most, up to that many sub-steps per load
        step, before the rescue; 0 off.
    carry_substep : bool
        A load step starts with the sub-step length the step before would have tried next
        (kept in the checkpoint).
    """

    rtol: float = 1e-6
    utol: float = 1e-6
    max_iter: int = 15
    grow: float = 2.0
    max_bisections: int = 6
    initial_imbalance: float = 0.05
    rescue_restarts: int = 10
    rescue_substeps: int = 8
    rescue_tol_stall: float = 0.05
    cell_substeps: int = 8
    cell_restarts: int = 0
    backtracks: int = 3
    max_strain_growth: float = 2.0
    strain_tol: float = 0.0
    path_following: int = 40
    carry_substep: bool = True


@dataclass(frozen=True)
class PathSpec:
    """``[path]``: waypoints of the load factor after the start at 0, steps per segment.

    With ``unload`` (a node set carrying a ``[[displacement]]``), the path goes on after the
    last waypoint, lowering the factor until the reaction on that set vanishes
    (``|R| <= zero_load_tol |R_peak|``), in steps of at most ``|last waypoint| /
    unload_steps`` (default: the last segment's step count, i.e. the loading increment):
    unloading to zero load under displacement control (see :mod:`taichi_gem.coupling.unloading`).

    Attributes
    ----------
    waypoints : tuple of float
        Load factors after the start at 0, e.g. ``[1.0, 0.0]`` for loading and unloading.
    steps : int or list of int
        Load steps per segment: one number for every segment, or one per waypoint.
    unload : str or None
        A node set with a non-zero ``[[displacement]]``: after the last waypoint, unload
        until the reaction on it is zero.
    unload_steps : int
        Unloading steps are at most ``|last waypoint| / unload_steps`` of the load factor
        (default: the last segment's step count, the loading increment).
    zero_load_tol : float
        Unloading ends when the reaction on ``unload`` is at most this fraction of the one
        at the last waypoint.
    """

    waypoints: tuple
    steps: tuple
    unload: str | None = None
    unload_steps: int = 4
    zero_load_tol: float = 1e-3

    @property
    def factors(self) -> tuple:
        """Load factor of every load step, the initial state (0) first."""
        out, lam = [0.0], 0.0
        for w, n in zip(self.waypoints, self.steps):
            out.extend(lam + (w - lam) * k / n for k in range(1, n + 1))
            out[-1] = float(w)
            lam = float(w)
        return tuple(out)


@dataclass(frozen=True)
class DisplacementBC:
    """``[[displacement]]``: u_component = load factor x value_mm on a node set.

    Attributes
    ----------
    set : str
        The node set.
    component : int
        The prescribed component, ``"x"`` or ``"y"`` in the file (0 or 1 here).
    value_mm : float
        The displacement at load factor 1 (it always follows the load factor; 0 is a
        support).
    """

    set: str
    component: int
    value_mm: float


@dataclass(frozen=True)
class EdgeLoad:
    """``[[pressure]]``, ``[[traction]]`` or ``[[cell_traction]]`` on an edge set.

    ``kind`` is the table name; ``p_MPa`` (pressure, > 0 pushes inward), ``t_MPa``
    (traction vector on the body); ``follow`` is ``path`` (times the load factor) or
    ``constant`` (full value from step 0). A cell traction is ``Sigma0 n`` with Sigma0
    the mean initial stress of the cells, always constant.

    Attributes
    ----------
    kind : str
        ``"pressure"``, ``"traction"`` or ``"cell_traction"`` (the table; not a key).
    set : str
        The edge set.
    p_MPa : float
        Pressure: normal, > 0 pushes inward.
    t_MPa : tuple of float
        Traction: the vector [tx, ty] on the body.
    follow : str
        ``"path"``: times the load factor; ``"constant"``: in full from step 0 (a confining
        pressure). No default: say which.
    """

    kind: str
    set: str
    p_MPa: float = 0.0
    t_MPa: tuple = (0.0, 0.0)
    follow: str = "constant"


@dataclass(frozen=True)
class Scene:
    """A parsed scene.

    Attributes
    ----------
    source : str
        The file (for messages).
    run, mesh, cells, solver, path : the tables
    displacements : tuple of DisplacementBC
    loads : tuple of EdgeLoad
    fingerprint : str
        sha256 of what determines the results (mesh, cells and the packing file, loads,
        path): a checkpoint resumes only a scene with the same fingerprint; ``[run]``,
        ``[solver]``, ``[[probe]]`` and the cell solver's tolerances in ``[cells]``
        (``CELL_SOLVER_KEYS``) may change between a run and its resumption.
    probes : tuple of ProbeSpec
    """

    source: str
    run: RunSpec
    mesh: MeshSpec
    cells: CellSpec
    solver: SolverSpec
    path: PathSpec
    displacements: tuple
    loads: tuple
    fingerprint: str
    probes: tuple = ()


# --------------------------------------------------------------------------- checking
class _Table:
    """Typed, unit-aware access to one TOML table; :meth:`done` rejects unknown keys."""

    def __init__(self, source: str, name: str, data):
        self.source = source
        self.name = name if name.startswith("[") else f"[{name}]"
        if not isinstance(data, dict):
            self.fail(None, data, "must be a table")
        self.data, self.used = data, set()

    def fail(self, key, value, problem, unit=""):
        where = self.name + (f" {_key(key)} = {_show(value)}{' ' + unit if unit else ''}"
                                    if key is not None else "")
        raise ValueError(f"{self.source}: {where}: {problem}")

    def has(self, key):
        return key in self.data

    def get(self, key, kind, default=..., unit="", check=None, problem=""):
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                self.fail(None, None, f"missing key {key!r}" + (f" ({unit})" if unit else ""))
            return default
        v = self.data[key]
        v = _coerce(self, key, v, kind, unit)
        if check is not None and not check(v):
            self.fail(key, v, problem, unit)
        return v

    def done(self):
        extra = sorted(set(self.data) - self.used)
        if extra:
            allowed = ", ".join(sorted(self.used))
            self.fail(extra[0], self.data[extra[0]], f"unknown key (allowed: {allowed})")


def _key(k) -> str:
    """A key as written in TOML: bare if it can be, else quoted (one line whatever it holds)."""
    k = str(k)
    return k if k and k.isascii() and k.replace("_", "").replace("-", "").isalnum() else repr(k)


def _show(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    return str(v)


def _coerce(t: _Table, key, v, kind, unit):
    if kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            t.fail(key, v, "must be a number", unit)
        v = float(v)
        if not math.isfinite(v):
            t.fail(key, v, "must be finite", unit)
        return v
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            t.fail(key, v, "must be an integer", unit)
        return int(v)
    if kind == "str":
        if not isinstance(v, str) or not v:
            t.fail(key, v, "must be a non-empty string", unit)
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            t.fail(key, v, "must be true or false", unit)
        return v
    if kind == "strs":
        if not isinstance(v, list) or not v or not all(isinstance(x, str) and x for x in v):
            t.fail(key, v, "must be a list of one or more strings", unit)
        return tuple(v)
    if kind.startswith("floats"):
        n = int(kind[6:]) if kind[6:] else None
        if (not isinstance(v, list) or (n is not None and len(v) != n) or not v
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)):
            t.fail(key, v, f"must be a list of {n if n else 'one or more'} numbers", unit)
        if not all(math.isfinite(x) for x in v):
            t.fail(key, v, "must be finite", unit)
        return tuple(float(x) for x in v)
    raise AssertionError(kind)


def _choice(t: _Table, key, options, default=...):
    return t.get(key, "str", default, check=lambda v: v in options,
                 problem="must be one of " + ", ".join(repr(o) for o in options))


_pos = (lambda v: v > 0, "must be > 0")
_nonneg = (lambda v: v >= 0, "must be >= 0")


def _within(lo, hi):
    """(check, problem) of a value that must lie in [lo, hi]."""
    return (lambda v: lo <= v <= hi, f"must lie in [{lo}, {hi}]")
FIELD_NAMES = ("eps_vol", "dev_strain", "dev_stress", "mean_stress")  # scalar output fields


# --------------------------------------------------------------------------- tables
def _run(source, data) -> RunSpec:
    t = _Table(source, "run", data)
    spec = RunSpec(
        title=t.get("title", "str", ""),
        output_every=t.get("output_every", "int", 1, "load steps", *_pos),
        checkpoint_every=t.get("checkpoint_every", "int", 1, "load steps", *_pos),
        checkpoint_minutes=t.get("checkpoint_minutes", "float", 10.0, "min", *_nonneg),
        gauss_output=t.get("gauss_output", "bool", True),
        figures=t.get("figures", "bool", True),
        render_steps=tuple(int(v) for v in t.get(
            "render_steps", "floats", (), "load steps",
            check=lambda v: all(x == int(x) and x >= -1 for x in v),
            problem="must be load-step numbers (integers >= 0; -1 is the last step)")),
        magnify=t.get("magnify", "float", 1.0, "", *_pos),
        render_fields=tuple(t.get(
            "render_fields", "strs", ("eps_vol", "dev_strain"), "(Gauss-point fields)",
            check=lambda v: len(v) > 0 and all(x in FIELD_NAMES for x in v),
            problem=f"must name fields of {', '.join(FIELD_NAMES)}")),
    )
    t.done()
    return spec


def _probe(t: _Table) -> ProbeSpec:
    spec = ProbeSpec(
        name=t.get("name", "str", check=lambda v: v.replace("_", "").replace("-", "").isalnum(),
                   problem="must be letters, digits, '-' or '_' (it names a folder)"),
        x_mm=t.get("x_mm", "float", unit="mm"),
        y_mm=t.get("y_mm", "float", unit="mm"),
    )
    t.done()
    return spec


def _mesh(source, data, base: Path) -> MeshSpec:
    t = _Table(source, "mesh", data)
    kind = _choice(t, "kind", ("rectangle", "gmsh"))
    if kind == "rectangle":
        spec = MeshSpec(
            kind=kind,
            width_mm=t.get("width_mm", "float", unit="mm", check=_pos[0], problem=_pos[1]),
            height_mm=t.get("height_mm", "float", unit="mm", check=_pos[0], problem=_pos[1]),
            nx=t.get("nx", "int", unit="elements", check=lambda v: v >= 1, problem="must be >= 1"),
            ny=t.get("ny", "int", unit="elements", check=lambda v: v >= 1, problem="must be >= 1"),
            origin_mm=t.get("origin_mm", "floats2", (0.0, 0.0), "mm"),
        )
    else:
        name = t.get("file", "str", unit="path to a Gmsh .msh file, relative to the scene")
        path = (base / name).resolve()
        if not path.is_file():
            t.fail("file", name, f"no such file ({path})")
        spec = MeshSpec(kind=kind, file=path)
    t.done()
    return spec


def _cells(source, data, base: Path) -> CellSpec:
    t = _Table(source, "cells", data)
    packing = t.get("packing", "str",
                    unit="'default', 'hexagonal' or a packing CSV relative to the scene")
    path = None
    hexagonal = packing == "hexagonal"
    if packing not in ("default", "hexagonal"):
        path = (base / packing).resolve()
        if not path.is_file():
            t.fail("packing", packing, f"no such packing file ({path})")
    cell_mm = t.get("cell_mm", "floats2", None, "mm",
                    check=lambda v: min(v) > 0, problem="cell lengths must be > 0")
    if cell_mm is not None and path is None:
        t.fail("cell_mm", cell_mm, "only for a packing CSV (it sets or overrides the '# cell' "
               "line)", "mm")
    if path is not None and cell_mm is None and not _has_cell_line(path):
        t.fail("packing", packing, "the file has no '# cell L1 L2' line; give the cell "
               "lengths as [cells] cell_mm = [L1, L2] (mm)")
    hx = dict(hex_nx=4, hex_ny=4, hex_radius_mm=0.5)
    if hexagonal:
        hx = dict(
            hex_nx=t.get("hex_nx", "int", 4, "disks", check=lambda v: v >= 2,
                         problem="must be >= 2"),
            hex_ny=t.get("hex_ny", "int", 4, "rows", check=lambda v: v >= 2 and v % 2 == 0,
                         problem="must be an even number >= 2 (periodic hexagonal rows)"),
            hex_radius_mm=t.get("hex_radius_mm", "float", 0.5, "mm", *_pos),
        )
    else:
        for k in ("hex_nx", "hex_ny", "hex_radius_mm"):
            if t.has(k):
                t.fail(k, t.data[k], "only with packing = 'hexagonal'")
    spec = CellSpec(
        packing=packing, path=path, cell_mm=cell_mm, **hx,
        kn_N_per_mm=t.get("kn_N_per_mm", "float", 50.0, "N/mm", *_pos),
        kt_N_per_mm=t.get("kt_N_per_mm", "float", 35.0, "N/mm", *_nonneg),
        phi_deg=t.get("phi_deg", "float", 25.0, "degrees", check=lambda v: 0 <= v < 90,
                      problem="must lie in [0, 90)"),
        cn_MPa=t.get("cn_MPa", "float", 0.0, "MPa", *_nonneg),
        ct_MPa=t.get("ct_MPa", "float", 0.0, "MPa", *_nonneg),
        bonds=_choice(t, "bonds", ("none", "initial", "initial_stress_free"), "none"),
        bond_spread=t.get("bond_spread", "float", 0.0, "(fraction)", check=lambda v: 0 <= v < 1,
                          problem="must lie in [0, 1)"),
        seed=t.get("seed", "int", 0, "", *_nonneg),
        tol_eq=t.get("tol_eq", "float", 1e-8, "(of the mean contact force)",
                     check=lambda v: 0 < v < 1, problem="must lie in (0, 1)"),
        tol_stall=t.get("tol_stall", "float", 1e-3, "(of the mean contact force)",
                        check=lambda v: 0 < v < 1, problem="must lie in (0, 1)"),
        max_newton=t.get("max_newton", "int", 200, "iterations", *_pos),
        pcg_rtol=t.get("pcg_rtol", "float", 0.3, "(of the Newton residual)",
                       check=lambda v: 0 < v < 1, problem="must lie in (0, 1)"),
        tangent_rtol=t.get("tangent_rtol", "float", 1e-6, "(of the condensation residual)",
                           check=lambda v: 0 < v < 1, problem="must lie in (0, 1)"),
        tangent_lu=t.get("tangent_lu", "bool", True),
    )
    if spec.tol_stall < spec.tol_eq:
        t.fail("tol_stall", spec.tol_stall, f"must be at least tol_eq = {spec.tol_eq:g}")
    if spec.bonds != "none" and spec.cn_MPa == 0 and spec.ct_MPa == 0:
        t.fail("bonds", spec.bonds, "needs a bond strength: cn_MPa or ct_MPa > 0")
    t.done()
    return spec


def _has_cell_line(path: Path) -> bool:
    """Whether a packing CSV has the ``# cell L1 L2`` line the packing reader needs unless
    ``cell_mm`` is given (its form is the reader's to check); True if it cannot be read
    here (the reader says why)."""
    try:
        text = path.read_bytes().decode("utf-8-sig", errors="replace")
    except OSError:
        return True
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("#") and line[1:].split()[:1] == ["cell"]:
            return True
    return False


def _solver(source, data) -> SolverSpec:
    t = _Table(source, "solver", data)
    unit = lambda v: 0 < v < 1  # noqa: E731
    rtol = t.get("rtol", "float", 1e-6, "(of the reference force)", check=unit,
                 problem="must lie in (0, 1)")
    spec = SolverSpec(
        rtol=rtol,
        utol=t.get("utol", "float", rtol, "(of the displacement)", check=unit,
                   problem="must lie in (0, 1)"),
        max_iter=t.get("max_iter", "int", 15, "iterations", *_pos),
        grow=t.get("grow", "float", 2.0, "", check=lambda v: v >= 1, problem="must be >= 1"),
        max_bisections=t.get("max_bisections", "int", 6, "halvings", *_within(0, 30)),
        initial_imbalance=t.get("initial_imbalance", "float", 0.05, "(of the reference force)",
                                *_within(0, 1)),
        rescue_restarts=t.get("rescue_restarts", "int", 10, "restarts", *_within(0, 100)),
        rescue_substeps=t.get("rescue_substeps", "int", 8, "sub-steps", *_within(1, 64)),
        rescue_tol_stall=t.get("rescue_tol_stall", "float", 0.05, "(of the mean contact force)",
                               check=lambda v: 0 <= v < 1, problem="must lie in [0, 1) (0: off)"),
        cell_substeps=t.get("cell_substeps", "int", 8, "sub-steps", *_within(1, 64)),
        cell_restarts=t.get("cell_restarts", "int", 0, "restarts", *_within(0, 100)),
        backtracks=t.get("backtracks", "int", 3, "halvings", *_within(0, 10)),
        max_strain_growth=t.get("max_strain_growth", "float", 2.0, "(of the predictor's)",
                                check=lambda v: v == 0 or v >= 1,
                                problem="must be 0 (off) or >= 1"),
        strain_tol=t.get("strain_tol", "float", 0.0, "(of the largest step strain)",
                         check=lambda v: 0 <= v < 1, problem="must lie in [0, 1) (0: off)"),
        path_following=t.get("path_following", "int", 40, "controlled sub-steps",
                             *_within(0, 10000)),
        carry_substep=t.get("carry_substep", "bool", True),
    )
    t.done()
    return spec


def _path(source, data) -> PathSpec:
    t = _Table(source, "path", data)
    way = t.get("waypoints", "floats", unit="load factors")
    raw = t.data.get("steps", 1)
    t.used.add("steps")
    if isinstance(raw, int) and not isinstance(raw, bool):
        steps = (raw,) * len(way)
    elif isinstance(raw, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in raw):
        steps = tuple(raw)
        if len(steps) != len(way):
            t.fail("steps", raw, f"needs one entry per waypoint ({len(way)})", "load steps")
    else:
        t.fail("steps", raw, "must be an integer or a list of integers", "load steps")
    if min(steps) < 1:
        t.fail("steps", raw, "every segment needs >= 1 load step", "load steps")
    unload = t.get("unload", "str", None, "(node set)")
    n_un = t.get("unload_steps", "int", steps[-1], "load steps", check=lambda v: v >= 1,
                 problem="must be >= 1")
    tol = t.get("zero_load_tol", "float", 1e-3, "(fraction of the peak reaction)",
                check=lambda v: 0 < v < 1, problem="must lie in (0, 1)")
    if unload is not None and way[-1] == 0.0:
        t.fail("waypoints", list(way), "the last waypoint is 0: there is no load to unload "
               "(unload = ... starts from the last waypoint)", "load factors")
    t.done()
    return PathSpec(tuple(way), steps, unload, n_un, tol)


def _sets(source, name, items, build):
    if not isinstance(items, list):
        raise ValueError(f"{source}: [[{name}]]: must be an array of tables ([[{name}]])")
    return tuple(build(_Table(source, f"[[{name}]] #{i + 1}", d)) for i, d in enumerate(items))


def _displacement(t: _Table) -> DisplacementBC:
    bc = DisplacementBC(
        set=t.get("set", "str", unit="node set"),
        component={"x": 0, "y": 1}[_choice(t, "component", ("x", "y"))],
        value_mm=t.get("value_mm", "float", 0.0, "mm"),
    )
    t.done()
    return bc


def _edge_load(kind):
    def build(t: _Table) -> EdgeLoad:
        es = t.get("set", "str", unit="edge set")
        if kind == "pressure":
            load = EdgeLoad(kind, es, p_MPa=t.get("p_MPa", "float", unit="MPa"),
                            follow=_choice(t, "follow", ("path", "constant")))
        elif kind == "traction":
            load = EdgeLoad(kind, es, t_MPa=t.get("t_MPa", "floats2", unit="MPa"),
                            follow=_choice(t, "follow", ("path", "constant")))
        else:
            load = EdgeLoad(kind, es, follow="constant")
        t.done()
        return load
    return build


_TOP = ("run", "mesh", "cells", "solver", "path", "displacement", "pressure", "traction",
        "cell_traction", "probe")


def parse_scene(data: dict, source: str = "<scene>", base: Path | None = None) -> Scene:
    """Check a scene given as a dict (as :mod:`tomllib` returns it).

    Parameters
    ----------
    data : dict
    source : str
        Name used in error messages.
    base : Path, optional
        Folder that relative file names are resolved against (default: the cwd).

    Raises
    ------
    ValueError
        One line: ``SOURCE: [table] key = value unit: problem``.
    """
    base = Path.cwd() if base is None else Path(base)
    for k in data:
        if k not in _TOP:
            raise ValueError(f"{source}: unknown table or key {k!r} (allowed: {', '.join(_TOP)})")
    for k in ("mesh", "cells", "path"):
        if k not in data:
            raise ValueError(f"{source}: missing table [{k}]")
    run = _run(source, data.get("run", {}))
    mesh = _mesh(source, data["mesh"], base)
    cells = _cells(source, data["cells"], base)
    solver = _solver(source, data.get("solver", {}))
    if 0 < solver.rescue_tol_stall <= cells.tol_stall:
        raise ValueError(f"{source}: [solver] rescue_tol_stall = {solver.rescue_tol_stall:g} "
                         f"(of the mean contact force): must be 0 (off) or above [cells] "
                         f"tol_stall = {cells.tol_stall:g}, which it loosens")
    path = _path(source, data["path"])
    disp = _sets(source, "displacement", data.get("displacement", []), _displacement)
    loads = (_sets(source, "pressure", data.get("pressure", []), _edge_load("pressure"))
             + _sets(source, "traction", data.get("traction", []), _edge_load("traction"))
             + _sets(source, "cell_traction", data.get("cell_traction", []),
                     _edge_load("cell_traction")))
    if not disp:
        raise ValueError(f"{source}: no [[displacement]] condition: the macro problem needs "
                         "supports against rigid motion")
    probes = _sets(source, "probe", data.get("probe", []), _probe)
    names = [p.name for p in probes]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"{source}: [[probe]] name = {dup!r}: used twice")
    fingerprint = _fingerprint(data, mesh, cells)
    return Scene(source, run, mesh, cells, solver, path, disp, loads, fingerprint, probes)


# [cells] keys that say how a cell is solved, not what it is: like [solver], they may
# change between a run and its resumption (e.g. to switch the LU tangent fallback on).
CELL_SOLVER_KEYS = ("tol_eq", "tol_stall", "max_newton", "pcg_rtol", "tangent_rtol", "tangent_lu")


def _fingerprint(data, mesh: MeshSpec, cells: CellSpec) -> str:
    h = hashlib.sha256()
    keep = {k: v for k, v in data.items() if k not in ("run", "solver", "probe")}
    if isinstance(keep.get("cells"), dict):
        keep["cells"] = {k: v for k, v in keep["cells"].items() if k not in CELL_SOLVER_KEYS}
    h.update(json.dumps(keep, sort_keys=True, default=str).encode())
    for p in (mesh.file, cells.path):
        if p is not None:
            h.update(Path(p).read_bytes())
    return h.hexdigest()


def load_scene(path) -> Scene:
    """Read and check a scene file (see the module docstring and ``docs/fe2.md``).

    Raises
    ------
    ValueError
        One line naming the file: unreadable, not TOML, or a bad key or value.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the scene ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")  # a byte-order mark (spreadsheets write one) is skipped
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as exc:
        why = " ".join(str(exc).split()) if str(exc) else "nested too deeply"
        raise ValueError(f"{path}: not valid TOML: {why}") from None
    return parse_scene(data, str(path), path.resolve().parent)
