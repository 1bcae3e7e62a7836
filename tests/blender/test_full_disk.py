"""A full disk, for real: a small tmpfs is mounted (the tests run as root, as CI does)
and filled to a few KiB, and every output kind is written into it — ``build
--tetraquad/--mesh/--blend/--image``, ``render --image/--depth``, ``demo``, and the
*Render Screenshot*, *Export TetraQuad* and *Export Surface* operators.  Each must fail
with exit status 2 (or CANCELLED) and one line saying "no space left", leave no file in
the full folder nor in the other output folder (all outputs or none), and leave an older
file at the destination as it was.

Without the privilege to mount (a developer's machine as a normal user) the tests skip;
under CI (``CI`` set) they fail instead, since CI runs as root.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import bpy
import numpy as np
import pytest
import trimesh

from tetraquads import storage
from tetraquads.core import quadric
from tetraquads.core.io import save_npz
from tetraquads.core.tetraquad import constant_tetraquad

FAST = ["--samples", "3000", "--resolution", "0.12", "--seed", "1"]
#: free space left in the full file system (a PNG or .blend header fits, no output does)
FREE = 8 * 1024
OLD = b"an older file that a failed write must leave alone\n"


@pytest.fixture(scope="module")
def small_fs(tmp_path_factory):
    """A 4 MiB tmpfs mounted for this module (unmounted after)."""
    root = tmp_path_factory.mktemp("small_fs")
    problem = None
    if not hasattr(os, "geteuid") or shutil.which("mount") is None:
        problem = "no mount command on this system"
    else:
        proc = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=4m,mode=1777", "tetraquads-full-disk", str(root)],
            capture_output=True, text=True,
        )
        if proc.returncode != 0:
            problem = f"cannot mount a tmpfs: {(proc.stderr or proc.stdout).strip()}"
    if problem:
        if os.environ.get("CI"):
            pytest.fail(f"the full-disk tests must run in CI (as root): {problem}")
        pytest.skip(problem)
    try:
        yield root
    finally:
        subprocess.run(["umount", "-l", str(root)], capture_output=True)


def fill(folder: Path, free: int = FREE) -> None:
    """Fill ``folder``'s file system until ``free`` bytes are left."""
    filler = folder / "filler.bin"
    with open(filler, "ab") as fh:
        while True:
            left = shutil.disk_usage(folder).free
            if left <= free:
                break
            try:
                fh.write(b"\0" * min(left - free, 1 << 20))
                fh.flush()
            except OSError:
                break
    assert shutil.disk_usage(folder).free <= free


@pytest.fixture
def full(small_fs):
    """A folder on the small file system, filled up, with an older ``old.*`` file per
    output kind; yields (folder, {name: bytes}) of what must stay."""
    folder = small_fs / "full"
    folder.mkdir()
    old = {}
    for ext in ("npz", "ply", "obj", "blend", "png"):
        (folder / f"old.{ext}").write_bytes(OLD)
        old[f"old.{ext}"] = OLD
    fill(folder)
    yield folder, old
    shutil.rmtree(folder)


def contents(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.name != "filler.bin"}


def assert_no_space(result: dict) -> None:
    assert result["status"] == 2, result
    assert "Traceback" not in result["stderr"], result["stderr"]
    lines = [ln for ln in result["stderr"].splitlines() if ln.strip() and not ln.startswith(("[tetraquads]", "EGL"))]
    assert len(lines) == 1, result["stderr"]
    assert "no space left" in lines[0].lower(), lines[0]


def test_every_command_line_output_on_a_full_disk(full, tmp_path, batch_many):
    folder, old = full
    mesh = tmp_path / "ball.obj"
    trimesh.creation.icosphere(subdivisions=2, radius=0.7).export(mesh)
    sphere = tmp_path / "sphere.npz"
    save_npz(sphere, constant_tetraquad(quadric.sphere((0, 0, 0), 0.7), (-1, -1, -1), (1, 1, 1), 4, 0.0))
    ok = tmp_path / "ok"
    ok.mkdir()
    cases = [
        ["build", mesh, "--tetraquad", folder / "old.npz", *FAST],
        ["build", mesh, "--tetraquad", ok / "b.npz", "--mesh", folder / "old.ply", *FAST],
        ["build", mesh, "--tetraquad", ok / "d.npz", "--blend", folder / "old.blend", *FAST],
        ["build", mesh, "--tetraquad", ok / "e.npz", "--image", folder / "old.png", *FAST],
        ["render", sphere, "--image", folder / "old.png", "--resolution", "640", "480"],
        ["render", sphere, "--image", ok / "f.png", "--depth", folder / "old.npz", "--resolution", "640", "480"],
        ["demo", folder / "demo"],
    ]
    results = batch_many(cases, cwd=tmp_path)
    for result in results:
        assert_no_space(result)
    assert contents(folder) == old  # nothing new, the older files untouched
    assert list(ok.iterdir()) == []  # all outputs or none
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ball.obj", "ok", "sphere.npz"]


# ---------------------------------------------------------------------------------------
# operators


def _ball():
    # 6,000 tets: every file it makes is larger than the space left
    tq = constant_tetraquad(quadric.sphere((0, 0, 0), 0.5), (-1, -1, -1), (1, 1, 1), 10, 0.0)
    obj = storage.create_tetraquad_object(bpy.context, tq, "Ball")
    bpy.context.view_layer.objects.active = obj
    return obj


@pytest.mark.parametrize(
    "operator, name",
    [
        ("export_npz", "old.npz"),
        ("export_mesh", "old.ply"),
        ("export_mesh", "old.obj"),
        ("render_screenshot", "old.png"),
    ],
)
def test_operators_on_a_full_disk(full, operator, name, request):
    if operator == "render_screenshot":
        request.getfixturevalue("gpu_ready")
    folder, old = full
    _ball()
    objects = sorted(o.name for o in bpy.data.objects)
    kwargs = {"filepath": str(folder / name)}
    if operator == "render_screenshot":
        kwargs.update(width=640, height=480)
    with pytest.raises(RuntimeError) as info:
        getattr(bpy.ops.tetraquad, operator)(**kwargs)
    message = str(info.value).strip()
    assert message.startswith("Error: ") and "\n" not in message, message
    assert "no space left" in message.lower(), message
    assert contents(folder) == old
    assert sorted(o.name for o in bpy.data.objects) == objects
    assert not [img for img in bpy.data.images if img.name.startswith("tetraquad_screenshot")]


def test_the_same_outputs_succeed_with_space(small_fs, tmp_path, batch_many):
    """The failures above are the disk's: with room, the same commands write the files."""
    folder = small_fs / "room"
    folder.mkdir()
    try:
        mesh = tmp_path / "ball.obj"
        trimesh.creation.icosphere(subdivisions=2, radius=0.7).export(mesh)
        (result,) = batch_many(
            [["build", mesh, "--tetraquad", folder / "a.npz", "--mesh", folder / "a.ply", "--blend", folder / "a.blend", *FAST]],
            cwd=tmp_path,
        )
        assert result["status"] == 0, result["stderr"]
        assert sorted(p.name for p in folder.iterdir()) == ["a.blend", "a.npz", "a.ply"]
        with bpy.data.libraries.load(str(folder / "a.blend")) as (source, _target):
            assert "ball_TetraQuad" in list(source.objects)
        assert np.load(folder / "a.npz")["tets"].shape[1] == 4
    finally:
        shutil.rmtree(folder)
