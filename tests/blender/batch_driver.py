"""Run many ``batch.py`` command lines in one Python process (bpy, numpy and trimesh
imported once), for the tests that try dozens of inputs on the command line.

    python batch_driver.py REPO_ROOT < cases.json > results.jsonl

stdin: a JSON list of argument lists (what follows ``python batch.py``).  For each, the
command runs through ``batch.main`` exactly as ``__main__`` does, with file descriptors
1 and 2 captured (so C-level output counts too), and one JSON line is printed on the
real stdout: ``{"argv", "status", "stdout", "stderr"}``; ``status`` is what the process
would exit with (main's return value, or SystemExit's code for argparse).  An exception
escaping ``main`` is printed as a traceback into the case's stderr with status 1, as
Python itself would.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import tempfile
import traceback


def _load_batch(root: str):
    spec = importlib.util.spec_from_file_location("batch_under_test", os.path.join(root, "batch.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(batch, argv: list[str]) -> dict:
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
        try:
            try:
                status = batch.main(list(argv))
            except SystemExit as exc:
                status = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except BaseException:  # what the interpreter would print and exit 1 with
                traceback.print_exc()
                status = 1
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
        out.seek(0)
        err.seek(0)
        return {
            "argv": list(argv),
            "status": status,
            "stdout": out.read().decode("utf-8", "replace"),
            "stderr": err.read().decode("utf-8", "replace"),
        }


def main(batch) -> int:
    cases = json.load(sys.stdin)
    real_stdout = os.fdopen(os.dup(1), "w")
    for argv in cases:
        real_stdout.write(json.dumps(_run(batch, argv)) + "\n")
        real_stdout.flush()
    return 0


if __name__ == "__main__":
    # batch.py's own way out of a process that imported bpy (some bpy wheels crash or
    # hang in their static destructors at exit).
    batch = _load_batch(sys.argv[1])
    batch.exit_program(main(batch))
