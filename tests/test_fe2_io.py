"""Scenes, output, checkpoints and the ``taichi-gem run`` command (taichi_gem.io.scene,
taichi_gem.io.output, taichi_gem.io.checkpoint, taichi_gem.cli.run)."""

import json
import subprocess
import sys
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from conftest import force_tol
from taichi_gem.cli.main import main
from taichi_gem.io.scene import load_scene, parse_scene

TINY = """
[run]
title = "tiny"

[mesh]
kind = "rectangle"
width_mm = 1.0
height_mm = 2.0
nx = 1
ny = 2

[cells]
packing = "hexagonal"
hex_nx = 4
hex_ny = 4
kn_N_per_mm = 50.0
kt_N_per_mm = 35.0
cn_MPa = 1.0
ct_MPa = 1.0
bonds = "initial"

[solver]
rtol = 1e-9

[path]
waypoints = [1.0, 0.0]
steps = [2, 2]

[[displacement]]
set = "bottom"
component = "x"

[[displacement]]
set = "bottom"
component = "y"

[[traction]]
set = "top"
t_MPa = [0.001, -0.002]
follow = "path"
"""


def scene_file(tmp_path, text=TINY, name="tiny.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def read_csv(path):
    lines = path.read_text().strip().splitlines()
    return lines[0].split(","), np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])


# ------------------------------------------------------------------ scenes
def test_scene_parses_with_defaults_and_path_factors(tmp_path):
    s = load_scene(scene_file(tmp_path))
    assert s.path.factors == (0.0, 0.5, 1.0, 0.5, 0.0), s.path.factors
    assert s.cells.phi_deg == 25.0 and s.solver.utol == 1e-9 and s.run.output_every == 1
    assert s.displacements[1].component == 1 and s.loads[0].t_MPa == (0.001, -0.002)
    again = load_scene(scene_file(tmp_path, TINY.replace('title = "tiny"', 'title = "other"'),
                                  "b.toml"))
    assert again.fingerprint == s.fingerprint, "[run] must not change the fingerprint"
    moved = load_scene(scene_file(tmp_path, TINY.replace("[2, 2]", "[2, 3]"), "c.toml"))
    assert moved.fingerprint != s.fingerprint, "the path must change the fingerprint"
    how = load_scene(scene_file(tmp_path, TINY.replace("[cells]", "[cells]\ntangent_lu = true\n"
                                                       "pcg_rtol = 0.1"), "d.toml"))
    assert how.fingerprint == s.fingerprint, "the cell solver's tolerances must not change it"
    what = load_scene(scene_file(tmp_path, TINY.replace("[cells]", "[cells]\nphi_deg = 30.0"),
                                 "e.toml"))
    assert what.fingerprint != s.fingerprint, "the contact law must change the fingerprint"


BAD = [
    ("kn_N_per_mm = 50.0", "kn_N_per_mm = -5.0",
     r"tiny.toml: \[cells\] kn_N_per_mm = -5 N/mm: must be > 0"),
    ("[cells]", "[cells]\nfriction = 0.5", r"\[cells\] friction = 0.5: unknown key"),
    ("[cells]", "[cells]\nphi_deg = 95.0", r"phi_deg = 95 degrees: must lie in \[0, 90\)"),
    ("[cells]", "[cells]\ntol_eq = true", r"tol_eq = true .*must be a number"),
    ("[solver]", "[solver]\nmax_strain_growth = 0.5",
     r"\[solver\] max_strain_growth = 0.5 \(of the predictor's\): must be 0 \(off\) or >= 1"),
    ("[cells]", "[cells]\ntol_stall = 1e-9", r"\[cells\] tol_stall = 1e-09: must be at least tol_eq"),
    ("hex_ny = 4", "hex_ny = 3", r"hex_ny = 3 rows: must be an even number"),
    ('bonds = "initial"', 'bonds = "glued"', r"bonds = 'glued': must be one of"),
    ("width_mm = 1.0", "width_mm = 0.0", r"\[mesh\] width_mm = 0 mm: must be > 0"),
    ('component = "x"', 'component = "z"', r"\[\[displacement\]\] #1 component = 'z'"),
    ("steps = [2, 2]", "steps = [2, 0]", r"\[path\] steps = \[2, 0\] load steps: every segment"),
    ("steps = [2, 2]", "steps = [2]", r"needs one entry per waypoint"),
    ('follow = "path"', "", r"\[\[traction\]\] #1: missing key 'follow'"),
    ("t_MPa = [0.001, -0.002]", "t_MPa = [0.001]", r"t_MPa = \[0.001\] MPa: must be a list of 2"),
    ("[solver]", "[solver]\nmax_bisections = -1", r"max_bisections = -1 halvings"),
    ("[solver]", "[solver]\nrescue_restarts = -2", r"rescue_restarts = -2 restarts: must lie"),
    ("[solver]", "[solver]\ncell_substeps = 0", r"cell_substeps = 0 sub-steps: must lie in \[1, 64\]"),
    ("[solver]", "[solver]\ncell_restarts = -1", r"cell_restarts = -1 restarts: must lie in"),
    ("[solver]", "[solver]\nrescue_substeps = 65", r"rescue_substeps = 65 sub-steps: must lie"),
    ("[solver]", "[solver]\nbacktracks = 11", r"backtracks = 11 halvings: must lie in \[0, 10\]"),
    ("[solver]", "[solver]\ncarry_substep = 2", r"\[solver\] carry_substep = 2.*true or false"),
    ("[solver]", "[solver]\nstrain_tol = 1.5",
     r"strain_tol = 1.5 \(of the largest step strain\): must lie in \[0, 1\)"),
    ("[solver]", "[solver]\nrescue_tol_stall = 1.5",
     r"rescue_tol_stall = 1.5 \(of the mean contact force\): must lie in \[0, 1\)"),
    ("[solver]", "[solver]\nrescue_tol_stall = 1e-4",
     r"\[solver\] rescue_tol_stall = 0.0001 \(of the mean contact force\): must be 0 \(off\) "
     r"or above \[cells\] tol_stall = 0.001"),
    ("[solver]", "[solver]\npath_following = -1",
     r"path_following = -1 controlled sub-steps: must lie in"),
    ("[cells]", "[cells]\npcg_rtol = 1.5", r"pcg_rtol = 1.5 .*must lie in \(0, 1\)"),
    ("[cells]", "[cells]\ntangent_rtol = 0", r"tangent_rtol = 0 .*must lie in \(0, 1\)"),
    ("[run]", "[runs]", r"unknown table or key 'runs'"),
    ('packing = "hexagonal"', 'packing = "missing.csv"', r"packing = 'missing.csv'.*no such"),
    ("steps = [2, 2]", 'steps = [2, 2]\nunload = "top"',
     r"\[path\] waypoints = \[1, 0\] load factors: the last waypoint is 0"),
    ("steps = [2, 2]", "steps = [2, 2]\nunload_steps = 0", r"unload_steps = 0 load steps: must be"),
    ("steps = [2, 2]", "steps = [2, 2]\nzero_load_tol = 1.5", r"zero_load_tol = 1.5 .*\(0, 1\)"),
    ('title = "tiny"', "render_steps = [-2]", r"render_steps = \[-2\] load steps: must be"),
    ('title = "tiny"', 'render_fields = ["stress"]',
     r"render_fields = \['stress'\] \(Gauss-point fields\): must name fields of eps_vol"),
    ('title = "tiny"', "render_fields = [1]", r"render_fields = \[1\].*list of one or more str"),
]


@pytest.mark.parametrize("old,new,pattern", BAD, ids=[b[2][:30] for b in BAD])
def test_scene_errors_name_file_key_value_and_unit(tmp_path, old, new, pattern):
    assert old in TINY
    path = scene_file(tmp_path, TINY.replace(old, new, 1))
    with pytest.raises(ValueError, match=pattern) as err:
        load_scene(path)
    assert "\n" not in str(err.value), str(err.value)


def test_scene_without_supports_or_mesh_is_refused():
    data = tomllib.loads(TINY)
    no_mesh = {k: v for k, v in data.items() if k != "mesh"}
    with pytest.raises(ValueError, match=r"s.toml: missing table \[mesh\]"):
        parse_scene(no_mesh, "s.toml")
    free = {k: v for k, v in data.items() if k != "displacement"}
    with pytest.raises(ValueError, match="no \\[\\[displacement\\]\\] condition"):
        parse_scene(free, "s.toml")


def test_io_modules_do_not_load_taichi():
    code = ("import sys, taichi_gem.io.scene, taichi_gem.io.output, taichi_gem.io.checkpoint; "
            "bad = [m for m in ('taichi', 'pyvista', 'meshio') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, f"loaded {r.stdout.strip()} {r.stderr[-300:]}"


# ------------------------------------------------------------------ output helpers
def test_nodal_projection_is_exact_for_bilinear_fields_and_fields_are_right():
    import dataclasses

    from taichi_gem.macro import quadrature, rectangle
    from taichi_gem.io.output import gauss_fields, project_to_nodes

    m = rectangle(3.0, 2.0, 3, 2)
    nodes = np.array(m.nodes)
    nodes[5] += [0.1, -0.05]
    m = dataclasses.replace(m, nodes=nodes)
    q = quadrature(m)
    # a field bilinear in each element's reference coordinates: the nodal values themselves
    nodal = np.column_stack([m.nodes[:, 0] ** 2, m.nodes[:, 0] * m.nodes[:, 1]])
    gp = np.einsum("ga,mak->mgk", q.N, nodal[m.elements]).reshape(-1, 2)
    back = project_to_nodes(m.elements, m.n_nodes, q.N, gp)
    assert np.abs(back - nodal).max() < 1e-12, np.abs(back - nodal).max()
    f = gauss_fields(np.array([[2e-3, -1e-3, 1e-3]]), np.array([[-0.3, -0.1, 0.05]]))
    assert f["eps_vol"][0] == pytest.approx(1e-3)
    assert f["dev_strain"][0] == pytest.approx(np.sqrt(2 * 1.5e-3**2 + 2 * 0.5e-3**2))
    assert f["dev_stress"][0] == pytest.approx(np.sqrt(2 * 0.1**2 + 2 * 0.05**2))
    assert f["mean_stress"][0] == pytest.approx(-0.2)


def test_checkpoint_write_is_atomic_and_bad_files_are_clear(tmp_path):
    from taichi_gem.macro import State
    from taichi_gem.io.checkpoint import load_checkpoint, save_checkpoint

    st = State(np.arange(4.0), np.ones((4, 3)), -np.ones((4, 3)), np.zeros((4, 3, 3)))
    save_checkpoint(tmp_path / "c.npz", step=3, load_factor=0.25, state=st,
                    cells={"s": np.ones((2, 2))}, history={"load": np.zeros((4, 2))},
                    meta={"fingerprint": "abc"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"], "no temporary left"
    ck = load_checkpoint(tmp_path / "c.npz")
    assert (ck.step, ck.load_factor, ck.meta["fingerprint"]) == (3, 0.25, "abc")
    assert np.array_equal(ck.state.u, st.u) and np.array_equal(ck.cells["s"], np.ones((2, 2)))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz: not a readable checkpoint"):
        load_checkpoint(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="none.npz: no checkpoint"):
        load_checkpoint(tmp_path / "none.npz")


# ------------------------------------------------------------------ the command
def test_run_writes_series_csvs_checkpoint_and_resumes(ti_runtime, tmp_path, capsys):
    import meshio

    scene = scene_file(tmp_path)
    full = tmp_path / "full"
    assert main(["run", str(scene), "--out", str(full)]) == 0
    for name in ("fields.pvd", "gauss.pvd", "load_displacement.csv", "reactions.csv",
                 "convergence.csv", "checkpoint.npz", "run.json", "scene.toml"):
        assert (full / name).is_file(), f"missing {name}"
    pvd = (full / "fields.pvd").read_text()
    assert pvd.count("<DataSet") == 5 and 'file="fields/step_00004.vtu"' in pvd, pvd
    m = meshio.read(full / "fields" / "step_00002.vtu")
    for k in ("displacement", "Sigma_nodal", "E_nodal", "eps_vol_nodal", "dev_strain_nodal",
              "dev_stress_nodal"):
        assert k in m.point_data, f"{k} not in {list(m.point_data)}"
    assert "Sigma" in m.cell_data and m.point_data["displacement"].shape == (6, 3)
    g = meshio.read(full / "gauss" / "step_00002.vtu")
    assert g.points.shape == (8, 3) and "contacts" in g.point_data, list(g.point_data)
    head, rows = read_csv(full / "load_displacement.csv")
    assert head[:2] == ["step", "load_factor"] and rows.shape[0] == 5
    assert np.allclose(rows[:, 1], [0.0, 0.5, 1.0, 0.5, 0.0])
    # the supports carry the applied traction (1 mm wide top): R = -t * width; float32:
    # to the rounding of one contact force (kn 50 N/mm, r 0.5 mm), 6 % of a load this small
    Rx, Ry = rows[2, head.index("bottom_Rx_N")], rows[2, head.index("bottom_Ry_N")]
    near = force_tol(1e-12, 50.0, 0.5)
    assert Rx == pytest.approx(-0.001, rel=1e-8, abs=near) and \
        Ry == pytest.approx(0.002, rel=1e-8, abs=near), (Rx, Ry)
    uy = rows[:, head.index("top_uy_mm")]
    assert uy[2] < 0 and abs(uy[4]) < 1e-3 * abs(uy[2]), f"top uy along the path {uy}"
    chead, conv = read_csv(full / "convergence.csv")
    assert np.all(conv[1:, chead.index("newton_iterations")] >= 1), conv
    assert np.all(conv[:, chead.index("rescues")] == 0), conv  # nothing reached the floor
    info = json.loads((full / "run.json").read_text())
    assert info["status"] == "finished" and info["last_step"] == 4, info
    assert info["rescues"] == 0 and info["tangent_fallbacks"] == 0, info
    assert info["flowed_cells"] == 0 and info["max_flow_residual"] == 0.0, info
    out = capsys.readouterr().out
    assert "4 load steps" in out and "arch=" in out, out

    part = tmp_path / "part"
    assert main(["run", str(scene), "--out", str(part), "--stop-after", "2"]) == 0
    assert "continue with --resume" in capsys.readouterr().out
    assert main(["run", str(scene), "--out", str(part), "--resume"]) == 0
    for name in ("load_displacement.csv", "reactions.csv"):
        a, b = (full / name).read_text(), (part / name).read_text()
        assert a == b, f"{name} of the resumed run differs:\n{a}\n{b}"
    assert (part / "fields.pvd").read_text() == pvd
    # the trial log: one row per cell trial, kept across --resume (wall times aside)
    thead, trials = read_csv(full / "trials.csv")
    assert thead[:3] == ["load_step", "trial", "wall_s"] and trials.shape[0] >= 4, trials
    assert set(trials[:, 0].astype(int)) == {0, 1, 2, 3, 4} and np.all(trials[:, 4] == 1)
    _, trials_part = read_csv(part / "trials.csv")
    same = [i for i, c in enumerate(thead) if c not in ("trial", "wall_s", "tangent_s")]
    assert np.array_equal(trials_part[:, same], trials[:, same], equal_nan=True), \
        (trials_part, trials)
    col = {c: trials[:, thead.index(c)] for c in thead}
    assert np.all(np.isnan(col["first_failed_residual"])), trials
    assert np.all(col["max_loose_residual"] >= 0), trials
    # the cells' work per trial: median <= 95th percentile <= largest
    assert np.all(col["median_cell_iterations"] <= col["p95_cell_iterations"])
    assert np.all(col["p95_cell_iterations"] <= col["max_cell_iterations"])
    assert np.all(col["median_cell_matvecs"] <= col["p95_cell_matvecs"])
    assert np.all(col["p95_cell_matvecs"] <= col["max_cell_matvecs"])
    assert np.all(col["max_cell_matvecs"][col["max_cell_iterations"] > 0] > 0), trials
    assert np.all((col["tangent_s"] >= 0) & (col["tangent_s"] < col["wall_s"])), trials
    # lazy tangents: a trial without its tangent is the last of its step (it converged)
    lazy = col["tangent_s"] == 0
    assert 0 < np.count_nonzero(~lazy) and np.all(np.diff(col["load_step"][lazy]) > 0), trials
    # the sub-step log: one row per committed sub-step, the last of each load step that
    # step's row of load_displacement.csv; none controlled (no path following here)
    shead, subs = read_csv(full / "substeps.csv")
    assert shead[:3] == ["load_step", "load_factor", "controlled"], shead
    ends = np.array([np.flatnonzero(subs[:, 0] == k)[-1] for k in range(1, 5)])
    cols = [shead.index(c) for c in head[1:]]
    assert np.array_equal(subs[ends][:, cols], rows[1:, 1:]), (subs, rows)
    assert np.all(subs[:, 2] == 0) and np.all(subs[:, 3] >= 1), subs
    _, subs_part = read_csv(part / "substeps.csv")
    assert np.array_equal(subs_part, subs), (subs_part, subs)


class Killed(Exception):
    """Stands for a kill of the run right after a checkpoint was written."""


def test_a_run_killed_inside_a_load_step_resumes_from_its_last_substep(ti_runtime, tmp_path,
                                                                      monkeypatch):
    """With ``checkpoint_minutes = 0`` every committed sub-step is checkpointed; a run killed
    after the first half of load step 3 resumes there (not at step 2) to the same result
    as the run that was not killed: same CSV rows, same sub-step and iteration counts."""
    import taichi_gem.macro.solver as ms
    import taichi_gem.coupling.run as cr  # where the run calls save_checkpoint
    from taichi_gem.io.checkpoint import load_checkpoint
    from taichi_gem.coupling.run import run_scene

    real_step, real_save = ms.solve_step, cr.save_checkpoint
    calls = []

    def bisect_every_step(mesh, material, state, loads, **kw):
        """Fail a sub-step longer than half a load step (each moves the top ~1.6e-4 mm)."""
        res = real_step(mesh, material, state, loads, **kw)
        calls.append(float(np.abs(res.attempt - state.u).max()))
        return replace(res, converged=False) if calls[-1] > 1e-4 else res

    monkeypatch.setattr(ms, "solve_step", bisect_every_step)
    scene = load_scene(scene_file(tmp_path, TINY.replace('title = "tiny"', 'title = "tiny"\n'
                                                         "checkpoint_minutes = 0.0")))
    full = run_scene(scene, tmp_path / "full")
    assert full.status == "finished", full
    chead, conv = read_csv(tmp_path / "full" / "convergence.csv")
    assert np.all(conv[1:, chead.index("substeps")] == 2), conv  # the forcing bites
    assert np.all(conv[1:, chead.index("bisections")] == 1), conv

    def kill_inside_step_3(path, **kw):
        real_save(path, **kw)
        if kw["meta"].get("partial") and kw["step"] == 2:
            raise Killed

    monkeypatch.setattr(cr, "save_checkpoint", kill_inside_step_3)
    part = tmp_path / "part"
    with pytest.raises(Killed):
        run_scene(scene, part)
    ck = load_checkpoint(part / "checkpoint.npz")
    assert ck.step == 2 and ck.meta["partial"]["load_factor"] == pytest.approx(0.75), ck.meta
    monkeypatch.setattr(cr, "save_checkpoint", real_save)
    n_before = len(calls)
    assert run_scene(scene, part, resume=True).status == "finished"
    assert len(calls) - n_before == 1 + 3, "resumed at the second half of step 3"
    for name in ("load_displacement.csv", "reactions.csv"):
        a, b = (tmp_path / "full" / name).read_text(), (part / name).read_text()
        assert a == b, f"{name} of the resumed run differs:\n{a}\n{b}"
    _, conv_part = read_csv(part / "convergence.csv")
    counts = [chead.index(c) for c in ("substeps", "bisections", "newton_iterations")]
    assert np.array_equal(conv_part[:, counts], conv[:, counts]), (conv_part, conv)


def test_carry_substep_starts_a_load_step_at_twice_the_last_substep(ti_runtime, tmp_path,
                                                                    monkeypatch):
    """``[solver] carry_substep``: where every sub-step longer than a quarter of a load step
    fails, each load step after the first starts at half a step (twice its predecessor's
    last quarter) instead of the whole step: one failed trial fewer per load step, the
    same converged sub-steps, so the same CSV rows (to the cells' tolerance). A run stopped after step 2 resumes with
    the carried size from its checkpoint (the same trials as the run that was not)."""
    import taichi_gem.macro.solver as ms
    from taichi_gem.coupling.run import run_scene

    real_step = ms.solve_step
    calls = []

    def fail_beyond_a_quarter(mesh, material, state, loads, **kw):
        """Fail a sub-step longer than a quarter load step (each moves the top ~1.6e-4 mm)."""
        res = real_step(mesh, material, state, loads, **kw)
        calls.append(float(np.abs(res.attempt - state.u).max()))
        return replace(res, converged=False) if calls[-1] > 0.6e-4 else res

    monkeypatch.setattr(ms, "solve_step", fail_beyond_a_quarter)
    runs = {}
    for name, text in (("off", TINY.replace("[solver]", "[solver]\ncarry_substep = false")),
                       ("on", TINY)):  # on by default
        del calls[:]
        assert run_scene(load_scene(scene_file(tmp_path, text, f"{name}.toml")),
                         tmp_path / name).status == "finished"
        head, conv = read_csv(tmp_path / name / "convergence.csv")
        runs[name] = (len(calls), conv[1:, head.index("substeps")],
                      conv[1:, head.index("bisections")])
    assert np.all(runs["off"][1] == 4) and np.all(runs["off"][2] == 4), runs  # the forcing bites
    assert np.array_equal(runs["on"][1], runs["off"][1]), runs
    assert list(runs["on"][2]) == [4, 3, 3, 3], runs
    assert runs["on"][0] == runs["off"][0] - 3, runs
    for name in ("load_displacement.csv", "reactions.csv"):
        # the same sub-steps to the cells' tolerance: the trials skipped leave other
        # predictors (solver.predictor_of), so not the same bits
        (ha, a), (hb, b) = read_csv(tmp_path / "off" / name), read_csv(tmp_path / "on" / name)
        assert ha == hb and np.allclose(a, b, rtol=1e-9, atol=1e-12), f"{name} differs:\n{a}\n{b}"

    scene = load_scene(tmp_path / "on.toml")
    del calls[:]
    assert run_scene(scene, tmp_path / "part", stop_after=2).status == "stopped"
    assert run_scene(scene, tmp_path / "part", resume=True).status == "finished"
    assert len(calls) == runs["on"][0], "the resumed run starts step 3 at the carried size"
    a, b = (tmp_path / "on" / "load_displacement.csv").read_text(), \
        (tmp_path / "part" / "load_displacement.csv").read_text()
    assert a == b


def test_the_run_line_states_what_the_result_owes_to_the_rescue_tolerance(tmp_path):
    from taichi_gem.cli.run import _flow_note

    assert _flow_note(tmp_path) == ""  # no run.json
    (tmp_path / "run.json").write_text(json.dumps({"flowed_cells": 0}))
    assert _flow_note(tmp_path) == ""
    (tmp_path / "run.json").write_text(json.dumps({"flowed_cells": 3,
                                                   "max_flow_residual": 0.0123}))
    note = _flow_note(tmp_path)
    assert "3 committed cell steps were accepted out of balance" in note, note
    assert "largest disk residual 0.0123 of the mean contact force" in note, note


def test_a_resumed_trial_log_from_before_new_columns_gets_them_as_nan(tmp_path):
    from taichi_gem.io.history import trial_log
    from taichi_gem.coupling.fe2 import TRIAL_COLUMNS

    old_head = ",".join(("load_step",) + TRIAL_COLUMNS[:-2])
    path = tmp_path / "trials.csv"
    path.write_text(old_head + "\n" + "3," + ",".join(["1"] * (len(TRIAL_COLUMNS) - 2)) + "\n")
    _, write = trial_log(path, TRIAL_COLUMNS, append=True)
    write(4, {c: 2 for c in TRIAL_COLUMNS})
    head, rows = read_csv(path)
    assert head == ["load_step", *TRIAL_COLUMNS], head
    assert rows.shape == (2, len(TRIAL_COLUMNS) + 1), rows
    assert np.all(np.isnan(rows[0, -2:])) and np.all(rows[1, 1:] == 2), rows
    trial_log(path, TRIAL_COLUMNS, append=False)  # a fresh run starts the log anew
    assert path.read_text() == ",".join(("load_step",) + TRIAL_COLUMNS) + "\n"


def test_solver_keys_reach_the_cells(ti_runtime, tmp_path):
    from taichi_gem.coupling.problem import build_problem

    text = TINY.replace("[solver]", "[solver]\nrescue_restarts = 3\nrescue_tol_stall = 0.05")
    text = text.replace(
        'bonds = "initial"', 'bonds = "initial"\npcg_rtol = 0.1\ntangent_rtol = 1e-5\n'
        'tol_stall = 0.02\ntangent_lu = true')
    mat = build_problem(load_scene(scene_file(tmp_path, text))).material
    assert mat.rescue_restarts == 3 and mat.batch.settings.pcg_rtol == 0.1
    assert mat.rescue_tol_stall == 0.05
    assert mat.batch.settings.tangent_rtol == 1e-5
    assert mat.batch.settings.tol_stall == 0.02 and mat.batch.settings.tangent_lu
    assert mat.batch.settings.max_restarts == 0, "restarts stay off until the rescue"
    assert mat.rescue_substeps == 8 and mat.batch.settings.max_substeps == 8, "cell sub-steps on"
    text = TINY.replace("[solver]", "[solver]\ncell_substeps = 4\nrescue_substeps = 16\n"
                        "cell_restarts = 5")
    mat = build_problem(load_scene(scene_file(tmp_path, text, "sub.toml"))).material
    assert mat.batch.settings.max_substeps == 4 and mat.rescue_substeps == 16
    assert mat.batch.settings.max_restarts == 5
    assert mat.escalate() and mat.retry_policy.max_substeps == 16
    assert mat.batch.settings.max_substeps == 4, "the rescue is the trials' policy"
    mat.relax()
    assert mat.retry_policy.max_substeps == 4


@pytest.mark.parametrize("module, func, kw, line, value", [
    ("taichi_gem.macro.solver", "solve_step", "backtracks", "backtracks = 2", 2),
    ("taichi_gem.coupling.fe2", "solve_path", "follow", "path_following = 7", 7),
    ("taichi_gem.macro.solver", "solve_step", "strain_tol", "strain_tol = 0.05", 0.05),
])
def test_solver_keys_reach_the_newton_and_the_path(ti_runtime, tmp_path, monkeypatch, module,
                                                   func, kw, line, value):
    import importlib

    from taichi_gem.coupling.run import run_scene

    mod = importlib.import_module(module)
    seen = []
    real = getattr(mod, func)

    def spy(*args, **kwargs):
        seen.append(kwargs.get(kw))
        return real(*args, **kwargs)

    monkeypatch.setattr(mod, func, spy)
    text = TINY.replace("[solver]", f"[solver]\n{line}")
    run_scene(load_scene(scene_file(tmp_path, text)), tmp_path / "o", progress=False,
              stop_after=1)
    assert seen and set(seen) == {value}, seen


def test_run_errors_are_one_line(ti_runtime, tmp_path, capsys):
    scene = scene_file(tmp_path)
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("taichi-gem run: error:") and "no checkpoint" in err[-1], err
    bad = scene_file(tmp_path, TINY.replace('set = "top"', 'set = "lid"'), "bad.toml")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "[[traction]] #1 set = 'lid'" in err and "no edge set" in err, err
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--stop-after", "1"]) == 0
    other = scene_file(tmp_path, TINY.replace("[2, 2]", "[3, 2]"), "tiny.toml")
    assert main(["run", str(other), "--out", str(tmp_path / "o"), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "belongs to another scene" in err, err


def test_example_scenes_are_valid():
    from pathlib import Path

    examples = sorted((Path(__file__).resolve().parents[1] / "examples").glob("*.toml"))
    assert len(examples) >= 2, examples
    for path in examples:
        s = load_scene(path)
        assert len(s.path.factors) >= 3 and s.displacements, path
