"""After --resume, the row logs (trials.csv, substeps.csv) hold the rows of the run that was
not interrupted: the rows written after the checkpoint are dropped, then written again
(taichi_gem.io.output.RowLog, taichi_gem.cli.run)."""

import numpy as np
import pytest

from taichi_gem.io.output import RowLog

from test_fe2_io import TINY, read_csv, scene_file

NOT_REPEATABLE = ("trial", "wall_s", "tangent_s")  # counters and clocks of one process


class Killed(Exception):
    """Stands for kill -9 after the rows of steps 3 and 4 were written, before step 4's
    checkpoint (the last one on the disk is step 2's)."""


def test_a_run_killed_between_checkpoints_resumes_to_the_same_logs(ti_runtime, tmp_path,
                                                                   monkeypatch):
    import taichi_gem.coupling.run as cr  # where the run calls save_checkpoint
    from taichi_gem.coupling.run import run_scene
    from taichi_gem.io.checkpoint import load_checkpoint
    from taichi_gem.io.scene import load_scene

    scene = load_scene(scene_file(tmp_path, TINY.replace(
        'title = "tiny"', 'title = "tiny"\nfigures = false\ncheckpoint_every = 2')))
    assert run_scene(scene, tmp_path / "full").status == "finished"
    real_save = cr.save_checkpoint

    def kill_before_step_4(path, **kw):
        if kw["step"] == 4:
            raise Killed
        real_save(path, **kw)

    monkeypatch.setattr(cr, "save_checkpoint", kill_before_step_4)
    part = tmp_path / "part"
    with pytest.raises(Killed):
        run_scene(scene, part)
    monkeypatch.setattr(cr, "save_checkpoint", real_save)
    assert load_checkpoint(part / "checkpoint.npz").step == 2
    _, subs_killed = read_csv(part / "substeps.csv")
    assert set(subs_killed[:, 0].astype(int)) == {1, 2, 3, 4}, "the kill came too early"
    assert run_scene(scene, part, resume=True).status == "finished"

    shead, subs = read_csv(tmp_path / "full" / "substeps.csv")
    _, subs_part = read_csv(part / "substeps.csv")
    assert np.array_equal(subs_part, subs), (shead, subs_part, subs)
    thead, trials = read_csv(tmp_path / "full" / "trials.csv")
    _, trials_part = read_csv(part / "trials.csv")
    same = [i for i, c in enumerate(thead) if c not in NOT_REPEATABLE]
    assert trials_part.shape == trials.shape, (trials_part[:, 0], trials[:, 0])
    assert np.array_equal(trials_part[:, same], trials[:, same], equal_nan=True), \
        (trials_part[:, 0], trials[:, 0])


def test_a_row_log_keeps_the_rows_a_checkpoint_had_seen(tmp_path):
    path = tmp_path / "log.csv"
    log = RowLog(path, "a,b", resume=False)
    for i in range(5):
        log.append([str(i), str(2 * i)])
    assert log.rows == 5
    again = RowLog(path, "a,b", resume=True, keep=3)
    assert again.rows == 3 and path.read_text() == "a,b\n0,0\n1,2\n2,4\n", path.read_text()
    again.append(["9", "9"])
    assert RowLog(path, "a,b", resume=True).rows == 4  # no count: all rows kept
    assert RowLog(path, "a,b", resume=True, keep=10).rows == 4
    assert RowLog(path, "a,b", resume=False).rows == 0 and path.read_text() == "a,b\n"
