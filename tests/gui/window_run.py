"""A real Blender window under Xvfb, end to end (standard library only; run by
scripts/window_test.sh inside a Debian root).

    python3 window_run.py --blender blender --zip ZIP --npz DEMO.npz --repo REPO --out DIR [--builds N]

1. Installs the zip as a user does, ``blender --command extension install-file -r
   user_default -e ZIP``, into a fresh user folder, and checks the result (no ERROR
   line, the package on disk), not only the exit status.
2. Saves preferences without the splash screen and without viewport anti-aliasing.
3. The command line inside this Blender: ``blender -b -P batch.py -- demo`` (GPU work)
   must exit 0, ``-- info`` on a missing file must exit 2; ``-- build`` of a UV sphere
   (the baseline of the panel's build) is handed to the driver, which times it between
   its own builds.
4. Starts Xvfb, runs Blender with tests/gui/window_driver.py in a real window (exit
   status 0 required), ends Xvfb on every way out.
5. Writes DIR/window-run.json: the checks, the driver's results, the batch timings.
Exits 1 when a check failed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def arguments() -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--blender", default="blender")
    ap.add_argument("--zip", required=True, type=Path)
    ap.add_argument("--npz", required=True, type=Path)
    ap.add_argument("--repo", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--builds", type=int, default=3)
    ap.add_argument("--display", default=":77")
    return ap.parse_args()


ARGS = arguments()
ARGS.out.mkdir(parents=True, exist_ok=True)
REPORT: dict = {"checks": {}}
PROCS: list[subprocess.Popen] = []


def log(message: str) -> None:
    print(f"[window_run] {message}", flush=True)


def check(name: str, ok: bool, detail: str = "") -> bool:
    REPORT["checks"][name] = {"ok": bool(ok), "detail": detail}
    log(f"{'ok  ' if ok else 'FAIL'} {name} {detail}")
    return ok


def run(cmd: list[str], env: dict, timeout: float, log_name: str) -> tuple[int, str, float]:
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
        code, text = proc.returncode, proc.stdout + proc.stderr
    except subprocess.TimeoutExpired as exc:
        code, text = 124, f"{exc.stdout or ''}{exc.stderr or ''}\ntimed out after {timeout} s"
    seconds = time.perf_counter() - t0
    (ARGS.out / f"{log_name}.log").write_text(text if isinstance(text, str) else text.decode("utf-8", "replace"))
    return code, text, seconds


def blender_env(user: Path, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BLENDER_")}
    env.update(BLENDER_USER_RESOURCES=str(user), LIBGL_ALWAYS_SOFTWARE="1", **extra)
    return env


def end_all() -> None:
    for proc in reversed(PROCS):
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


def main() -> int:
    blender = shutil.which(ARGS.blender) or ARGS.blender
    code, text, _ = run([blender, "--version"], dict(os.environ), 120, "version")
    REPORT["blender_version"] = text.splitlines()[0] if text else ""
    work = Path(tempfile.mkdtemp(prefix="tq-window-"))
    user = work / "user"
    env = blender_env(user)

    # 1. install as a user
    code, text, _ = run([blender, "--command", "extension", "install-file", "-r", "user_default", "-e", str(ARGS.zip)],
                        env, 600, "install")
    installed = user / "extensions" / "user_default" / "tetraquads" / "blender_manifest.toml"
    errors = [ln for ln in text.splitlines()
              if ln.lstrip().startswith(("ERROR", "Error:", "Exception in module register"))
              or "expected to be installed but not found" in ln]
    ok = check("install", code == 0 and not errors and installed.is_file(),
               f"exit {code}; {errors[0] if errors else 'no ERROR line'}; package {'on disk' if installed.is_file() else 'missing'}")
    if not ok:
        return finish(1)
    site = sorted((user / "extensions" / ".local").glob("lib/python3*/site-packages"))
    check("wheels installed", bool(site) and all(any(p.glob(f"{m}*")) for p in site for m in ("scipy", "trimesh")),
          str(site[0]) if site else "no .local site-packages")

    # 2. preferences: no splash, no viewport anti-aliasing (the screenshot is compared
    # pixel for pixel with the CPU reference)
    prefs = ("import bpy; p = bpy.context.preferences; p.view.show_splash = False; "
             "p.system.viewport_aa = 'OFF'; p.use_preferences_save = False; bpy.ops.wm.save_userpref()")
    code, text, _ = run([blender, "-b", "--python-expr", prefs], env, 300, "prefs")
    check("preferences saved", code == 0, f"exit {code}")

    # 3. the command line inside this Blender, with the zip's wheels (PYTHONPATH, which
    # Blender reads only with --python-use-system-env) and no extension enabled
    batch_user = work / "batch-user"
    batch_env = blender_env(batch_user, PYTHONPATH=os.pathsep.join(map(str, site)))
    batch = str(ARGS.repo / "batch.py")
    demo = work / "demo"
    code, text, seconds = run([blender, "-b", "--python-use-system-env", "-P", batch, "--", "demo", str(demo)], batch_env, 900, "batch-demo")
    check("batch demo exits 0", code == 0 and (demo / "demo.png").is_file(), f"exit {code}, {seconds:.1f} s")
    code, text, _ = run([blender, "-b", "--python-use-system-env", "-P", batch, "--", "info", str(work / "missing.npz")], batch_env, 300, "batch-info")
    lines = [ln for ln in text.splitlines() if "error" in ln.lower() and not ln.startswith("EGL")]
    check("batch failure exits 2", code == 2 and len(lines) >= 1, f"exit {code}; {lines[-1] if lines else ''}")
    sphere = work / "uv_sphere.obj"
    make = ("import bpy; bpy.ops.wm.read_homefile(use_empty=True); "
            "bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0); "
            f"bpy.ops.wm.obj_export(filepath={str(sphere)!r}, export_selected_objects=True, forward_axis='Y', up_axis='Z', "
            "export_materials=False, export_uv=False)")
    code, text, _ = run([blender, "-b", "--factory-startup", "--python-expr", make], batch_env, 300, "sphere")
    check("uv sphere exported", code == 0 and sphere.is_file(), f"exit {code}")
    # the baseline of the panel's build, run by the window driver between its builds so
    # both see the same machine load
    batch_spec = ARGS.out / "batch-build.json"
    batch_spec.write_text(json.dumps({
        "cmd": [blender, "-b", "--python-use-system-env", "-P", batch, "--", "build", str(sphere), "--tetraquad", "{out}"],
        "env": batch_env,
    }))

    # 4. the real window
    display = ARGS.display
    socket = Path("/tmp/.X11-unix") / f"X{display.lstrip(':')}"
    xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=open(ARGS.out / "xvfb.log", "w"))
    PROCS.append(xvfb)
    for _ in range(100):
        if socket.exists():
            break
        time.sleep(0.1)
    if not check("Xvfb started", socket.exists() and xvfb.poll() is None, display):
        return finish(1)
    gui_env = blender_env(user, DISPLAY=display)
    cmd = [blender, "--python", str(HERE / "window_driver.py"), "--", "--out", str(ARGS.out),
           "--npz", str(ARGS.npz), "--builds", str(ARGS.builds), "--batch", str(batch_spec)]
    t0 = time.perf_counter()
    with open(ARGS.out / "blender-window.log", "w") as fh:
        gui = subprocess.Popen(cmd, env=gui_env, stdout=fh, stderr=subprocess.STDOUT)
        PROCS.append(gui)
        try:
            code = gui.wait(timeout=1800)
        except subprocess.TimeoutExpired:
            gui.kill()
            code = 124
    REPORT["window_seconds"] = time.perf_counter() - t0
    check("window Blender exits 0", code == 0, f"exit {code}")
    driver = ARGS.out / "driver.json"
    if driver.is_file():
        REPORT["driver"] = json.loads(driver.read_text())
        d = REPORT["driver"]
        check("window steps", bool(d.get("ok")), "; ".join(d.get("errors", [])))
        check("extension enabled in the window", bool(d.get("addon_enabled")), str(d.get("addon_file")))
        check("batch builds", bool(d.get("batch_builds")) and all(b["exit"] == 0 for b in d["batch_builds"]), "")
    else:
        check("window steps", False, "no driver.json")
    shutil.rmtree(work, ignore_errors=True)
    return finish(0 if all(c["ok"] for c in REPORT["checks"].values()) else 1)


def finish(status: int) -> int:
    end_all()
    REPORT["ok"] = status == 0
    (ARGS.out / "window-run.json").write_text(json.dumps(REPORT, indent=1))
    return status


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: (end_all(), sys.exit(143)))
    try:
        sys.exit(main())
    finally:
        end_all()
