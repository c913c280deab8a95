"""A run owns its folder (taichi_gem.io.lock), and output paths are checked before the work
(taichi_gem.cli.main.check_outputs)."""

import json
import os
import signal
import socket
import subprocess
import sys

import pytest

from taichi_gem.cli.main import main
from taichi_gem.io import lock
from taichi_gem.io.lock import LOCK_NAME, FolderBusy, folder_lock, lock_holder

HOLD = """
import sys
from taichi_gem.io.lock import folder_lock
with folder_lock(sys.argv[1], command="run held.toml"):
    print("held", flush=True)
    sys.stdin.readline()
"""


@pytest.fixture
def holder(tmp_path):
    """Another process holding the lock of tmp_path / "run" until the test ends (or kills it)."""
    folder = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held", "the holder did not take the lock"
    yield folder, proc
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def test_a_folder_held_by_a_live_process_is_refused_naming_it(holder):
    folder, proc = holder
    with pytest.raises(FolderBusy) as e:
        with folder_lock(folder):
            pass
    msg = str(e.value)
    assert f"pid {proc.pid} on {socket.gethostname()}" in msg and "run held.toml" in msg, msg
    assert "\n" not in msg, msg
    assert lock_holder(folder)["pid"] == proc.pid, "the refused take touched the holder's file"


def test_taichi_gem_run_into_a_held_folder_is_one_line(holder, ti_runtime, tmp_path, capsys):
    folder, proc = holder
    scene = tmp_path / "s.toml"
    scene.write_text('[mesh]\nkind = "rectangle"\nwidth_mm = 1.0\nheight_mm = 1.0\nnx = 1\n'
                     'ny = 1\n[cells]\npacking = "hexagonal"\n[path]\nwaypoints = [1.0]\n'
                     '[[displacement]]\nset = "bottom"\ncomponent = "y"\n')
    assert main(["run", str(scene), "--out", str(folder), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("taichi-gem run: error: ") and f"pid {proc.pid}" in err, err
    assert len(err.splitlines()) == 1, err
    assert not (folder / "scene.toml").exists(), "the refused run wrote into the folder"


def test_the_lock_of_a_killed_process_is_taken_over_with_a_note(holder):
    folder, proc = holder
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert lock_holder(folder)["pid"] == proc.pid, "kill -9 left no lock file to recover"
    notes = []
    with folder_lock(folder, command="run again.toml", note=notes.append):
        assert lock_holder(folder)["pid"] == os.getpid()
    assert len(notes) == 1 and f"pid {proc.pid}" in notes[0], notes
    assert "no longer running" in notes[0], notes
    assert not (folder / LOCK_NAME).exists(), "the lock file outlived its holder"


def test_a_lock_file_written_by_a_dead_pid_is_recovered(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / LOCK_NAME).write_text(json.dumps({"pid": 2 ** 22 + 7, "host": "elsewhere"}))
    notes = []
    with folder_lock(folder, note=notes.append):
        rec = lock_holder(folder)
        assert (rec["pid"], rec["host"]) == (os.getpid(), socket.gethostname()), rec
    assert len(notes) == 1 and f"pid {2 ** 22 + 7} on elsewhere" in notes[0], notes


def test_nested_takes_in_one_process_are_counted_and_release_at_the_end(tmp_path):
    folder = tmp_path / "run"
    with folder_lock(folder):
        with folder_lock(folder):
            pass
        assert (folder / LOCK_NAME).is_file(), "the inner release dropped the outer lock"
    assert not (folder / LOCK_NAME).exists()


def test_a_file_is_no_run_folder(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(ValueError, match="afile: is a file, not a folder"):
        with folder_lock(f):
            pass


def test_without_flock_a_left_lock_file_is_refused_with_its_path(tmp_path, monkeypatch):
    monkeypatch.setattr(lock, "fcntl", None)
    folder = tmp_path / "run"
    with folder_lock(folder):
        assert lock_holder(folder)["pid"] == os.getpid()
    assert not (folder / LOCK_NAME).exists()
    (folder / LOCK_NAME).write_text(json.dumps({"pid": 12345, "host": "h"}))
    with pytest.raises(FolderBusy, match="if that run is gone, remove .*taichi-gem.lock"):
        with folder_lock(folder):
            pass


@pytest.mark.parametrize("argv, what", [
    (["rve", "PACK", "--strain", "0,-1,0", "--to", "0.01", "--out", "DIR"], "--out"),
    (["rve", "PACK", "--strain", "0,-1,0", "--to", "0.01", "--out", "F.csv", "--tangent", "DIR"],
     "--tangent"),
    (["pack", "--n", "10", "--out", "DIR"], "--out"),
    (["run", "SCENE", "--out", "FILE"], "--out"),
    (["example", "bending", "--out", "FILE"], "--out"),
])
def test_an_output_path_of_the_wrong_kind_is_refused_before_the_work(tmp_path, capsys,
                                                                     monkeypatch, argv, what):
    import taichi_gem.cli.main as cli

    (tmp_path / "DIR").mkdir()
    (tmp_path / "FILE").write_text("x")
    (tmp_path / "PACK").write_text("# cell 1 1\nx,y,r\n0.5,0.5,0.1\n")
    (tmp_path / "SCENE").write_text("not read")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "check_backend", lambda args: pytest.fail("got past the check"))
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    kind = "folder" if "DIR" in argv[argv.index(what) + 1] else "file"
    assert err.endswith(f"error: {what} {argv[argv.index(what) + 1]}: is a {kind}; give the "
                        + ("file to write" if kind == "folder" else "folder to write into")), err
