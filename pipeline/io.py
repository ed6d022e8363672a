"""Atomic file output: everything is written to a temporary name and renamed.

An interrupted run therefore never leaves a half-written file under its final name.  A
process killed outright (SIGKILL, a machine's crash) leaves its temporary behind: the name
says which process of which host wrote it (``.NAME.<host>p<pid>.<random>.tmp<suffix>``,
<host> naming the host, its boot and pid namespace), so that the next run into the
directory removes the ones no live process owns (:func:`remove_stale_temporaries`).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
import tempfile
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np


def _pid_space() -> str:
    """8 hex digits naming the space this process's pid is unique in: the host name, the
    kernel's boot and (Linux) the pid namespace, so that two containers of one host name
    (host networking, a shared disk) or a reboot do not take each other's pids for theirs."""
    parts = [socket.gethostname()]
    for probe in (lambda: Path("/proc/sys/kernel/random/boot_id").read_text().strip(),
                  lambda: str(os.stat("/proc/self/ns/pid").st_ino)):
        try:
            parts.append(probe())
        except OSError:                    # no /proc (not Linux): the host name alone
            parts.append("")
    return hashlib.blake2s("\0".join(parts).encode(), digest_size=4).hexdigest()


_PID_SPACE = _pid_space()
_TEMPORARY = re.compile(r"^\..+\.(?P<host>[0-9a-f]{8})p(?P<pid>[0-9]{1,9})\.[^.]+\.tmp")


def _alive(pid: int) -> bool:
    """Whether a process ``pid`` of this pid space runs (ours or another user's)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale_temporaries(directory: str | Path) -> list[Path]:
    """The temporaries of :func:`atomic_path` under ``directory`` (all levels, symbolic
    links to directories not followed) that a process of this pid space (:func:`_pid_space`:
    this host, boot and pid namespace) wrote and that no longer runs: what a killed run
    left.  Those of other hosts or containers (a directory shared by several) and of live
    processes (another shard writing there now) are not stale."""
    out = []
    for root, _, files in os.walk(directory):
        for name in files:
            m = _TEMPORARY.match(name)
            if m and m["host"] == _PID_SPACE and not _alive(int(m["pid"])):
                out.append(Path(root) / name)
    return sorted(out)


def remove_stale_temporaries(directory: str | Path,
                             log: Callable[[str], None] = lambda s: None) -> list[Path]:
    """Remove :func:`stale_temporaries` of ``directory``, say so in one ``log`` line (none
    when there were none) and return them.  One that cannot be removed (another run took
    it first, a read-only or write-protected directory, another user's file) is left: it
    is hidden and harms no run."""
    gone = []
    for path in stale_temporaries(directory):
        try:
            path.unlink()
        except OSError:
            continue
        gone.append(path)
    if gone:
        log(f"{directory}: removed {len(gone)} temporar{'y' if len(gone) == 1 else 'ies'} "
            f"that a killed run left (e.g. {gone[0].relative_to(directory)})")
    return gone


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{_PID_SPACE}p{os.getpid()}.",
                                   suffix=".tmp" + path.suffix, dir=path.parent)
    except OSError as exc:                 # e.g. a read-only directory: name the file meant
        exc.filename, exc.filename2 = str(path), None
        raise
    os.close(fd)
    tmp = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)          # mkstemp makes 0600; outputs are ordinary files
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename is None or Path(exc.filename) == tmp:   # a full disk names none
            exc.filename, exc.filename2 = str(path), None       # the file the user knows
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_json(path: str | Path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, default=_jsonable) + "\n")


def write_csv(path: str | Path, columns: Sequence[str], rows: np.ndarray,
              fmt: str = "%.12g") -> None:
    """Numeric CSV with a header line."""
    with atomic_path(path) as tmp:
        np.savetxt(tmp, np.asarray(rows, dtype=float), delimiter=",", fmt=fmt,
                   header=",".join(columns), comments="")


class RunFileError(ValueError):
    """A file of a run directory that cannot be read as satpose wrote it (cut short,
    edited, or another program's); the message names the file and the fix."""


def error_text(exc: BaseException) -> str:
    """One line for a failed case or seed: a user error's message (it names the key or
    file), else "Class: message"; an exception without a message (StopIteration, a bare
    assert) also names the file and line that raised it, so the line says something."""
    from scenes.config import ScenarioError
    if isinstance(exc, (ScenarioError, RunFileError)):
        return str(exc)
    msg = str(exc).strip()
    if msg:
        return f"{type(exc).__name__}: {msg}"
    tb = traceback.extract_tb(exc.__traceback__)
    if not tb:
        return type(exc).__name__
    return f"{type(exc).__name__} (no message; raised at {Path(tb[-1].filename).name}:" \
           f"{tb[-1].lineno})"


def _unreadable(path: Path, why: str) -> RunFileError:
    return RunFileError(f"{path}: unreadable ({why}); was it cut short or edited? Re-run "
                        f"the command that wrote it")


def _first_bad_line(path: Path, n_cols: int) -> str | None:
    """Where a CSV that numpy cannot read goes wrong, as "line N[, column C]: what" with
    lines counted from 1 as an editor does (numpy's own rows count from 0 or 1 by kind)."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        next(fh, None)
        for i, line in enumerate(fh, start=2):
            if "\ufffd" in line:
                return f"line {i}: not UTF-8 text"
            if not line.strip():
                continue
            fields = line.strip().split(",")
            if len(fields) != n_cols:
                n = len(fields)
                return f"line {i}: {n} column{'s' * (n != 1)} under a header of {n_cols}"
            for j, x in enumerate(fields, start=1):
                try:
                    float(x)
                except ValueError:
                    return f"line {i}, column {j}: {x.strip()!r} is not a number"
    return None


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Column name -> (N,) array of a CSV written by :func:`write_csv`.  Raises
    RunFileError naming the file when it is not such a CSV."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:
            header = fh.readline().strip().split(",")
            has_rows = bool(fh.readline().strip())
    except UnicodeDecodeError:
        raise _unreadable(path, "not a text file") from None
    if header == [""]:
        raise _unreadable(path, "empty file, no header")
    try:
        data = (np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2) if has_rows
                else np.zeros((0, len(header))))      # a header only: no rows (no warning)
    except ValueError as exc:
        why = _first_bad_line(path, len(header)) or str(exc).split(";")[0]
        raise _unreadable(path, why) from None
    if data.shape[1] != len(header):
        raise _unreadable(path, f"{data.shape[1]} columns under a header of {len(header)}")
    return {name: data[:, k] for k, name in enumerate(header)}


def read_json(path: str | Path):
    """The JSON value in ``path``; RunFileError naming the file when it is not JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _unreadable(path, f"not JSON: {exc}") from None


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Name -> array of an .npz archive; RunFileError naming the file when it is not one."""
    import zipfile
    path = Path(path)
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, EOFError) as exc:
        # numpy's own text for a non-archive suggests loading it with allow_pickle, which
        # would run whatever the file holds: not a fix to offer
        why = (str(exc) if isinstance(exc, zipfile.BadZipFile) else
               "it ends early" if isinstance(exc, EOFError) else "no zip header")
        raise _unreadable(path, f"not an .npz archive: {why}") from None
