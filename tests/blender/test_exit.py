"""How a process that imported bpy ends (batch.run_script, batch.exit_program): the exit
status survives, an unexpected error gives 1 with its traceback, Blender's session
temporary folder goes away, and nothing crashes on the way out (the real Blender
binaries are checked by the window runs, tests/gui/window_run.py)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run_code(code: str) -> subprocess.CompletedProcess:
    prelude = textwrap.dedent(
        f"""
        import importlib.util, sys
        spec = importlib.util.spec_from_file_location("batch", {str(ROOT / "batch.py")!r})
        batch = importlib.util.module_from_spec(spec); spec.loader.exec_module(batch)
        """
    )
    return subprocess.run([sys.executable, "-c", prelude + textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=300, cwd=str(ROOT))


def test_status_and_temporary_folder_after_gpu_work():
    proc = run_code(
        """
        import bpy
        from tetraquads.shaders.gpu_init import ensure_gpu
        ensure_gpu()
        import gpu
        keep = gpu.types.GPUOffScreen(8, 8)  # alive at exit, as the drawing caches are
        print("TEMP", bpy.app.tempdir, flush=True)
        batch.exit_program(3)
        """
    )
    assert proc.returncode == 3, proc.stderr[-2000:]
    temp = [ln.split(" ", 1)[1] for ln in proc.stdout.splitlines() if ln.startswith("TEMP ")]
    assert temp and Path(temp[0]).name.startswith("blender_") and not Path(temp[0]).exists()


def test_success_after_registering_ends_with_0():
    proc = run_code(
        """
        import bpy
        pkg = batch.load_package()
        pkg.register()  # property update callbacks: bpy 4.2 crashed at exit after these
        pkg.unregister()
        batch.exit_program(0)
        """
    )
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_unexpected_error_gives_1_and_its_traceback():
    proc = run_code(
        """
        def broken(argv=None):
            raise ZeroDivisionError("a bug")
        batch.main = broken
        batch.exit_program(batch.run_script())
        """
    )
    assert proc.returncode == 1
    assert "Traceback" in proc.stderr and "ZeroDivisionError: a bug" in proc.stderr


def test_argparse_exits_keep_their_status():
    ok = run_code("sys.argv = ['batch.py', '--help']\nbatch.exit_program(batch.run_script())")
    assert ok.returncode == 0 and "usage" in ok.stdout.lower()
    bad = run_code("sys.argv = ['batch.py', 'no-such-command']\nbatch.exit_program(batch.run_script())")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
