"""Filesystem helpers shared by the writers: atomic writes (write, fsync, rename), installing a
finished file durably, unique temporary names, removal of temporaries left by killed processes,
and OS errors as one line.

A temporary is named `.<name>.<pid>.<token>.tmp[<suffix>]` beside its target, so two writers never
share one and a later run can tell whose it was (and whether that process is still alive).
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_copy", "atomic_path", "atomic_write_bytes", "atomic_write_text", "check_writable_dir",
           "describe_os_error",
           "install_file",
           "pid_alive",
           "remove_stale_temporaries", "temp_path"]


def temp_path(path: str | os.PathLike, suffix: str = "") -> Path:
    """A fresh temporary name beside `path`, unique to this process and call."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp{suffix}")


def _named(exc: OSError, path: Path) -> OSError:
    """The same error (same errno, hence the same OSError subclass) naming `path`, not a temporary."""
    out = OSError(exc.errno, exc.strerror or str(exc), str(path))
    out.__cause__ = exc
    return out


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    """Make a rename durable; not every filesystem can fsync a directory, which is then skipped."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside `path`; when the block succeeds the file is fsynced and renamed
    onto `path`, otherwise it is removed. An `OSError` (full disk, read-only directory) is re-raised
    naming `path`; `path` itself is untouched unless the rename happens."""
    path = Path(path)
    tmp = temp_path(path, suffix) if not suffix else path.with_name(
        f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as exc:
        raise _named(exc, path) from exc
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically (temporary file, fsync, rename)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically (temporary file, fsync, rename)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy `src` onto `dst` atomically (a temporary beside `dst`, fsync, rename)."""
    import shutil

    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def install_file(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Move a finished file (a verified download, say) onto `dst` as durably as `atomic_path`
    writes: fsync it, rename it into place, fsync the folder; across filesystems it is copied
    through a temporary beside `dst` instead, so `dst` is never half there."""
    import shutil

    src, dst = Path(src), Path(dst)
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        _fsync_file(src)
        os.replace(src, dst)
        _fsync_dir(dst.parent)
    except OSError as exc:
        if exc.errno != errno.EXDEV:
            raise _named(exc, dst) from exc
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
        src.unlink()


def pid_alive(pid: int) -> bool:
    """Whether a process with this id runs on this machine (a zombie counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_TMP_RE = re.compile(r"^\.(?P<name>.+?)(?:\.(?P<pid>\d+))?(?:\.[0-9a-f]{8})?\.tmp(?:\.[A-Za-z0-9]+)?$")


def remove_stale_temporaries(directory: str | os.PathLike, *, names: tuple[str, ...] | None = None,
                             only_dead: bool = True) -> list[Path]:
    """Remove temporaries in `directory` (of the targets `names`, default all) left by killed writers.

    With `only_dead` a temporary is removed only if the process that made it is gone; pass
    `only_dead=False` when holding the lock of every target concerned (no one else can be writing).
    Returns the paths removed; files that cannot be removed are left alone.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stems = None if names is None else {Path(n).name for n in names} | {Path(n).stem for n in names}
    removed = []
    for p in directory.iterdir():
        m = _TMP_RE.match(p.name)
        if not m or not p.is_file() or p.is_symlink():
            continue
        if stems is not None and m.group("name") not in stems:
            continue
        pid = int(m.group("pid")) if m.group("pid") else None
        if only_dead and (pid is None or pid == os.getpid() or pid_alive(pid)):
            continue
        if pid == os.getpid():
            continue
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
    return removed


def describe_os_error(exc: OSError) -> str:
    """`PATH: cause` in one line (the errno's text, e.g. 'No space left on device')."""
    cause = exc.strerror or (errno.errorcode.get(exc.errno or -1) if exc.errno else None)
    if not cause:
        cause = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return f"{exc.filename}: {cause}" if exc.filename is not None else str(cause)


def check_writable_dir(path: str | os.PathLike, option: str) -> None:
    """ValueError (one line naming `option`) unless `path` is, or can be made as, a directory this
    process may write: checked on the nearest existing ancestor, nothing is created."""
    p = Path(path).expanduser().absolute()
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{option} {path}: {probe} is a file, not a directory; choose another {option}")
    if not os.access(probe, os.W_OK | os.X_OK):
        why = "is on a read-only filesystem" if _read_only_fs(probe) else "is not writable by this user"
        raise ValueError(f"{option} {path}: {probe} {why}; choose another {option}")


def _read_only_fs(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):
        return False
