"""lpvds.atomic: the whole file or nothing, under the user's umask or an asked-for mode."""

import os
import stat

import numpy as np
import pytest

from lpvds.atomic import atomic_path, temporary_beside, write_atomic
from lpvds.procs import new_file_mode


def test_write_atomic_replaces_the_file_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "a.json"
    write_atomic(p, "old")
    write_atomic(p, b"new")
    assert p.read_text() == "new" and os.listdir(tmp_path) == ["a.json"]
    assert stat.S_IMODE(p.stat().st_mode) == new_file_mode()


def test_a_private_file_is_private_from_its_creation(tmp_path):
    p = write_atomic(tmp_path / "key.pem", "secret", mode=0o600)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600


def test_a_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "m.npz"
    write_atomic(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, x=np.arange(3))
            raise RuntimeError("stopped half way")
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["m.npz"]


def test_the_temporary_keeps_the_suffix_and_is_fresh(tmp_path):
    a, b = temporary_beside(tmp_path / "plot.png"), temporary_beside(tmp_path / "plot.png")
    assert a.suffix == ".png" and a.parent == tmp_path and a.name.startswith(".") and a != b


def test_a_file_object_write_killed_half_way_leaves_nothing(tmp_path):
    # the writer is SIGKILLed while it holds half a model: no name in the folder ever pointed at it
    import signal
    import subprocess
    import sys
    code = ("import sys; from lpvds.atomic import atomic_file\n"
            "with atomic_file(sys.argv[1]) as fh:\n"
            "    fh.write(b'half a model'); fh.flush(); print('writing', flush=True); sys.stdin.read()\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "m.npz")], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert os.listdir(tmp_path) == []


def test_a_killed_writers_named_temporary_goes_with_the_next_write(tmp_path):
    # atomic_path's named temporary (writers that need a path): one a dead process left is swept
    dead = subprocess_pid_gone()
    stale = tmp_path / f".m.{dead}.0.tmp.npz"
    live = tmp_path / f".m.{os.getppid()}.0.tmp.npz"   # a live process's: left alone
    stale.write_bytes(b"half")
    live.write_bytes(b"busy")
    write_atomic(tmp_path / "m.npz", b"whole")
    assert sorted(os.listdir(tmp_path)) == sorted(["m.npz", live.name])


def subprocess_pid_gone() -> int:
    """The pid of a process that has exited (and been reaped)."""
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid
