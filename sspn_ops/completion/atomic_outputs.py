"""All or nothing: the output files of one command, written to temporaries beside their
destinations and renamed into place together at the end.

    with AtomicOutputs({"dense.png": "--out", "dense_preview.png": "--out"}) as outputs:
        ...                                        # the work; the folders were checked already
        outputs.write("dense.png", png_bytes)      # into a temporary in the same folder
        outputs.write("dense_preview.png", preview_bytes)
        outputs.commit()                           # renames every temporary into place

Creating the set reserves one temporary per file, so a folder that is missing, read-only or
a file, and a destination that is a folder, fail before any work is done. An exception before
:meth:`AtomicOutputs.commit` (or leaving the ``with`` block without it) removes every
temporary and leaves the destinations as they were. The renames of :meth:`commit` are one
``os.replace`` each (atomic per file); if one fails, the files already renamed are put back
(an existing destination is kept under a hard link until the end) and the rest are removed.

OS errors keep their type and errno and get a message that names the option and the
destination (never the temporary): ``cannot write --out 'x/dense.png': Permission denied``.
A destination that exists and is not a regular file or a folder (``/dev/null``, a FIFO) is
written directly: renaming over it would replace the device, and atomicity means nothing there.
"""

from __future__ import annotations

import errno
import os
import secrets
import stat
from pathlib import Path
from typing import Mapping, Optional, Union

PathLike = Union[str, os.PathLike]


def write_file(path: PathLike, data: bytes) -> None:
    """Writes ``data`` to ``path`` and, for a regular file, flushes it to disk (fsync), so the
    rename that follows never publishes a file whose contents are still only in memory."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        if stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            os.fsync(f.fileno())


def _reword(exc: OSError, option: str, final: Path) -> OSError:
    """The same error type and errno, with a message naming the destination, not the temporary."""
    why = exc.strerror or str(exc)
    where = f"{option} {str(final)!r}" if option else repr(str(final))
    return type(exc)(exc.errno, f"cannot write {where}: {why}")


class _Entry:
    def __init__(self, final: Path, option: str) -> None:
        self.final = final  # as given (messages)
        self.dest = final  # where it goes: a symbolic link's target
        self.option = option
        self.temp: Optional[Path] = None  # None: written directly (a device or FIFO)
        self.written = False
        self.existed = False
        self.backup: Optional[Path] = None
        self.renamed = False


class AtomicOutputs:
    """The files of one command; see the module's docstring.

    Args:
        paths: destination -> the option that named it (for messages), e.g. ``{"d.png": "--out"}``;
            or a sequence of destinations.
    """

    def __init__(self, paths: Union[Mapping[PathLike, str], "list[PathLike]", "tuple[PathLike, ...]"]) -> None:
        items = paths.items() if isinstance(paths, Mapping) else ((p, "") for p in paths)
        self._entries: dict[Path, _Entry] = {}
        self._done = False
        try:
            for path, option in items:
                final = Path(path)
                if final in self._entries:
                    continue
                self._entries[final] = entry = _Entry(final, option)
                self._reserve(entry)
        except BaseException:
            self._discard()
            raise

    # -- the public interface ------------------------------------------------------------------

    def __enter__(self) -> "AtomicOutputs":
        return self

    def __exit__(self, *exc_info) -> None:
        if not self._done:
            self._discard()

    @property
    def paths(self) -> list[Path]:
        """The destinations, in the order given."""
        return list(self._entries)

    def write(self, path: PathLike, data: bytes) -> Path:
        """Writes ``data`` (bytes) for the destination ``path`` (one of those given) into its
        temporary; returns ``path``."""
        entry = self._entry(path)
        target = entry.temp if entry.temp is not None else entry.dest
        try:
            write_file(target, data)
        except OSError as exc:
            raise _reword(exc, entry.option, entry.final) from None
        entry.written = True
        return entry.final

    def commit(self) -> list[Path]:
        """Renames every temporary into place; all of them or, on failure, none. Every
        destination must have been written. Returns the destinations."""
        if self._done:
            raise RuntimeError("these outputs were already committed or discarded")
        unwritten = [str(e.final) for e in self._entries.values() if not e.written]
        if unwritten:
            self._discard()
            raise RuntimeError(f"outputs never written: {unwritten}")
        entries = [e for e in self._entries.values() if e.temp is not None]
        try:
            for e in entries:
                if e.dest.is_dir():  # appeared after the reservation
                    raise _reword(IsADirectoryError(errno.EISDIR, "it is a folder"), e.option, e.final)
                e.existed = e.dest.exists()
                if e.existed:
                    e.backup = self._backup_of(e.dest)
            for e in entries:
                try:
                    os.replace(e.temp, e.dest)
                except OSError as exc:
                    raise _reword(exc, e.option, e.final) from None
                e.renamed = True
        except BaseException:
            self._roll_back(entries)
            raise
        for e in entries:
            if e.backup is not None:
                _unlink(e.backup)
        self._done = True
        return self.paths

    # -- the rest ------------------------------------------------------------------------------

    def _entry(self, path: PathLike) -> _Entry:
        try:
            return self._entries[Path(path)]
        except KeyError:
            raise KeyError(f"{str(path)!r} is not one of the outputs {[str(p) for p in self._entries]}") from None

    def _reserve(self, entry: _Entry) -> None:
        final, option = entry.final, entry.option
        where = f"{option} {str(final)!r}" if option else repr(str(final))
        if final.is_symlink():  # replace the file it points to, not the link
            final = entry.dest = Path(os.path.realpath(final))
        folder = final.parent
        if not folder.exists():
            raise FileNotFoundError(errno.ENOENT, f"cannot write {where}: the folder {str(folder)!r} does not exist")
        if not folder.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, f"cannot write {where}: {str(folder)!r} is a file, not a folder")
        mode = None
        if final.exists():
            st = final.stat()
            if stat.S_ISDIR(st.st_mode):
                raise IsADirectoryError(errno.EISDIR, f"cannot write {where}: it is a folder; give a file name")
            if not stat.S_ISREG(st.st_mode):  # a device or FIFO: written directly, checked now
                try:
                    os.close(os.open(final, os.O_WRONLY))
                except OSError as exc:
                    raise _reword(exc, option, entry.final) from None
                return
            mode = stat.S_IMODE(st.st_mode)
        temp = folder / f".{final.name}.{secrets.token_hex(4)}.tmp"
        try:
            # 0o666 less the umask, as a plain open() would give (mkstemp would give 0o600)
            fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except OSError as exc:
            raise _reword(exc, option, entry.final) from None
        os.close(fd)
        entry.temp = temp
        if mode is not None:  # replacing a file: keep its permissions
            try:
                os.chmod(temp, mode)
            except OSError:
                pass

    @staticmethod
    def _backup_of(final: Path) -> Optional[Path]:
        """A hard link to the existing destination (no copy); None where links are not supported."""
        backup = final.parent / f".{final.name}.{secrets.token_hex(4)}.old"
        try:
            os.link(final, backup)
        except OSError:
            return None
        return backup

    def _roll_back(self, entries: list) -> None:
        for e in entries:
            if e.renamed:
                if e.backup is not None:
                    _replace(e.backup, e.dest)
                    e.backup = None
                elif not e.existed:
                    _unlink(e.dest)
                # (an existing file that could not be linked is already replaced: keep the new one)
            if e.backup is not None:
                _unlink(e.backup)
        self._discard()

    def _discard(self) -> None:
        for e in self._entries.values():
            if e.temp is not None and not e.renamed:
                _unlink(e.temp)
        self._done = True


def _unlink(path: Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _replace(src: Path, dst: Path) -> None:
    try:
        os.replace(src, dst)
    except OSError:
        pass
