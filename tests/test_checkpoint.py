"""Checkpoints survive a crash while written, a damaged one is one line, and a run resumes only
in the precision and on the backend that wrote it (taichi_gem.io.checkpoint)."""

import numpy as np
import pytest

from taichi_gem.cli.main import main
from taichi_gem.io.checkpoint import check_backend, load_checkpoint, save_checkpoint
from taichi_gem.macro import State

from test_fe2_io import TINY, scene_file


def _save(path, step, **meta):
    st = State(np.full(4, float(step)), np.ones((4, 3)), -np.ones((4, 3)), np.zeros((4, 3, 3)))
    save_checkpoint(path, step=step, load_factor=0.5 * step, state=st,
                    cells={"x": np.arange(1000.0)}, history={}, meta=meta)


@pytest.mark.parametrize("damage", ["truncated", "empty", "cut_in_the_middle", "garbage"])
def test_a_damaged_checkpoint_is_one_line_naming_the_file(tmp_path, damage):
    path = tmp_path / "checkpoint.npz"
    _save(path, 3)
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "empty": b"",
                      "cut_in_the_middle": data[:200] + data[400:],
                      "garbage": b"\x00" * 100}[damage])
    with pytest.raises(ValueError) as e:
        load_checkpoint(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: not a readable checkpoint (") and "\n" not in msg, msg


def test_resume_from_a_truncated_checkpoint_is_one_line(ti_runtime, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    _save(out / "checkpoint.npz", 1)
    (out / "checkpoint.npz").write_bytes((out / "checkpoint.npz").read_bytes()[:1000])
    assert main(["run", str(scene_file(tmp_path)), "--out", str(out), "--resume",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checkpoint.npz: not a readable checkpoint" in err[0], err


def test_a_write_that_fails_midway_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.npz"
    _save(path, 2)
    real = np.savez

    def crash_midway(fh, **arrays):
        real(fh, **arrays)
        fh.seek(fh.tell() // 2)
        fh.truncate()
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", crash_midway)
    with pytest.raises(OSError, match="No space left"):
        _save(path, 3)
    monkeypatch.setattr(np, "savez", real)
    ck = load_checkpoint(path)
    assert ck.step == 2 and np.all(ck.state.u == 2.0), (ck.step, ck.state.u)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.npz"], "temporary left"


@pytest.mark.parametrize("was, now, ok", [
    (("float64", "x64"), ("float64", "x64"), True),
    (("float64", "x64"), ("float32", "x64"), False),
    (("float32", "cuda"), ("float32", "x64"), False),
    ((None, None), ("float32", "cuda"), True),  # written before they were recorded
])
def test_resume_needs_the_checkpoint_precision_and_backend(tmp_path, was, now, ok):
    meta = {} if was[0] is None else {"precision": was[0], "resolved_arch": was[1],
                                      "arch": "cpu" if was[1] == "x64" else was[1]}
    _save(tmp_path / "c.npz", 1, **meta)
    ck = load_checkpoint(tmp_path / "c.npz")
    if ok:
        check_backend(ck, tmp_path / "c.npz", *now)
        return
    with pytest.raises(ValueError) as e:
        check_backend(ck, tmp_path / "c.npz", *now)
    msg = str(e.value)
    assert (f"written with precision {was[0]} on {was[1]}, this run has precision {now[0]} on "
            f"{now[1]}") in msg and f"--precision {was[0]} --arch {meta['arch']}" in msg, msg


def test_a_run_records_its_backend_and_refuses_to_resume_in_float32(ti_runtime, tmp_path):
    from taichi_gem.coupling.run import run_scene
    from taichi_gem.io.scene import load_scene
    from taichi_gem.runtime.backend import Runtime

    scene = load_scene(scene_file(tmp_path, TINY.replace('title = "tiny"',
                                                         'title = "tiny"\nfigures = false')))
    out = tmp_path / "o"
    assert run_scene(scene, out, stop_after=1).status == "stopped"  # no runtime given
    meta = load_checkpoint(out / "checkpoint.npz").meta
    assert (meta["precision"], meta["resolved_arch"]) == (ti_runtime.precision,
                                                          ti_runtime.resolved_arch), meta
    other = "float32" if ti_runtime.precision == "float64" else "float64"
    with pytest.raises(ValueError, match=f"this run has precision {other}"):
        run_scene(scene, out, resume=True,
                  runtime=Runtime(ti_runtime.arch, other, ti_runtime.resolved_arch))
    assert load_checkpoint(out / "checkpoint.npz").step == 1
