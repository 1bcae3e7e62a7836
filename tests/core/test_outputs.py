"""core.outputs: staged outputs are complete or absent.

Staging refuses folders, missing folders, inputs and duplicates; a failed write leaves
nothing and its OSError becomes one line; commit moves everything at once; partial
files of dead runs are removed (those of live runs kept); PNGs are read back chunk by
chunk, so a cut or damaged file is told from a complete one."""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import struct
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest

from tetraquads.core.errors import TetraQuadError
from tetraquads.core.signals import held
from tetraquads.core.outputs import (
    OutputError,
    StagedOutputs,
    atomic_output,
    remove_stale_partials,
    temporary_name,
    verify_png,
    write_failure,
    writer_failure,
)


def _png(width: int, height: int) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    rows = b"".join(b"\0" + bytes(range(4 * width)) for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def test_verify_png_tells_complete_from_cut_and_damaged(tmp_path):
    path = tmp_path / "a.png"
    data = _png(16, 8)
    path.write_bytes(data)
    assert verify_png(path, 16, 8) is None
    assert "expected 17x8" in verify_png(path, 17, 8)
    for cut in (0, 8, 20, len(data) // 2, len(data) - 1):
        path.write_bytes(data[:cut])
        assert verify_png(path) is not None, cut
    damaged = bytearray(data)
    damaged[40] ^= 0xFF
    path.write_bytes(bytes(damaged))
    assert "CRC" in verify_png(path)


def test_a_writer_failure_with_room_left_keeps_the_writers_words(tmp_path):
    exc = writer_failure(tmp_path / "scene.blend", "Blender could not save it (Failed to write blendfile)")
    assert exc.errno == errno.EIO
    message = str(write_failure(tmp_path / "scene.blend", exc, "blend"))
    assert message == "cannot write blend file scene.blend: Blender could not save it (Failed to write blendfile)"


def test_staging_refuses_what_it_must(tmp_path):
    source = tmp_path / "in.npz"
    source.write_bytes(b"input")
    (tmp_path / "folder.npz").mkdir()
    outputs = StagedOutputs([source])
    for path, match in (
        (source, "also an input"),
        (tmp_path / "folder.npz", "is a folder"),
        (str(tmp_path / "dir") + os.sep, "is a folder, not a file name"),
        (tmp_path / "missing" / "x.npz", "does not exist"),
        (tmp_path / "x.txt", "must end in .npz"),
    ):
        with pytest.raises(OutputError, match=match):
            outputs.stage(path, (".npz",), "TetraQuad")
    outputs.stage(tmp_path / "a.npz", (".npz",), "TetraQuad")
    with pytest.raises(OutputError, match="given for two outputs"):
        outputs.stage(tmp_path / "a.npz", (".npz",), "TetraQuad")
    outputs.discard()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.npz", "in.npz"]


def test_a_failed_write_leaves_nothing_and_says_why_in_one_line(tmp_path):
    old = tmp_path / "out.npz"
    old.write_bytes(b"old")

    def write(tmp):
        tmp.write_bytes(b"half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OutputError, match="cannot write TetraQuad file out.npz: no space left on device") as info:
        atomic_output(old, write, "TetraQuad")
    assert "\n" not in str(info.value) and isinstance(info.value, TetraQuadError)
    assert old.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.npz"]
    assert "disk quota" in str(write_failure(old, OSError(errno.EDQUOT, "x")))
    assert "folder no longer exists" in str(write_failure(old, FileNotFoundError(errno.ENOENT, "x")))


def test_commit_moves_all_or_none(tmp_path):
    with StagedOutputs() as outputs:
        a = outputs.stage(tmp_path / "a.npz", (".npz",), "A")
        b = outputs.stage(tmp_path / "b.png", (".png",), "B")
        a.write_bytes(b"a")
        with pytest.raises(OutputError, match="b.png: it was not written"):
            outputs.commit()
    assert list(tmp_path.iterdir()) == []
    with StagedOutputs() as outputs:
        a = outputs.stage(tmp_path / "a.npz", (".npz",), "A")
        b = outputs.stage(tmp_path / "b.png", (".png",), "B")
        a.write_bytes(b"a")
        b.write_bytes(b"b")
        done = outputs.commit()
    assert [p.name for p in done] == ["a.npz", "b.png"] and sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "b.png"]


def test_partials_of_dead_runs_go_those_of_live_runs_stay(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    final = tmp_path / "x.blend"
    dead = [temporary_name(final, proc.pid), tmp_path / f".x.part{proc.pid}.blend@", tmp_path / f".x.part{proc.pid}.blend1"]
    live = temporary_name(final, os.getpid())
    other = tmp_path / f".y.part{proc.pid}.blend"
    for p in dead + [live, other]:
        p.write_bytes(b"partial")
    removed = remove_stale_partials(final)
    assert sorted(p.name for p in removed) == sorted(p.name for p in dead)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name])


@contextlib.contextmanager
def sigterm_recorded():
    """SIGTERM recorded in the yielded list while the block runs."""
    got: list[str] = []
    previous = signal.signal(signal.SIGTERM, lambda *a: got.append("term"))
    try:
        yield got
    finally:
        signal.signal(signal.SIGTERM, previous)


def delivered(got: list[str]) -> list[str]:
    """``got`` once the handler has run: a process-directed signal may have gone to
    another thread, whose C-level handler runs asynchronously (it must arrive, once)."""
    deadline = time.monotonic() + 5.0
    while not got and time.monotonic() < deadline:
        time.sleep(0.01)
    return got


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="POSIX signal masks")
def test_signals_held_are_delivered_after_the_block():
    with sigterm_recorded() as got:
        with held():
            os.kill(os.getpid(), signal.SIGTERM)
            np.zeros(10).sum()  # Python code runs; the handler must not
            assert got == []
        assert delivered(got) == ["term"]


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="POSIX signal masks")
def test_signals_held_without_delivery_are_dropped():
    with sigterm_recorded() as got:
        with held(deliver=False) as arrived:
            os.kill(os.getpid(), signal.SIGTERM)
            np.zeros(10).sum()
        assert signal.SIGTERM in arrived  # it came, and was taken out of the queue
        time.sleep(0.2)  # nothing left for another thread's handler either
        assert got == []
        with held():  # the next block is not affected: its signal is delivered
            os.kill(os.getpid(), signal.SIGTERM)
        assert delivered(got) == ["term"]


#: many dropped signals while another thread, started before the blocks and not blocking
#: them, may take each one (the process on one CPU, so that thread takes its turn late)
DROPPED_WITH_ANOTHER_THREAD = """
import os, signal, sys, threading
from tetraquads.core.signals import held
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
threading.Thread(target=threading.Event().wait, daemon=True).start()
arrived = 0
for _ in range(200):
    with held(deliver=False) as got:
        os.kill(os.getpid(), signal.SIGTERM)
    arrived += signal.SIGTERM in got
print("dropped", arrived)
"""


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="POSIX signal masks")
def test_signals_dropped_while_another_thread_may_take_them_never_hang():
    """A signal sent to the process stays pending for every thread until one that does not
    block it takes it: dropping must not wait for it, and no handler may run late."""
    proc = subprocess.run([sys.executable, "-c", DROPPED_WITH_ANOTHER_THREAD], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["dropped", "200"], proc.stdout
    assert proc.stderr == ""
