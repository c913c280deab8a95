"""The cells of a run sharded over Ray workers (taichi_gem.coupling.shards): the bits of the
single-process run on the reduced biaxial and the bonded block, checkpoints that resume
with another number of workers, a worker killed mid-run. A local Ray cluster of 3 CPUs for
the module (its workers are processes of their own, each initialising Taichi)."""

import json
import logging
import os
import signal
import tomllib
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from taichi_gem.cli.main import main  # noqa: E402
from taichi_gem.coupling.shards import (Workers, WorkerLost, blocks_of, merged_states,  # noqa: E402
                                        split_state)
from taichi_gem.io.scene import parse_scene  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# columns that are wall times (they differ between any two runs)
WALL = {"wall_s", "tangent_s", "cell_s"}


@pytest.fixture(scope="module")
def cluster():
    """Six logical CPUs: one per worker, for the pair of the module, a pool of three and
    one of one beside it (the workers of these small batches wait on each other more than
    they compute)."""
    ray.init(address="local", num_cpus=6, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def pair(ti_runtime, cluster):
    """Two workers for the module (the pool restarts a killed one at its next batch)."""
    with Workers(2) as w:
        yield w


def bonded_block_data() -> dict:
    data = tomllib.loads((EXAMPLES / "bonded_block.toml").read_text())
    data["run"]["figures"] = False
    return data


def bonded_block():
    return parse_scene(bonded_block_data(), "bonded_block.toml", EXAMPLES)


@pytest.fixture(scope="module")
def rve64(ti_runtime, tmp_path_factory):
    """The reduced biaxial example's cell: 64 disks generated from seed 1 at 0.2 MPa."""
    from taichi_gem.packing import generate
    from taichi_gem.packing.disks import write_packing

    pk, _ = generate.generate(64, 0.2, 50.0, seed=1)
    path = tmp_path_factory.mktemp("rve64") / "rve64.csv"
    write_packing(path, pk)
    return path


def reduced_biaxial(packing, steps=4, cells=None, solver=None):
    """The example's reduced biaxial at 0.2 MPa (1 x 2 elements, 64-disk cells), ``steps``
    load steps to 0.2 % each instead of 12 to 2.4 % (``cells``, ``solver``: keys changed)."""
    from taichi_gem.cli.example import biaxial_scene

    data = biaxial_scene(0.2, str(packing), False, size=(1, 2, steps))
    data["run"]["figures"] = False
    data["cells"].update(cells or {})
    data["solver"].update(solver or {})
    return parse_scene(data, "biaxial (reduced)", Path.cwd())


@pytest.fixture(scope="module")
def bonded_alone(ti_runtime, tmp_path_factory):
    """The bonded block run in this process (the reference)."""
    from taichi_gem.coupling.run import run_scene

    out = tmp_path_factory.mktemp("bonded_alone")
    assert run_scene(bonded_block(), out).status == "finished"
    return out


def read_table(path, skip=WALL):
    lines = path.read_text().strip().splitlines()
    head = lines[0].split(",")
    keep = [i for i, c in enumerate(head) if c not in skip]
    return [head[i] for i in keep], [[ln.split(",")[i] for i in keep] for ln in lines[1:]]


def assert_same_run(a: Path, b: Path, resumed: bool = False) -> None:
    """Two run folders hold the same results, to the bit: CSVs (wall times aside, and the
    trial numbers, which restart at a resume), the ParaView series, the probe cells and the
    committed state of the checkpoint."""
    for name in ("load_displacement.csv", "reactions.csv", "substeps.csv"):
        assert (a / name).read_text() == (b / name).read_text(), f"{name} differs"
    skip = WALL | ({"trial"} if resumed else set())
    for name in ("trials.csv", "convergence.csv"):
        ta, tb = read_table(a / name, skip), read_table(b / name, skip)
        assert ta == tb, f"{name} differs:\n{ta}\n{tb}"
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file()
                   and p.parts[len(a.parts)] in ("fields", "gauss", "probes"))
    assert files, "no series written"
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f"{f} differs"
    with np.load(a / "checkpoint.npz") as za, np.load(b / "checkpoint.npz") as zb:
        keys = [k for k in za.files if k.startswith("macro/") or k in (
            "cells/fe2_committed_stress", "cells/fe2_committed_tangent", "cells/s",
            "cells/theta", "cells/T0", "cells/bond0", "cells/H0", "cells/cracks")]
        for k in keys:
            assert np.array_equal(za[k], zb[k]), f"checkpoint {k} differs"


# ------------------------------------------------------------------ the state layout
def test_a_state_split_over_shards_merges_back_to_the_same_arrays(ti_runtime):
    """Three ragged cells (16, 24 and 16 disks), bonded and sheared so that bonds broke:
    the batch's state split into shards (0) and (1, 2) and loaded into batches of those
    cells gives them the batch's contacts and stresses, and taken back merges into the
    batch's state array for array, the crack log included."""
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams
    from taichi_gem.cell.solver import solve_step
    from taichi_gem.packing.disks import hexagonal_packing

    packs = [hexagonal_packing(4, 4), hexagonal_packing(4, 6), hexagonal_packing(4, 4)]
    params = ContactParams(kn=50, kt=35, phi_deg=25, cn=0.05, ct=0.05)
    whole = CellBatch(packs, params, bonds=True)
    whole.bond_initial_contacts()
    rep = solve_step(whole, np.array([[0.0, 0.02], [0.02, 0.0]]))
    whole.commit()
    state = whole.state_dict()
    assert len(state["cracks"]) > 0, "no bond broke: the crack log is not exercised"
    assert rep.all_converged, rep
    ranges = [(0, 1), (1, 3)]
    parts = split_state(state, ranges, whole.nd_np)
    subs = [CellBatch(packs[a:b], params, bonds=True) for a, b in ranges]
    for sub, part in zip(subs, parts):
        sub.load_state(part)
    # the shards' contacts are the batch's (partner disks and mates renumbered right)
    stress = np.concatenate([sub.stress_voigt() for sub in subs])
    assert np.array_equal(stress, whole.stress_voigt()), (stress, whole.stress_voigt())
    counts = np.concatenate([sub.contact_counts() for sub in subs])
    assert np.array_equal(counts, whole.contact_counts()), counts
    back = merged_states([sub.state_dict() for sub in subs], [sub.nd_np for sub in subs])
    assert sorted(back) == sorted(state)
    for k in state:
        assert np.array_equal(back[k], state[k]), f"{k} differs after split and merge"
    with pytest.raises(ValueError, match="checkpoint holds 3 cells / 56 disks, this batch 2"):
        split_state(state, [(0, 1), (1, 2)], whole.nd_np[:2])


def test_blocks_are_contiguous_and_a_worker_needs_a_gauss_point():
    assert blocks_of(8, 2) == [(0, 4), (4, 8)] and blocks_of(7, 3) == [(0, 3), (3, 5), (5, 7)]
    with pytest.raises(ValueError, match="9 workers for 8 Gauss points: each worker needs at "
                                         r"least one \(at most 8 workers\)"):
        blocks_of(8, 9)


# ------------------------------------------------------------------ the same bits
def test_two_workers_give_the_bonded_block_of_one_process(pair, bonded_alone, tmp_path):
    from taichi_gem.coupling.run import run_scene

    assert run_scene(bonded_block(), tmp_path / "two", workers=pair).status == "finished"
    assert_same_run(bonded_alone, tmp_path / "two")
    info = json.loads((tmp_path / "two" / "run.json").read_text())
    assert info["workers"] == 2 and info["status"] == "finished", info


@pytest.mark.float64_only("the reduced biaxial's 64-disk cell is generated at the generator's "
                           "default tolerance, which float32 cannot resolve (refused)")
def test_two_workers_give_the_reduced_biaxial_of_one_process(pair, rve64, tmp_path):
    from taichi_gem.coupling.run import run_scene

    scene = reduced_biaxial(rve64)
    assert run_scene(scene, tmp_path / "one").status == "finished"
    assert run_scene(scene, tmp_path / "two", workers=pair).status == "finished"
    _, rows = read_table(tmp_path / "one" / "trials.csv")
    assert len(rows) >= 8, rows  # several Newton iterations per load step
    assert_same_run(tmp_path / "one", tmp_path / "two")
    info = json.loads((tmp_path / "two" / "run.json").read_text())
    assert info["trials_stopped_per_worker"] == 0, info


@pytest.mark.float64_only("the reduced biaxial's 64-disk cell is generated at the generator's "
                           "default tolerance, which float32 cannot resolve (refused)")
def test_failed_trials_give_the_rows_and_the_failure_of_one_process(pair, rve64, tmp_path):
    """Cells allowed 3 Newton iterations fail (and sub-step) in both workers until the run
    fails at its bisection floor: the same trial rows (failed cells, abandoned ones, the
    first failed Gauss point) and the same one-line failure as one process, and run.json
    counts the failed trials in which the workers may have stopped apart."""
    from taichi_gem.coupling.run import run_scene

    scene = reduced_biaxial(rve64, steps=2, cells={"max_newton": 3},
                            solver={"max_bisections": 1, "path_following": 0,
                                    "rescue_restarts": 0, "rescue_substeps": 1})
    one = run_scene(scene, tmp_path / "one")
    two = run_scene(scene, tmp_path / "two", workers=pair)
    assert one.status == two.status == "failed", (one, two)
    assert two.message == one.message and "did not reach equilibrium" in one.message, (one, two)
    head, rows = read_table(tmp_path / "one" / "trials.csv")
    assert any(r[head.index("ok")] == "0" and r[head.index("abandoned_cells")] != "0"
               for r in rows), rows
    assert read_table(tmp_path / "two" / "trials.csv") == (head, rows)
    info = json.loads((tmp_path / "two" / "run.json").read_text())
    assert info["status"] == "failed" and info["trials_stopped_per_worker"] >= 1, info


# ------------------------------------------------------------------ checkpoints, faults
def test_a_checkpoint_resumes_with_another_number_of_workers(pair, bonded_alone, tmp_path):
    """2 workers for 3 load steps, then one process; one process, then 3 workers."""
    from taichi_gem.coupling.run import run_scene

    scene = bonded_block()
    a = tmp_path / "two_then_one"
    assert run_scene(scene, a, stop_after=3, workers=pair).status == "stopped"
    assert run_scene(scene, a, resume=True).status == "finished"
    assert_same_run(bonded_alone, a, resumed=True)
    b = tmp_path / "one_then_three"
    assert run_scene(scene, b, stop_after=3).status == "stopped"
    with Workers(3) as three:
        assert run_scene(scene, b, resume=True, workers=three).status == "finished"
    assert_same_run(bonded_alone, b, resumed=True)


def test_a_killed_worker_ends_the_run_in_one_line_and_resume_gives_the_same_result(
        pair, bonded_alone, tmp_path, monkeypatch):
    """Worker 1's process is killed right after the checkpoint of load step 2: the next
    trial ends the run with one line naming the worker, its Gauss points and that
    checkpoint; --resume (the pool restarts the worker) ends where the run that was not
    killed ends, to the bit."""
    import taichi_gem.coupling.run as cr  # where the run calls save_checkpoint
    from taichi_gem.coupling.run import run_scene

    real_save, victim = cr.save_checkpoint, []

    def kill_after_step_2(path, **kw):
        real_save(path, **kw)
        if kw["step"] == 2 and not victim:
            victim.append(pair.pids()[1])
            os.kill(victim[0], signal.SIGKILL)

    monkeypatch.setattr(cr, "save_checkpoint", kill_after_step_2)
    part = tmp_path / "part"
    with pytest.raises(WorkerLost) as err:
        run_scene(bonded_block(), part, workers=pair)
    msg = str(err.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"worker 1 (Gauss points 4-7, pid {victim[0]} on "), msg
    assert f"the last checkpoint is {part / 'checkpoint.npz'} (after load step 2)" in msg, msg
    info = json.loads((part / "run.json").read_text())
    assert info["status"] == "failed" and info["last_step"] == 2, info
    monkeypatch.setattr(cr, "save_checkpoint", real_save)
    assert run_scene(bonded_block(), part, resume=True, workers=pair).status == "finished"
    assert victim[0] not in pair.pids(), "the killed worker was not replaced"
    assert_same_run(bonded_alone, part, resumed=True)


# ------------------------------------------------------------------ the command
def test_the_run_command_with_one_worker_and_its_errors(cluster, bonded_alone, tmp_path,
                                                         capsys):
    scene = tmp_path / "bonded_block.toml"
    text = (EXAMPLES / "bonded_block.toml").read_text()
    scene.write_text(text.replace('title = "bonded-block"', 'title = "bonded-block"\n'
                                  "figures = false"))
    out = tmp_path / "one_worker"
    assert main(["run", str(scene), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert "workers=1;" in capsys.readouterr().out
    assert_same_run(bonded_alone, out)
    for args, line in (
            (["--workers", "0"], "taichi-gem run: error: --workers must be >= 1, got 0"),
            (["--workers", "9"], "taichi-gem run: error: 9 workers for 8 Gauss points: each "
                                 "worker needs at least one (at most 8 workers)"),
            (["--ray-address", "auto"], "taichi-gem run: error: --ray-address needs --workers "
                                        "N (the actors to start on that cluster)")):
        assert main(["run", str(scene), "--out", str(tmp_path / "bad")] + args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [line], err


# ------------------------------------------------------------------ batch independence
@pytest.mark.float64_only("the two cells are stored float64 states; in float32 both fail the "
                           "first trial, and give_up = 0 then abandons cell 0 beside cell 1 by "
                           "design (give_up counts the batch's failures)")
def test_a_cell_has_the_same_bits_alone_and_beside_another(ti_runtime):
    """Two cells of the reduced biaxial (max_newton 20, in load step 11), stored in
    tests/data/two_cells_escape.npz, solved under two trials of their load step: cell 0
    alone in its batch and beside cell 1 must end with the same bits (cell 0's Krylov solve
    fails in an iteration where cell 1 steps: it keeps its pending escape, as alone). It is
    what sharding needs of the cells, and what one batch's results need too."""
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams, SolverSettings
    from taichi_gem.cell.solver import solve_step
    from taichi_gem.cell.tangent import consistent_tangent
    from taichi_gem.packing.disks import Packing

    with np.load(Path(__file__).parent / "data" / "two_cells_escape.npz") as z:
        data = {k: z[k] for k in z.files}
    state = {k[6:]: v for k, v in data.items() if k.startswith("state/")}
    pk = Packing(data["x"], data["r"], data["cell"], {})
    params = ContactParams(kn=50.0, kt=35.0, phi_deg=25.0)
    settings = SolverSettings(**json.loads(str(data["settings"])))
    stress = []
    for cells, part in ((2, state), (1, split_state(state, [(0, 1)], [pk.n, pk.n])[0])):
        b = CellBatch([pk] * cells, params, settings)
        b.load_state(part)
        for dE in (data["dE1"], data["dE2"]):
            rep = solve_step(b, np.ascontiguousarray(dE[:cells]), give_up=0)
            if rep.all_converged:
                consistent_tangent(b)
        stress.append(b.stress_voigt()[0])
    assert np.array_equal(stress[0], stress[1]), stress
