"""Atomic file writes: write to a temporary file in the same folder, then rename.

Every stage that writes a product (city cache, wind library, checkpoint, trace, report) goes
through these helpers so that an interrupted or failed run never leaves a half-written file.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import re
import shutil
import signal
import stat
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

from gatetrace.errors import GatetraceError

try:
    import fcntl
except ImportError:  # (not on Windows: temporaries are neither locked nor swept there)
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "changed_files",
    "changed_text",
    "check_swap_aside",
    "check_writable_dir",
    "check_writable_file",
    "csv_float",
    "current_umask",
    "damaged_products",
    "exclusive_lock",
    "file_digests",
    "is_locked",
    "is_open_at",
    "lock_temporary",
    "npz_reason",
    "output_lock",
    "sha256_file",
    "stops_held",
    "sweep_stale_temporaries",
]

#: A temporary of a killed writer is swept only once it is this old (s), and only when no
#: live writer holds its lock (see :func:`sweep_stale_temporaries`).
STALE_TEMPORARY_S = 3600.0


def _blocking_file(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` if it is not a folder (a file in the way)."""
    for parent in path.parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def _refusing_folder(folder: Path) -> str | None:
    """Why no file can be made in ``folder``, the nearest existing folder of an output (a
    read-only one, another user's, a file system that takes none), or None. Tried with an
    unnamed temporary file (a named one removed at once where the system has none): a check
    of the permission bits alone misses a read-only mount and access lists."""
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        return None  # (a file in the way: _blocking_file's error)
    try:
        with tempfile.TemporaryFile(prefix=".gatetrace-write-check.", dir=folder):
            pass
    except OSError as exc:
        return f"no file can be made in {folder} ({exc.strerror or exc})"
    return None


def check_writable_file(path: str | os.PathLike[str]) -> Path:
    """Refuse (one :class:`GatetraceError`) an output file path that cannot be written: an
    existing folder, something else that is not a plain file (a named pipe, a device, which
    the atomic rename would replace), one below a plain file, or one in a folder that takes
    no new file (read-only). Leaves nothing behind; call it before the work."""
    path = Path(path)
    if path.is_dir():
        raise GatetraceError(f"cannot write {path}: it is a folder, not a file")
    if path.exists() and not path.is_file():
        raise GatetraceError(f"cannot write {path}: it is not a plain file (a pipe, a device)")
    blocking = _blocking_file(path)
    if blocking is not None:
        raise GatetraceError(f"cannot write {path}: {blocking} is a file, not a folder")
    why = _refusing_folder(path.parent)
    if why is not None:
        raise GatetraceError(f"cannot write {path}: {why}")
    return path


def check_writable_dir(path: str | os.PathLike[str]) -> Path:
    """Refuse an output folder path that is an existing file, lies below one, or is (or would
    be made in) a folder that takes no new file (read-only); leaves nothing behind."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise GatetraceError(f"cannot write into {path}: it is a file, not a folder")
    blocking = _blocking_file(path)
    if blocking is not None:
        raise GatetraceError(f"cannot write into {path}: {blocking} is a file, not a folder")
    why = _refusing_folder(path)
    if why is not None:
        raise GatetraceError(f"cannot write into {path}: {why}")
    return path


def current_umask() -> int:
    """The process's umask, read without changing it where the system tells it (Linux)."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    mask = os.umask(0o022)  # elsewhere: set and restore at once
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success rename it onto ``target``.

    On an exception the temporary file is removed, and so are the folders made for it (those
    still empty: not one that existed, nor one another writer has put a file into), and
    ``target`` is left untouched. The file gets the mode a plain ``open(target, "w")`` would
    give (an existing file's own, else 0o666 less the umask), not the 0o600 of the temporary
    file. A target that is a symbolic link is written where it points (as ``open`` writes
    through it), the link kept. A target that is a folder, or a file in the way of its folder,
    is refused with a :class:`GatetraceError`. The temporary file is locked while it is written,
    and the temporaries of this target that killed writers left (an hour old, unlocked) are
    removed first (:func:`sweep_stale_temporaries`).
    """
    target = check_writable_file(target)
    if target.is_symlink():  # (the rename would replace the link itself by a plain file)
        target = check_writable_file(os.path.realpath(target))
    made: list[Path] = []
    try:
        made = _make_folders(target.parent)
        sweep_stale_temporaries(target.parent, target.name)  # (of a writer killed earlier)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        _remove_folders(made)
        raise GatetraceError(f"cannot write {target} ({exc.strerror or exc})") from None
    lock_temporary(fd)  # (held while it is written: a live writer's is never swept)
    if fcntl is None:  # (no lock to hold; and an open file could not be renamed there)
        os.close(fd)
        fd = -1
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb") as f:  # on disk before the rename (a power loss mid-write)
            os.fsync(f.fileno())
        try:
            mode = stat.S_IMODE(os.stat(target).st_mode)
        except FileNotFoundError:
            mode = 0o666 & ~current_umask()
        os.chmod(tmp_path, mode)
        os.replace(tmp_path, target)
    except BaseException:
        with stops_held():  # (a second Ctrl-C at once left the temporary file)
            with contextlib.suppress(FileNotFoundError):
                tmp_path.unlink()
            _remove_folders(made)
        raise
    finally:
        if fd >= 0:
            os.close(fd)


def is_open_at(path: str | os.PathLike[str], fd: int) -> bool:
    """Whether the file or folder at ``path`` is the one open as ``fd`` (not removed since,
    nor replaced): a lock taken on ``fd`` guards ``path`` only then."""
    try:
        here = os.stat(path)
    except FileNotFoundError:
        return False
    have = os.fstat(fd)
    return (here.st_dev, here.st_ino) == (have.st_dev, have.st_ino)


@contextlib.contextmanager
def exclusive_lock(
    path: str | os.PathLike[str],
    *,
    folder: bool,
    busy: Callable[[int], None],
    create: bool = False,
    remove: bool = False,
    cannot: Callable[[OSError], BaseException | None] | None = None,
) -> Iterator[int | None]:
    """Hold an exclusive ``flock`` on the folder (``folder``) or file at ``path`` until the
    block ends; yields the descriptor open on it (a file's may be read and written), or None
    where nothing is open (no such path, or no locks on this system).

    The lock is the system's: released when the descriptor is closed or its process ends,
    however it ends (Ctrl-C, kill -9, a crash), so none outlives its holder. Held by another
    process: ``busy(descriptor)`` is called, which raises to refuse (the descriptor is then
    closed) or returns to wait for the holder to end (Ctrl-C while waiting closes it too). A
    lock taken on a file or folder that was removed or replaced meanwhile (by its holder
    ending) guards nothing (:func:`is_open_at`): it is let go and taken again on the one now at
    the path. Where the file system offers no locks the path is opened and nothing locked;
    where the system offers none (no ``fcntl``: Windows) nothing is opened, and a lock file
    not made.

    Args:
        create: make a missing path (a folder with its missing parents; an empty file, with
            its missing folders), a folder above removed meanwhile made again; else a missing
            path is locked by nobody (None).
        remove: at the end, while the lock is still held, remove the path if it is still the
            one locked (a folder only if empty); the folders made for it go then too, if empty.
        cannot: the error to raise for an ``OSError`` making or opening the path (a file
            where a folder belongs, or the other way round), or None to lock nothing; without
            it the ``OSError`` itself is raised.
    """
    path = Path(path)
    if fcntl is None and not folder:
        yield None
        return
    made: list[Path] = []
    fd: int | None = None
    try:
        while True:
            if create:
                try:
                    made += _make_folders(path if folder else path.parent)
                except FileNotFoundError as exc:
                    # a folder above removed meanwhile: made again; but not one whose parent
                    # stands, on a file system that makes no folders there (/proc: that
                    # looped for ever)
                    if exc.filename is None or not Path(exc.filename).parent.is_dir():
                        continue
                    _cannot(exc, cannot)
                    break
                except OSError as exc:
                    _cannot(exc, cannot)
                    break
            if fcntl is None:
                break
            try:
                fd = os.open(path, _lock_flags(folder, create), 0o666)
            except FileNotFoundError as exc:
                if not create:  # (nothing there: nobody holds it)
                    break
                if folder or not path.parent.is_dir():  # (removed meanwhile: made again)
                    continue
                _cannot(exc, cannot)  # (a link to nowhere)
                break
            except OSError as exc:
                _cannot(exc, cannot)
                break
            _lock_or_wait(fd, busy)  # (raises: refused, or Ctrl-C while waiting)
            if is_open_at(path, fd):
                break
            os.close(fd)  # (removed or replaced meanwhile: its lock guards nothing)
            fd = None
    except BaseException:  # (the path kept where it is open: another process holds it)
        _remove_folders([d for d in dict.fromkeys(made) if not (fd is not None and d == path)])
        if fd is not None:
            os.close(fd)
        raise
    try:
        yield fd
    finally:
        try:
            if remove and (is_open_at(path, fd) if fd is not None else fcntl is None):
                with contextlib.suppress(OSError):  # (a folder not empty: kept)
                    if folder:
                        path.rmdir()
                    else:
                        path.unlink()
            _remove_folders([d for d in dict.fromkeys(made) if d != path])
        finally:
            if fd is not None:
                os.close(fd)


def _lock_flags(folder: bool, create: bool) -> int:
    """How :func:`exclusive_lock` opens its path: a folder read-only, a file for reading and
    writing (made where missing, with ``create``)."""
    if folder:
        return os.O_RDONLY | getattr(os, "O_DIRECTORY", 0)
    return os.O_RDWR | (os.O_CREAT if create else 0)


def _cannot(exc: OSError, cannot: Callable[[OSError], BaseException | None] | None) -> None:
    """Raise :func:`exclusive_lock`'s error for ``exc``; return where nothing is locked."""
    if cannot is None:
        raise exc
    error = cannot(exc)
    if error is not None:
        raise error from None


def _lock_or_wait(fd: int, busy: Callable[[int], None]) -> None:
    """``flock`` ``fd`` exclusively; held by another process: ``busy(fd)`` refuses (raises)
    or returns, and then the lock is waited for. No locks on this file system: none taken."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return
    except BlockingIOError:
        pass
    except OSError:  # (no locks on this file system)
        return
    busy(fd)  # (out of the except block: a refusal does not chain the BlockingIOError)
    with contextlib.suppress(OSError):  # (no locks on this file system after all)
        fcntl.flock(fd, fcntl.LOCK_EX)


def is_locked(path: str | os.PathLike[str]) -> bool:
    """Whether another process holds the :func:`exclusive_lock` of the file or folder at
    ``path`` now; reads only (the lock, if free, is taken and let go at once). False where
    there is nothing at the path, or no locks (Windows, a file system without them)."""
    if fcntl is None:
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:  # (no locks on this file system)
        return False
    finally:
        os.close(fd)
    return False


def lock_temporary(temporary: int | str | os.PathLike[str]) -> int | None:
    """Take an exclusive ``flock`` on a temporary, given open as a descriptor or as the path of
    a file or folder, held until that descriptor is closed or its process ends, however it
    ends: it marks a live writer's temporary for :func:`sweep_stale_temporaries`. Returns the
    descriptor opened for a path (the caller closes it), else None; where locks are not
    supported it locks nothing."""
    if fcntl is None:
        return None
    fd = None
    if not isinstance(temporary, int):
        try:
            fd = temporary = os.open(temporary, os.O_RDONLY)
        except OSError:
            return None
    with contextlib.suppress(OSError):
        fcntl.flock(temporary, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return fd


def sweep_stale_temporaries(
    folder: str | os.PathLike[str],
    name: str,
    *,
    folders: bool = False,
    older_than_s: float = STALE_TEMPORARY_S,
) -> list[Path]:
    """Remove the temporaries that writers of ``name`` in ``folder`` killed before they could
    clean up (kill -9, a power loss) left there; returns them.

    Only this module's own naming is swept: ``.NAME.XXXXXXXX.tmp`` files (:func:`atomic_path`)
    or, with ``folders``, ``.NAME.XXXXXXXX`` folders (``tempfile.mkdtemp`` with the prefix
    ``.NAME.``), ``X`` the characters ``tempfile`` draws; only those unchanged for
    ``older_than_s``; and never one whose lock (:func:`lock_temporary`) a live writer holds.
    Where locks are not supported, none. Errors (a folder that cannot be read, a file removed
    meanwhile) leave the temporary in place.
    """
    if fcntl is None:
        return []
    pattern = re.compile(rf"\.{re.escape(name)}\.[a-z0-9_]{{8}}" + ("" if folders else r"\.tmp"))
    try:
        entries = [e for e in os.scandir(folder) if pattern.fullmatch(e.name)]
    except OSError:
        return []
    removed = []
    now = time.time()
    for entry in entries:
        try:
            st = entry.stat(follow_symlinks=False)
            kind = stat.S_ISDIR if folders else stat.S_ISREG
            if not kind(st.st_mode) or now - st.st_mtime < older_than_s:
                continue
            flags = os.O_RDONLY | os.O_NOFOLLOW | (os.O_DIRECTORY if folders else 0)
            fd = os.open(entry.path, flags)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # (OSError: a live writer's)
            if os.fstat(fd).st_ino != st.st_ino:
                continue
            if folders:
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            continue
        finally:
            os.close(fd)
    return removed


def _make_folders(folder: Path) -> list[Path]:
    """Make ``folder`` and its missing parents; returns the folders made here, outermost
    first (one that another process makes meanwhile is not among them)."""
    missing = []
    while not folder.is_dir() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    made = []
    try:
        for d in reversed(missing):
            try:
                d.mkdir()
            except FileExistsError:
                if not d.is_dir():
                    raise
                continue  # (made by another writer: not this one's to remove)
            made.append(d)
    except OSError:
        _remove_folders(made)
        raise
    return made


def _remove_folders(made: list[Path]) -> None:
    """Remove the folders of :func:`_make_folders` that are still empty, innermost first (one
    that another writer has put something into meanwhile stays)."""
    for d in reversed(made):
        try:
            d.rmdir()
        except OSError:
            return  # (not empty: its parents are not either)


def csv_float(v: float) -> str:
    """A float as a CSV cell that reads back as ``v`` itself (``repr``, the shortest text that
    does: up to 17 significant digits), "undefined" where it is not finite. Rounded to a few
    digits, a number read back by another program was not the one computed: p-values and
    correlations that differ read as ties, and statistics recomputed from the file (a rank
    correlation, a false-discovery q) were not the ones the tables were made with."""
    v = float(v)  # (a NumPy float's repr is "np.float64(…)")
    return repr(v) if math.isfinite(v) else "undefined"


def csv_text(
    header: Sequence[str], rows: Iterable[Sequence[Any]], cell: Callable[[Any], Any] = str
) -> str:
    """``header`` and ``rows`` as CSV text (``\\n`` line ends), each value through ``cell``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([cell(v) for v in r])
    return buf.getvalue()


@contextlib.contextmanager
def stops_held() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM off for the block, a cleanup that must not be cut short: one
    arriving meanwhile is kept and delivered once the block ends (its handler then runs, as it
    would have), unless the block ends with an exception, or runs while the stop that signal
    makes is already on its way up (a Ctrl-C in the cleanup of a ``KeyboardInterrupt``, a
    SIGTERM in that of the CLI's ``Terminated``), which it would only repeat. A second Ctrl-C
    20 ms after the first, in the removal of a report's temporary folder, stopped that removal
    midway and left the folder. Outside the main thread (where handlers cannot be set) the
    block runs as it is."""
    import threading

    from gatetrace._stop import Terminated

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []

    def keep(signum: int, _frame: Any) -> None:
        got.append(signum)

    previous: dict[int, Any] = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            handler = signal.getsignal(sig)
            if handler in (signal.SIG_IGN, None):  # (ignored, or not set from Python: left)
                continue
            previous[sig] = signal.signal(sig, keep)
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    stopping = sys.exc_info()[1]
    repeated = (
        signal.SIGINT
        if isinstance(stopping, KeyboardInterrupt)
        else signal.SIGTERM
        if isinstance(stopping, Terminated)
        else None
    )
    pending = [sig for sig in got if sig != repeated]
    if pending:
        signal.raise_signal(pending[0])


def swap_in_folder(out: Path, fill: Callable[[Path], None]) -> None:
    """Fill a temporary folder beside ``out`` with ``fill(tmp)``, then swap it in for ``out``.

    The temporary folder has the umask's permissions (mkdtemp's is private) and is locked
    while it is filled, so a live writer's is never swept as stale. The swap is done holding
    ``out``'s :func:`output_lock`, so that two writers of ``out`` at once (two ``gatetrace
    report`` runs of one folder) swap one after the other, each its whole folder, the last one
    staying: a previous ``out`` is moved aside (``.NAME.old``), the new one renamed into place,
    and the previous one removed. On any failure (an interrupt included) the temporary folder
    goes, a previous ``out`` moved aside comes back, and the parent folders made for it are
    removed if nothing else went into them. The caller checks first that ``out`` may be
    replaced. With a previous ``out`` to move aside, something at ``.NAME.old`` that is not a
    folder (a plain file, a link: no swap puts one there, so it is not removed) is refused
    with one :class:`GatetraceError` naming it, before ``fill`` and again under the lock (the
    rename onto it failed with a bare ``OSError``, after the work).
    """
    check_swap_aside(out)
    parent = out.parent.absolute()
    made = next((p for p in (*reversed(parent.parents), parent) if not p.exists()), None)
    out.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_temporaries(out.parent, out.name, folders=True)  # (of a writer killed earlier)
    tmp: Path | None = None
    lock = None
    try:
        with stops_held():  # (a stop between its making and the try left it)
            tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
            os.chmod(tmp, 0o777 & ~current_umask())
            lock = lock_temporary(tmp)
        fill(tmp)
        with output_lock(out):  # (another writer's swap under way: waited for)
            _swap(tmp, out)
    except BaseException:
        # (held off: a second Ctrl-C soon after the first stopped the removal midway, and the
        # temporary folder stayed until it was an hour old)
        with stops_held():
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
            if made is not None:  # the folders made for it, if nothing else went in meanwhile
                for d in (parent, *parent.parents):
                    if not d.is_relative_to(made):
                        break
                    with contextlib.suppress(OSError):
                        d.rmdir()
        raise
    finally:
        if lock is not None:
            os.close(lock)


def _swap(tmp: Path, out: Path) -> None:
    """Rename the folder ``tmp`` onto ``out`` (held by :func:`swap_in_folder`'s lock): a
    previous ``out`` moved aside to ``.NAME.old`` first and removed after, and put back where
    the new one is not renamed in (a rename that fails, an interrupt between the two). A
    ``.NAME.old`` found first is a writer's killed between its two renames (none is under way:
    the lock is held); with no ``out`` it is the previous folder, and goes back first."""
    old = check_swap_aside(out)
    if old.is_dir() and not old.is_symlink():
        if out.exists() or out.is_symlink():
            shutil.rmtree(old)
        else:
            old.rename(out)
    moved = False
    try:
        if out.exists():
            out.rename(old)
            moved = True
        tmp.rename(out)
    except BaseException:
        with stops_held():  # (a second stop here left the previous folder aside)
            if moved and not out.exists():
                with contextlib.suppress(OSError):
                    old.rename(out)
        raise
    if moved:
        with stops_held():
            shutil.rmtree(old, ignore_errors=True)


def check_swap_aside(out: str | os.PathLike[str]) -> Path:
    """The path ``.NAME.old`` where :func:`_swap` moves a previous ``out`` aside, refused where
    ``out`` is there to be moved and something other than a folder is in the way: swaps only
    ever put a folder there, so a file or a link is someone else's, not removed (the rename
    onto it failed with a bare ``OSError``). Callers that work long before the swap run it
    first too (with their other checks of ``out``), so that the refusal comes before the work."""
    out = Path(out)
    old = out.with_name(f".{out.name}.old")
    if out.exists() and (old.is_symlink() or (old.exists() and not old.is_dir())):
        what = "a link" if old.is_symlink() else "a file"
        raise GatetraceError(
            f"cannot write into {out}: {old}, where the folder it replaces is moved aside, is "
            f"{what}, not a folder; remove it or name another folder"
        )
    return old


@contextlib.contextmanager
def output_lock(target: str | os.PathLike[str]) -> Iterator[None]:
    """Hold the write lock of the output ``target`` (a file or a folder) until the block ends,
    so that gatetrace processes writing one product at once (two ``report`` runs into one
    folder, two ``evaluate --json`` into one file) write it one after the other, each a whole
    product and never a mix of the two. The lock is :func:`exclusive_lock` on the hidden file
    ``.NAME.lock`` beside ``target`` (its real path: a link to it locks the same), made for it
    and removed at the end; held by another process, it is waited for (the writes it guards
    take moments: what they write is made before), with one line on stderr. The system
    releases it when its holder ends, however it ends; the lock file a killed holder leaves is
    taken and removed by the next writer. Where the system offers no locks, none is taken."""
    target = Path(os.path.realpath(target))
    said = False

    def busy(_fd: int) -> None:
        nonlocal said
        if not said:
            print(
                f"waiting for another gatetrace process that is writing {target}",
                file=sys.stderr,
                flush=True,
            )
            said = True

    def cannot(exc: OSError) -> GatetraceError:
        return GatetraceError(f"cannot write {target} ({exc.strerror or exc})")

    with exclusive_lock(
        target.with_name(f".{target.name}.lock"),
        folder=False,
        busy=busy,
        create=True,
        remove=True,
        cannot=cannot,
    ):
        yield


def atomic_write_bytes(target: str | os.PathLike[str], data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(target: str | os.PathLike[str], text: str) -> None:
    atomic_write_bytes(target, text.encode("utf-8"))


def atomic_write_json(target: str | os.PathLike[str], obj: Any) -> None:
    atomic_write_text(target, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def existing_json(path: str | os.PathLike[str]) -> tuple[bool, Any]:
    """``(True, value)`` for a file at ``path`` (``value`` None where it cannot be read or is
    not JSON), ``(False, None)`` where there is none: what an output check reads to tell an
    earlier result of the same command from another file it would replace."""
    path = Path(path)
    if not path.is_file():
        return False, None
    try:
        return True, json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return True, None


def sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_digests(folder: str | os.PathLike[str], names: Iterable[str]) -> dict[str, str]:
    """The SHA-256 of each file ``names`` in ``folder``, as a results folder's marker records
    the products written before it (:func:`changed_files` checks them)."""
    return {n: sha256_file(Path(folder) / n) for n in names}


def changed_files(
    folder: str | os.PathLike[str], recorded: Any, names: Sequence[str]
) -> list[str] | None:
    """The files of ``names`` in ``folder`` that are missing or hold other bytes than the
    digests ``recorded`` (:func:`file_digests`) say, in the order of ``names``: ``[]`` where
    all are as written. ``recorded`` None (a marker of an earlier version, which recorded no
    digests): the files missing. None where ``recorded`` is no record of exactly these files
    (an edited marker)."""
    if recorded is None:
        return [n for n in names if not (Path(folder) / n).is_file()]
    if (
        not isinstance(recorded, dict)
        or set(recorded) != set(names)
        or not all(isinstance(v, str) for v in recorded.values())
    ):
        return None
    changed = []
    for n in names:
        try:
            same = (Path(folder) / n).is_file() and sha256_file(Path(folder) / n) == recorded[n]
        except OSError:  # (unreadable)
            same = False
        if not same:
            changed.append(n)
    return changed


def changed_text(folder: str | os.PathLike[str], changed: Sequence[str]) -> str:
    """What :func:`changed_files` found, in words: ``table3.csv is missing``, ``cair.csv and
    alignment.csv differ from what was written`` (each file named once)."""
    folder = Path(folder)
    gone = [n for n in changed if not (folder / n).is_file()]
    other = [n for n in changed if n not in gone]

    def names(ns: list[str]) -> str:
        return ns[0] if len(ns) == 1 else ", ".join(ns[:-1]) + f" and {ns[-1]}"

    parts = []
    if gone:
        parts.append(f"{names(gone)} {'is' if len(gone) == 1 else 'are'} missing")
    if other:
        parts.append(f"{names(other)} {'differs' if len(other) == 1 else 'differ'} from what "
                     "was written")  # fmt: skip
    return "; ".join(parts)


def damaged_products(
    folder: str | os.PathLike[str], marker: str, names: Sequence[str]
) -> str | None:
    """What is wrong with the files ``names`` of a results folder whose ``marker`` JSON
    records their SHA-256 (``meta.files``), in words (:func:`changed_text`: ``table3.csv is
    missing``; of an earlier version's marker, which records none, the files missing), or None
    where they are as written, or the folder holds no readable marker."""
    try:
        meta = json.loads((Path(folder) / marker).read_text(encoding="utf-8"))["meta"]
        changed = changed_files(folder, meta.get("files"), names)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return changed_text(folder, changed) if changed else None


def npz_reason(exc: BaseException) -> str:
    """Why ``np.load(..., allow_pickle=False)`` failed, on one line and in plain words (numpy's
    own advice for a file that is not an archive is to unpickle it, which is never done)."""
    if isinstance(exc, KeyError):  # a missing array: numpy's message is its one argument
        return str(exc.args[0]) if exc.args else "an array is missing"
    if isinstance(exc, ValueError) and "allow_pickle" in str(exc):
        return "not an .npz archive"
    if isinstance(exc, EOFError):
        return "an empty or truncated file"
    return " ".join(str(exc).split()) or type(exc).__name__
