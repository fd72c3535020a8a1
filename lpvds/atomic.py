"""Files written atomically: the whole file appears under its name, or nothing does.

Every product file (models, layouts, data sets, pictures, tables, certificates) is written to a
temporary file in the same folder and renamed over its name (``os.replace``: atomic on POSIX), so a
reader never sees half a file and a failed or stopped write leaves the old file as it was. Where the
writer takes a file object (:func:`atomic_file`, :func:`write_atomic`), the temporary file is an
unnamed one (Linux's O_TMPFILE) that only gets a name once it is complete: a process killed while it
writes (SIGKILL, a power cut) leaves nothing behind. A named temporary (:func:`atomic_path`, for writers
that need a path, or where O_TMPFILE is missing) that a killed process left is removed by the next
write of the same file. New files get the mode ``open()`` gives (0o666 less the user's umask), unless
a mode is asked for.
"""

from __future__ import annotations

import itertools
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

_serial = itertools.count()


def temporary_beside(path: str | os.PathLike) -> Path:
    """A fresh hidden name in ``path``'s folder that keeps its suffix (np.savez, savefig and
    Rerun's file sink choose their format by it): ``DIR/.STEM.PID.N.tmpSUFFIX``."""
    path = Path(path)
    return path.with_name(f".{path.stem}.{os.getpid()}.{next(_serial)}.tmp{path.suffix}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # someone else's process
        return True
    return True


def remove_stale(path: str | os.PathLike) -> list[Path]:
    """Remove the temporaries of ``path`` (:func:`temporary_beside`) whose writing process is gone
    (killed mid-write); returns those removed. Another live process's temporary is left alone."""
    path = Path(path)
    pattern = re.compile(rf"^\.{re.escape(path.stem)}\.(\d+)\.\d+\.tmp{re.escape(path.suffix)}$")
    removed = []
    try:
        siblings = list(path.parent.iterdir())
    except OSError:
        return removed
    for p in siblings:
        m = pattern.match(p.name)
        if m and int(m.group(1)) != os.getpid() and not _alive(int(m.group(1))):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """``with atomic_path(p) as tmp: write tmp``: tmp is renamed over ``p`` when the block ends
    without error and removed when it raises (also on KeyboardInterrupt)."""
    path = Path(path)
    remove_stale(path)
    tmp = temporary_beside(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _unnamed(folder: Path, mode: int) -> int | None:
    """A descriptor of an unnamed file in ``folder`` (O_TMPFILE), or None where the system has none."""
    flag = getattr(os, "O_TMPFILE", None)
    if flag is None:
        return None
    try:
        return os.open(folder, flag | os.O_WRONLY, mode)
    except OSError:   # a file system without O_TMPFILE support (EOPNOTSUPP, EISDIR on old kernels)
        return None


def _link_unnamed(fd: int, name: Path) -> None:
    """Give the unnamed file ``fd`` the name ``name``: linkat(2) following /proc/self/fd/FD (os.link takes
    linkat, not link(2), only when given a directory descriptor; an absolute source ignores it)."""
    root = os.open("/", os.O_RDONLY)
    try:
        os.link(f"/proc/self/fd/{fd}", name, src_dir_fd=root, follow_symlinks=True)
    finally:
        os.close(root)


@contextmanager
def atomic_file(path: str | os.PathLike, *, mode: int | None = None) -> Iterator[BinaryIO]:
    """``with atomic_file(p) as fh: fh.write(...)``: the bytes written appear as ``p`` when the block ends
    without error (flushed and fsynced first), and nowhere otherwise, even if the process is killed.
    mode: the file's permission bits (e.g. 0o600 for a private key); default: a new file's under the umask."""
    path = Path(path)
    bits = 0o666 if mode is None else mode
    fd = _unnamed(path.parent if str(path.parent) else Path("."), bits)
    if fd is None:   # no unnamed files here: a named temporary, renamed
        with atomic_path(path) as tmp:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, bits)
            with os.fdopen(fd, "wb") as fh:
                yield fh
                fh.flush()
                os.fsync(fh.fileno())
            if mode is not None:
                os.chmod(tmp, mode)   # whatever the umask
        return
    remove_stale(path)
    with os.fdopen(fd, "wb") as fh:
        yield fh
        fh.flush()
        if mode is not None:   # whatever the umask
            os.fchmod(fh.fileno(), mode)
        os.fsync(fh.fileno())
        tmp = temporary_beside(path)   # linked under a name only once complete, then renamed over path
        _link_unnamed(fh.fileno(), tmp)
        try:
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


def write_atomic(path: str | os.PathLike, data: str | bytes, *, mode: int | None = None) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically and durably (fsync before the rename).
    mode: the file's permission bits, set from its creation on (e.g. 0o600 for a private key);
    default: those of a new file under the umask. Returns ``path``."""
    with atomic_file(path, mode=mode) as fh:
        fh.write(data.encode() if isinstance(data, str) else bytes(data))
    return Path(path)
