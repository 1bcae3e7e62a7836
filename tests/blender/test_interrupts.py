"""Interrupted runs leave nothing beside their outputs: ``batch.py build`` with four
outputs, sent SIGINT (Ctrl-C) or SIGTERM at stages from meshing (the band being
refined) through fitting to the middle of the output phase.
Each run ends with status 130 (SIGINT) or 143 (SIGTERM) and one line, or — when the
signal came after the outputs were moved into place — with all of them; never with a
partial or temporary file.  A run killed by SIGKILL cannot clean up: the next run
writing the same outputs removes what it left (and only files of dead processes).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import trimesh

ROOT = Path(__file__).resolve().parents[2]
FAST = ["--samples", "3000", "--resolution", "0.12", "--seed", "1"]
OUTPUTS = ("x.npz", "x.ply", "x.blend", "x.png")


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    path = tmp_path_factory.mktemp("input") / "ball.obj"
    trimesh.creation.icosphere(subdivisions=3, radius=0.7).export(path)
    return path


def start(mesh: Path, out: Path, outputs=OUTPUTS) -> subprocess.Popen:
    args = [sys.executable, str(ROOT / "batch.py"), "build", str(mesh), *FAST]
    for name in outputs:
        option = {".npz": "--tetraquad", ".ply": "--mesh", ".blend": "--blend", ".png": "--image"}[Path(name).suffix]
        args += [option, str(out / name)]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(out))


def wait_for(proc: subprocess.Popen, marker: str, timeout: float = 120.0) -> list[str]:
    """Stderr lines up to and including the first that contains ``marker``."""
    seen = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        seen.append(line.rstrip("\n"))
        if marker in line:
            return seen
    raise AssertionError(f"the build never reached '{marker}': {seen}")


def finish(proc: subprocess.Popen, seen: list[str]) -> tuple[int, list[str]]:
    rest = proc.stderr.read()
    proc.wait(timeout=120)
    proc.stdout.read()
    return proc.returncode, seen + rest.splitlines()


@pytest.mark.parametrize(
    "signum, marker, delay",
    [
        (signal.SIGINT, "10 %  tetrahedralize", 0.0),  # while the band is refined
        (signal.SIGINT, "%  fit", 0.0),  # after the band is made
        (signal.SIGTERM, "writing outputs", 0.15),  # importing bpy
        (signal.SIGINT, "writing outputs", 0.5),
        (signal.SIGTERM, "writing outputs", 0.9),
    ],
)
def test_an_interrupt_leaves_nothing_beside_the_outputs(mesh, tmp_path, signum, marker, delay):
    proc = start(mesh, tmp_path, OUTPUTS if marker == "writing outputs" else OUTPUTS[:1])
    seen = wait_for(proc, marker)
    time.sleep(delay)
    proc.send_signal(signum)
    status, lines = finish(proc, seen)
    left = sorted(p.name for p in tmp_path.iterdir())
    if status == 0:  # the signal came after the outputs were in place
        assert left == sorted(OUTPUTS if marker == "writing outputs" else OUTPUTS[:1]), left
        return
    expected = 130 if signum == signal.SIGINT else 143
    assert status == expected, lines
    text = "\n".join(lines)
    assert "Traceback" not in text, text
    messages = [ln for ln in lines if ln.strip() and not ln.startswith(("[tetraquads]", "EGL"))]
    assert len(messages) == 1 and ("interrupted" if signum == signal.SIGINT else "terminated") in messages[0], messages
    assert left == [], left


#: ``batch.py`` run as a script, with a signal sent to itself while the outputs are moved
#: into place (from inside the commit) or right after the commit returned
LATE_SIGNAL = """
import importlib.util, os, signal, sys
root, signum, when = sys.argv[1], int(sys.argv[2]), sys.argv[3]
sys.argv = [os.path.join(root, "batch.py"), *sys.argv[4:]]
spec = importlib.util.spec_from_file_location("batch_late_signal", sys.argv[0])
batch = importlib.util.module_from_spec(spec)
spec.loader.exec_module(batch)
from tetraquads.core import outputs

def send(function):
    def sending(*args):
        result = function(*args)
        os.kill(os.getpid(), signum)
        return result
    return sending

if when == "in the commit":
    outputs._fsync_folder = send(outputs._fsync_folder)
else:
    outputs.StagedOutputs.commit = send(outputs.StagedOutputs.commit)
batch.exit_program(batch.run_script())
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("when", ["in the commit", "after the commit"])
def test_a_signal_once_the_outputs_are_in_place_lets_the_command_complete(mesh, tmp_path, signum, when):
    """Moved into place, the outputs cannot be taken back: the command completes, prints
    what it wrote and exits 0."""
    outputs = OUTPUTS[:2]
    args = [sys.executable, "-c", LATE_SIGNAL, str(ROOT), str(int(signum)), when, "build", str(mesh), *FAST,
            "--tetraquad", str(tmp_path / outputs[0]), "--mesh", str(tmp_path / outputs[1])]
    proc = subprocess.run(args, capture_output=True, text=True, cwd=str(tmp_path), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(outputs)
    assert [ln for ln in proc.stdout.splitlines() if ln.startswith("wrote ")] == [f"wrote {tmp_path / n}" for n in outputs]
    assert "Traceback" not in proc.stderr


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_the_next_run_removes_what_a_killed_run_left(mesh, tmp_path):
    proc = start(mesh, tmp_path)
    seen = wait_for(proc, "writing outputs")
    time.sleep(0.3)
    proc.kill()  # SIGKILL: no cleanup possible
    finish(proc, seen)
    killed = proc.pid
    dead = _dead_pid()
    stale = [f".x.part{killed}.npz", f".x.part{dead}.npz", f".x.part{dead}.blend@", f".x.part{dead}.png", f".x.part{dead}.ply"]
    for name in stale:
        (tmp_path / name).write_bytes(b"partial")
    alive = tmp_path / f".x.part{os.getpid()}.npz"  # a run still in progress: kept
    alive.write_bytes(b"in progress")
    other = tmp_path / f".y.part{dead}.npz"  # another output's: not this run's business
    other.write_bytes(b"partial")
    proc = start(mesh, tmp_path)
    status, lines = finish(proc, [])
    assert status == 0, lines
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([*OUTPUTS, alive.name, other.name]), left


def test_the_output_folder_deleted_during_a_build(mesh, tmp_path):
    """The folder vanishes while the build fits: one line naming the output, exit 2."""
    import shutil

    out = tmp_path / "out"
    out.mkdir()
    proc = start(mesh, out, OUTPUTS[:2])
    seen = wait_for(proc, "%  fit")
    shutil.rmtree(out)
    status, lines = finish(proc, seen)
    assert status == 2, lines
    messages = [ln for ln in lines if ln.strip() and not ln.startswith(("[tetraquads]", "EGL"))]
    assert len(messages) == 1 and "no longer exists" in messages[0], messages
    assert "Traceback" not in "\n".join(lines)
    assert list(tmp_path.iterdir()) == []


#: ``batch.exit_program`` after a command, with a thread Python's exit waits for
AT_EXIT = """
import importlib.util, os, sys, threading, time
spec = importlib.util.spec_from_file_location("batch_at_exit", os.path.join(sys.argv[1], "batch.py"))
batch = importlib.util.module_from_spec(spec)
spec.loader.exec_module(batch)
threading.Thread(target=time.sleep, args=(1.5,)).start()
print("exiting", flush=True)
batch.exit_program(int(sys.argv[2]))
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("status", [0, 2])
def test_a_signal_while_the_process_exits_keeps_its_status(signum, status):
    """Once the exit status is decided, a signal that arrives while Python finalises
    neither changes it nor prints anything (the process is past its last output)."""
    proc = subprocess.Popen([sys.executable, "-c", AT_EXIT, str(ROOT), str(status)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "exiting"
    time.sleep(0.5)
    proc.send_signal(signum)
    _, errors = proc.communicate(timeout=60)
    assert proc.returncode == status and errors.strip() == "", (proc.returncode, errors)
