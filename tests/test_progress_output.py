"""Progress lines of ``taichi-gem rve`` and ``taichi-gem pack``: on a terminal's stderr only,
with the stage of the work; none when stderr is a file or a pipe, or with --no-progress.

The commands run in child processes; a pseudo-terminal stands in for the user's terminal.
"""

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios

from taichi_gem.packing.disks import hexagonal_packing, write_packing


def _on_terminal(argv):
    """Run ``taichi-gem ARGV`` with stderr on a pseudo-terminal; (return code, what it showed)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))  # 160 columns
    proc = subprocess.Popen([sys.executable, "-m", "taichi_gem.cli", *argv],
                            stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    shown = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        shown += chunk
    proc.wait()
    os.close(master)
    return proc.returncode, shown.decode(errors="replace")


def _hex(tmp_path):
    path = tmp_path / "hex.csv"
    write_packing(path, hexagonal_packing(4, 4, 0.5))
    return str(path)


def test_rve_shows_its_stage_on_a_terminal(tmp_path):
    rc, shown = _on_terminal(["rve", _hex(tmp_path), "--strain", "1,0,0", "--to", "1e-4",
                              "--steps", "2", "--out", str(tmp_path / "c.csv")])
    assert rc == 0, shown[-2000:]
    assert "rve 16 disks: initial state" in shown, shown[-2000:]
    assert "rve 16 disks: steps" in shown and "step 2: 0 iterations, residual" in shown, shown[-2000:]


def test_rve_no_progress_flag(tmp_path):
    rc, shown = _on_terminal(["rve", _hex(tmp_path), "--strain", "1,0,0", "--to", "1e-4",
                              "--steps", "2", "--no-progress", "--out", str(tmp_path / "c.csv")])
    assert rc == 0, shown[-2000:]
    assert "rve 16 disks" not in shown, shown[-2000:]


def test_pack_prints_no_bar_when_stderr_is_not_a_terminal(tmp_path):
    r = subprocess.run([sys.executable, "-m", "taichi_gem.cli", "pack", "--n", "24", "--seed", "2",
                        "--tol-pressure", "1e-3", "--tol-force", "1e-3",
                        "--out", str(tmp_path / "p.csv")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "it/s" not in r.stderr and "pack:" not in r.stderr, r.stderr[-2000:]
    assert "wrote" in r.stdout, r.stdout
