"""The backend asked for runs, or is a one-line error naming what is here; never a crash, never
a silent fall-back to the CPU (taichi_gem.runtime.backend)."""

import subprocess
import sys
from pathlib import Path

import pytest

from taichi_gem.runtime import backend
from taichi_gem.runtime.backend import BackendUnavailable, resolve_arch

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "taichi_gem.cli"]
RVE = ["rve", str(ROOT / "taichi_gem" / "data" / "rve200.csv"), "--strain", "0,-1,0",
       "--to", "0.001", "--steps", "1"]


def test_the_probe_of_this_machine_does_not_crash_the_process():
    """Taichi's own probe of ti.gpu segfaults on a machine without a GPU; ours runs in a
    child, so asking is safe here whatever the machine has."""
    found = backend.probe_archs(backend.GPU_ARCHS)
    assert set(found) == set(backend.GPU_ARCHS) and all(isinstance(v, bool) for v in found.values())
    assert backend.available_gpus() == tuple(a for a in backend.GPU_ARCHS if found[a])


def test_a_probe_that_crashes_loses_only_that_backend(monkeypatch):
    crash_on_vulkan = ("import os, signal, sys\n"
                       "for name in sys.argv[1:]:\n"
                       "    if name == 'vulkan':\n"
                       "        os.kill(os.getpid(), signal.SIGSEGV)\n"
                       "    print(name, 1, flush=True)\n")
    monkeypatch.setattr(backend, "PROBE_CODE", crash_on_vulkan)
    assert backend.probe_archs(("cuda", "vulkan", "metal")) == {
        "cuda": True, "vulkan": False, "metal": True}


@pytest.mark.parametrize("here, arch, precision, expect", [
    ((), "cpu", "float64", "cpu"),
    (("cuda", "vulkan"), "gpu", "float64", "cuda"),
    (("vulkan",), "gpu", "float32", "vulkan"),
    (("vulkan",), "vulkan", "float32", "vulkan"),
    ((), "gpu", "float32", "arch gpu: Taichi finds no GPU backend on this machine (none of cuda, "
                           "vulkan, metal; available: cpu)"),
    (("vulkan",), "gpu", "float64", "arch gpu: the GPU backends here (vulkan) have no float64"),
    (("vulkan",), "cuda", "float64", "arch cuda: Taichi finds no cuda device on this machine "
                                     "(available: cpu, vulkan)"),
    (("metal",), "metal", "float64", "arch metal: precision float64 is not supported on metal"),
])
def test_resolve_arch_picks_a_present_backend_or_names_what_is_here(monkeypatch, here, arch,
                                                                    precision, expect):
    monkeypatch.setattr(backend, "available_gpus", lambda: here)
    if expect.startswith("arch "):
        with pytest.raises(BackendUnavailable) as e:
            resolve_arch(arch, precision)
        assert str(e.value).startswith(expect) and "\n" not in str(e.value), str(e.value)
    else:
        assert resolve_arch(arch, precision) == expect


def test_gpu_without_a_gpu_is_one_line_before_the_work(monkeypatch, capsys, tmp_path):
    from taichi_gem.cli.main import main

    monkeypatch.setattr(backend, "available_gpus", lambda: ())
    monkeypatch.setattr("taichi_gem.init", lambda *a, **k: pytest.fail("init reached"))
    assert main(RVE + ["--out", str(tmp_path / "c.csv"), "--arch", "gpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("taichi-gem rve: error: arch gpu: Taichi finds no GPU backend on this "
                   "machine (none of cuda, vulkan, metal; available: cpu)"), err


def test_gpu_states_which_backend_it_runs_on(monkeypatch, capsys, tmp_path):
    from taichi_gem.cli import main as cli

    monkeypatch.setattr(backend, "available_gpus", lambda: ("vulkan",))
    args = cli.build_parser().parse_args(RVE + ["--out", "c.csv", "--arch", "gpu",
                                                "--precision", "float32"])
    cli.check_backend(args)
    assert capsys.readouterr().err == "taichi-gem rve: --arch gpu: running on vulkan\n"


@pytest.mark.parametrize("arch", ["gpu", "cuda", "vulkan", "metal"])
def test_each_gpu_arch_on_this_machine_runs_or_is_one_line_never_a_signal(arch, tmp_path):
    """The command as a user runs it, in a child: on this machine's backends (probed) it
    either runs on what was asked for, or exits 2 with one line naming what is here."""
    r = subprocess.run(CLI + RVE + ["--out", str(tmp_path / "c.csv"), "--arch", arch,
                                    "--precision", "float32"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600)
    here = backend.available_gpus()
    if (arch == "gpu" and here) or arch in here:
        ran = here[0] if arch == "gpu" else arch
        assert r.returncode == 0 and f"arch={ran}" in r.stdout, (r.returncode, r.stderr[-500:])
    else:
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stderr[-500:])
        assert lines[0].startswith(f"taichi-gem rve: error: arch {arch}: Taichi finds no "), lines
        assert lines[0].endswith("available: cpu)") or "available: cpu, " in lines[0], lines
        assert not (tmp_path / "c.csv").exists()
