"""Output files that are complete or absent: written under a temporary name beside their
destination, verified, flushed to disk and moved into place together.

* :class:`StagedOutputs` — a set of outputs of one command.  :meth:`~StagedOutputs.stage`
  checks a destination (extension, folder, not an input, not a folder) and returns the
  temporary path to write, ``.NAME.part<PID>.EXT`` beside it, after removing the
  partial files that a killed run (SIGKILL, power loss) left for the same destination;
  :meth:`~StagedOutputs.writing` turns the operating system's errors of a write into one
  line (``no space left on device``, a folder that disappeared...); :meth:`~StagedOutputs.commit`
  fsyncs every file and renames them onto their destinations with SIGINT/SIGTERM held
  back (``core.signals``), so an interrupt never leaves half of them; :meth:`~StagedOutputs.discard`
  removes every temporary file.
* :func:`atomic_output` — the same for one file.
* :func:`verify_png` — a PNG read back chunk by chunk (CRCs, IEND, the inflated image
  size), since Blender's ``Image.save`` does not report a short write.
* :func:`write_failure` — the one-line message of a failed write.

A full disk shows either as ``OSError(ENOSPC)`` from ``write``/``close``/``fsync`` or,
for writers that hide it (Blender), as a file that does not read back; both become
"no space left on device" when the folder has no free space left.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import struct
import sys
import zlib
from pathlib import Path
from typing import Callable, Iterable, Iterator

from .errors import TetraQuadError
from .signals import held

#: Below this many free bytes a folder counts as full when a written file does not read back.
FULL_DISK_BYTES = 1 << 20
_ERRNO_TEXT = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded (no space left for this user)",
    errno.ENOENT: "its folder no longer exists",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "read-only file system",
    errno.EISDIR: "it is a folder",
    errno.EFBIG: "file too large for this file system",
}


class OutputError(TetraQuadError):
    """An output file could not be written (full disk, vanished folder...)."""


def write_failure(path: str | os.PathLike, exc: BaseException, what: str = "") -> OutputError:
    """One line naming the file and the reason of a failed write."""
    name = Path(path).name
    code = getattr(exc, "errno", None)
    reason = _ERRNO_TEXT.get(code) if code is not None else None
    if reason is None:
        text = getattr(exc, "strerror", None) or str(exc).strip().splitlines()[0:1]
        reason = text if isinstance(text, str) else (text[0] if text else type(exc).__name__)
        if "no space left" in reason.lower():
            reason = "no space left on device"
    label = f"{what} file {name}" if what else name
    return OutputError(f"cannot write {label}: {reason}")


def check_written(path: str | os.PathLike, problem: str | None) -> None:
    """Raise OSError for a written file that does not read back (``problem``: why):
    ENOSPC when its folder is full (the writer hid a short write), else EIO."""
    if problem:
        raise writer_failure(path, problem)


def writer_failure(path: str | os.PathLike, detail: str) -> OSError:
    """The OSError of a writer that failed at ``path`` without saying why in errno terms
    (Blender's savers raise RuntimeError, "Failed to write blendfile" on a full disk from
    5.1 on): ENOSPC when its folder is full, else EIO with ``detail``."""
    if folder_is_full(Path(path).parent):
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    return OSError(errno.EIO, detail)


def folder_is_full(folder: str | os.PathLike) -> bool:
    """Whether the file system holding ``folder`` has (almost) no free space left."""
    try:
        return shutil.disk_usage(folder).free < FULL_DISK_BYTES
    except OSError:
        return False


# ---------------------------------------------------------------------------------------
# temporary names and the partial files of killed runs

_PART = ".part"


def temporary_name(path: Path, pid: int | None = None) -> Path:
    """``.NAME.part<PID>.EXT`` beside ``path`` (the extension kept: writers pick the
    format from it)."""
    return path.with_name(f".{path.stem}{_PART}{os.getpid() if pid is None else pid}{path.suffix}")


def _partial_pattern(path: Path) -> re.Pattern[str]:
    # the writer's own scratch names beside it: Blender's ``@`` and ``1`` (backup),
    # save_npz's ``.part`` — anything that starts with the temporary name
    return re.compile(re.escape(f".{path.stem}{_PART}") + r"(\d+)" + re.escape(path.suffix) + r"(?:.*)$", re.DOTALL)


def process_alive(pid: int) -> bool:
    """Whether a process with this id runs (the caller's own counts as alive)."""
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    if sys.platform == "win32":  # os.kill(pid, 0) would terminate it there
        import ctypes

        kernel32 = ctypes.windll.kernel32  # type: ignore[attr-defined]
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return False
        code = ctypes.c_ulong()
        kernel32.GetExitCodeProcess(handle, ctypes.byref(code))
        kernel32.CloseHandle(handle)
        return code.value == 259  # STILL_ACTIVE
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(path: Path) -> list[Path]:
    """Remove the partial files that runs no longer alive left for ``path``; returns them."""
    pattern = _partial_pattern(path)
    removed = []
    try:
        names = os.listdir(path.parent)
    except OSError:
        return removed
    for name in names:
        match = pattern.match(name)
        if match is None or process_alive(int(match.group(1))):
            continue
        stale = path.parent / name
        try:
            if stale.is_file() or stale.is_symlink():
                stale.unlink()
                removed.append(stale)
        except OSError:
            pass
    return removed


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    if sys.platform == "win32":
        return
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _same_file(a: Path, b: Path) -> bool:
    if a == b:
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


# ---------------------------------------------------------------------------------------
# the staged set


class StagedOutputs:
    """The outputs of one command; nothing reaches a destination before :meth:`commit`.

    ``inputs``: files the command reads; staging one of them as an output is refused.
    ``error``: the exception class of the one-line refusals (an OutputError subclass).
    """

    def __init__(self, inputs: Iterable[str | os.PathLike | None] = (), error: type[TetraQuadError] = OutputError) -> None:
        self._inputs = [Path(p).expanduser().absolute() for p in inputs if p]
        self._error = error
        self._staged: list[tuple[Path, Path, str]] = []

    # -- staging --------------------------------------------------------------------
    def stage(self, path: str | os.PathLike, suffixes: tuple[str, ...] = (), what: str = "output") -> Path:
        """Check ``path`` and return the temporary path to write it to."""
        raw = os.fspath(path)
        if not raw:
            raise self._error(f"no {what} file name given")
        if raw.endswith(("/", os.sep)):
            raise self._error(f"{what} path {raw} is a folder, not a file name")
        path = Path(raw).expanduser().absolute()
        if suffixes and path.suffix.lower() not in suffixes:
            raise self._error(f"{what} file {path.name} must end in {' or '.join(suffixes)}")
        if path.is_dir():
            raise self._error(f"{what} path {path} is a folder, not a file")
        if path.exists() and not path.is_file():
            raise self._error(f"{what} path {path} is not a regular file")
        parent = path.parent
        if not parent.is_dir():
            raise self._error(f"cannot write {what} file {path}: folder {parent} does not exist")
        if not os.access(parent, os.W_OK):
            raise self._error(f"cannot write {what} file {path}: folder {parent} is not writable")
        for source in self._inputs:
            if _same_file(source, path):
                raise self._error(f"{what} file {path.name} is also an input: refusing to overwrite it")
        if any(_same_file(final, path) for final, _tmp, _what in self._staged):
            raise self._error(f"{path.name} is given for two outputs")
        remove_stale_partials(path)
        tmp = temporary_name(path)
        self._staged.append((path, tmp, what))
        return tmp

    def _entry(self, tmp: Path) -> tuple[Path, Path, str]:
        for entry in self._staged:
            if entry[1] == Path(tmp):
                return entry
        raise KeyError(tmp)

    @contextlib.contextmanager
    def writing(self, tmp: str | os.PathLike) -> Iterator[Path]:
        """Around a write of staged file ``tmp``: an OSError becomes one line naming the
        destination (and what is staged but not written stays for :meth:`discard`)."""
        final, tmp, what = self._entry(Path(tmp))
        try:
            yield tmp
        except MemoryError:
            raise self._error(f"cannot write {what} file {final.name}: out of memory") from None
        except OSError as exc:
            raise self._as_error(write_failure(final, exc, what)) from None

    def _as_error(self, exc: OutputError) -> TetraQuadError:
        return exc if isinstance(exc, self._error) else self._error(str(exc))

    def unreadable(self, tmp: str | os.PathLike, detail: str) -> TetraQuadError:
        """The error for a staged file that was written but does not read back: a full
        disk when its folder has no space left, else ``detail``."""
        final, tmp, what = self._entry(Path(tmp))
        if folder_is_full(final.parent):
            return self._error(f"cannot write {what} file {final.name}: no space left on device")
        return self._error(f"cannot write {what} file {final.name}: {detail}")

    # -- the end --------------------------------------------------------------------
    def commit(self) -> list[Path]:
        """Flush every staged file to disk and move them onto their destinations."""
        with held():
            try:
                for final, tmp, what in self._staged:
                    if not tmp.is_file():
                        raise self._error(f"cannot write {what} file {final.name}: it was not written")
                    if tmp.stat().st_size == 0:
                        raise self.unreadable(tmp, "the file came out empty")
                    try:
                        _fsync_file(tmp)
                    except OSError as exc:
                        raise self._as_error(write_failure(final, exc, what)) from None
                for final, tmp, what in self._staged:
                    try:
                        os.replace(tmp, final)
                    except OSError as exc:
                        raise self._as_error(write_failure(final, exc, what)) from None
                for folder in {final.parent for final, _tmp, _what in self._staged}:
                    _fsync_folder(folder)
            except BaseException:
                self._remove_temporaries()
                raise
            done = [final for final, _tmp, _what in self._staged]
            self._staged = []
        return done

    def discard(self) -> None:
        """Remove every temporary file (and the writers' scratch files beside them)."""
        with held():
            self._remove_temporaries()

    def _remove_temporaries(self) -> None:
        for final, _tmp, _what in self._staged:
            pattern = _partial_pattern(final)
            try:
                names = os.listdir(final.parent)
            except OSError:
                continue
            for name in names:
                match = pattern.match(name)
                if match is not None and int(match.group(1)) == os.getpid():
                    try:
                        (final.parent / name).unlink()
                    except OSError:
                        pass
        self._staged = []

    def __enter__(self) -> "StagedOutputs":
        return self

    def __exit__(self, kind, value, tb) -> None:
        if self._staged:
            self.discard()


def atomic_output(
    path: str | os.PathLike, write: Callable[[Path], None], what: str = "output",
    suffixes: tuple[str, ...] = (), inputs: Iterable[str | os.PathLike | None] = (),
    verify: Callable[[Path], str | None] | None = None,
) -> Path:
    """Write one file through :class:`StagedOutputs`: ``write(tmp)``, then ``verify(tmp)``
    (a reason string when the file is bad, None when good), then commit.  Returns the
    destination; raises OutputError (one line) and leaves nothing on failure."""
    with StagedOutputs(inputs) as outputs:
        tmp = outputs.stage(path, suffixes, what)
        with outputs.writing(tmp):
            write(tmp)
        if verify is not None:
            problem = verify(tmp)
            if problem:
                raise outputs.unreadable(tmp, problem)
        return outputs.commit()[0]


# ---------------------------------------------------------------------------------------
# PNG read-back

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


def verify_png(path: str | os.PathLike, width: int | None = None, height: int | None = None) -> str | None:
    """Why the PNG at ``path`` is not a complete image (None when it is): signature,
    every chunk's length and CRC, IHDR first (with the expected size when given), IDAT
    inflating to exactly the image's bytes, IEND last."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        return f"cannot read it back ({exc.strerror or exc})"
    if not data.startswith(_PNG_SIGNATURE):
        return "not a PNG file" if data else "the file came out empty"
    pos, header, idat, ended = len(_PNG_SIGNATURE), None, [], False
    while pos < len(data):
        if pos + 12 > len(data):
            return "truncated PNG (a chunk is cut short)"
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 12 + length
        if end > len(data):
            return "truncated PNG (a chunk is cut short)"
        body = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : end])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            return f"damaged PNG (bad CRC in chunk {kind.decode('latin-1')})"
        if header is None and kind != b"IHDR":
            return "damaged PNG (no IHDR chunk first)"
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body[:13]) if length == 13 else None
            if header is None:
                return "damaged PNG (bad IHDR chunk)"
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            ended = True
            break
        pos = end
    if header is None:
        return "damaged PNG (no IHDR chunk)"
    if not ended:
        return "truncated PNG (no IEND chunk)"
    w, h, depth, colour, _compression, _filter, interlace = header
    if (width is not None and w != width) or (height is not None and h != height):
        return f"the PNG is {w}x{h}, expected {width}x{height}"
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as exc:
        return f"damaged PNG image data ({exc})"
    channels = _PNG_CHANNELS.get(colour)
    if channels is not None and interlace == 0:
        expected = h * (1 + (w * channels * depth + 7) // 8)
        if len(raw) != expected:
            return f"damaged PNG image data ({len(raw)} bytes, expected {expected})"
    return None
