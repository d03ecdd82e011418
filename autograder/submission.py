"""Read a student's submission (a folder or a zip) without trusting anything in it.

`read_submission` returns the student files (GRADED_FILES) at the submission's top level or one folder down,
ignoring `.git/` and `__MACOSX/`. Only regular files are read: links, devices, FIFOs and sockets are never
followed or opened (a student file that is one is rejected, and each file is checked again on its descriptor).
At most a file's cap + 1 bytes are read or decompressed, whatever the file system or the zip claim, and at most
MAX_FOLDER_ENTRIES entries or MAX_ZIP_ENTRIES members are looked at. Bad input raises SubmissionError alone,
whose one line (at most MAX_MESSAGE characters) names only the student files and the problem.
"""

from __future__ import annotations

import lzma
import os
import stat
import struct
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from autograder.notebooks import NOTEBOOK_FILES
from offrl.impl import ALL_FILES, STUDENT_FILES

GRADED_FILES = (*ALL_FILES, *NOTEBOOK_FILES)  # a part the course does not assign never reads its file
MAX_FILE_BYTES = 512 * 1024
MAX_NOTEBOOK_BYTES = 16 * 1024 * 1024
MAX_FOLDER_ENTRIES = 10_000
MAX_ZIP_ENTRIES = 1_000
MAX_MESSAGE = 300
IGNORED_FOLDERS = (".git", "__MACOSX")

DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC
FILE_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
KINDS = ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a named pipe (FIFO)"),
         (stat.S_ISCHR, "a device"), (stat.S_ISBLK, "a device"), (stat.S_ISSOCK, "a socket"))
# What zipfile and its decompressors raise on a broken archive (UnicodeError is a ValueError).
ZIP_ERRORS = (zipfile.BadZipFile, OSError, EOFError, ValueError, RuntimeError, LookupError, OverflowError,
              struct.error, zlib.error, lzma.LZMAError)
BAD_ZIP = "the zip file could not be read"


def size_cap(name: str) -> int:
    return MAX_NOTEBOOK_BYTES if name.endswith(".ipynb") else MAX_FILE_BYTES


def too_large(name: str) -> str:
    cap = size_cap(name)
    size = f"{cap // 1024**2} MiB" if cap >= 1024**2 else f"{cap // 1024} KiB"
    return f"{name} is larger than {size}"


class SubmissionError(ValueError):
    """A submission the grader will not read, with a one-line message for the student."""

    def __init__(self, message: str):
        super().__init__(" ".join(message.split())[:MAX_MESSAGE])


def read_submission(path: Path) -> dict[str, bytes]:
    """{name: contents} of the student files in the folder or zip at `path` (the instructor's path)."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except OSError:
        raise SubmissionError(f"no submission at {path}") from None
    if stat.S_ISDIR(mode):
        return _read_folder(path)
    if stat.S_ISREG(mode):
        return _read_zip(path)
    raise SubmissionError(f"{path} is neither a folder nor a zip file")


# ------------------------------------------------------------------------------------------ folders
def _read_folder(root: Path) -> dict[str, bytes]:
    """The student files at the top of `root` or in its real (not linked) folders, found without following links."""
    found: dict[str, bytes] = {}
    try:
        with _opened(os.open(root, DIR_FLAGS)) as top:
            entries = _entries(top, MAX_FOLDER_ENTRIES)
            _take_files(top, entries, found)
            budget = MAX_FOLDER_ENTRIES - len(entries)
            for name, mode in entries:
                if stat.S_ISDIR(mode) and name not in IGNORED_FOLDERS:
                    with _opened(os.open(name, DIR_FLAGS | os.O_NOFOLLOW, dir_fd=top)) as folder:
                        inner = _entries(folder, budget)
                        _take_files(folder, inner, found)
                        budget -= len(inner)
    except OSError as err:
        reason = os.strerror(err.errno) if err.errno else "an unexpected error"
        raise SubmissionError(f"the submission folder could not be read ({reason})") from None
    if not found and any(stat.S_ISLNK(mode) for _, mode in entries):
        raise SubmissionError("the submission holds a symbolic link, which the grader does not follow: "
                              "submit the folder or the files themselves")
    return found


def _entries(dir_fd: int, budget: int) -> list[tuple[str, int]]:
    """(name, lstat mode) of each entry of the open folder; SubmissionError past `budget` entries."""
    out = []
    with os.scandir(dir_fd) as it:
        for entry in it:
            if len(out) == budget:
                raise SubmissionError(f"the submission holds more than {MAX_FOLDER_ENTRIES} files and folders: "
                                      f"submit only {', '.join(STUDENT_FILES)}")
            out.append((entry.name, entry.stat(follow_symlinks=False).st_mode))
    return out


def _take_files(dir_fd: int, entries: list[tuple[str, int]], found: dict[str, bytes]) -> None:
    for name, mode in entries:
        if name in GRADED_FILES:
            _require_regular(name, mode)
            _require_new(found, name)
            found[name] = _read_file(dir_fd, name)


def _read_file(dir_fd: int, name: str) -> bytes:
    """The file `name` in the open folder, opened without following a link or blocking, checked on its descriptor."""
    with _opened(os.open(name, FILE_FLAGS, dir_fd=dir_fd)) as fd:
        info = os.fstat(fd)
        _require_regular(name, info.st_mode)
        if info.st_nlink > 1:
            raise SubmissionError(f"{name} is a hard link to another file: submit a copy of the file itself")
        chunks, size, cap = [], 0, size_cap(name)
        while size <= cap and (chunk := os.read(fd, cap + 1 - size)):
            chunks.append(chunk)
            size += len(chunk)
    if size > cap:
        raise SubmissionError(too_large(name))
    return b"".join(chunks)


@contextmanager
def _opened(fd: int) -> Iterator[int]:
    try:
        yield fd
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------- zips
def _read_zip(path: Path) -> dict[str, bytes]:
    """The student files among the zip's members at depth 1 or 2, each decompressed with a cap."""
    try:
        archive = zipfile.ZipFile(path)
    except UnicodeError:
        raise SubmissionError(f"{BAD_ZIP}: a file name in it is not valid UTF-8") from None
    except ZIP_ERRORS:
        raise SubmissionError(f"{BAD_ZIP}: it is not a zip file, or it is truncated or damaged") from None
    found: dict[str, bytes] = {}
    with archive:
        members = archive.infolist()
        if len(members) > MAX_ZIP_ENTRIES:
            raise SubmissionError(f"{BAD_ZIP}: it holds more than {MAX_ZIP_ENTRIES} entries: "
                                  f"submit only {', '.join(STUDENT_FILES)}")
        for info in members:
            name = _student_member(info.filename)
            if name is not None:
                mode = info.external_attr >> 16
                if stat.S_IFMT(mode):
                    _require_regular(name, mode)
                _require_new(found, name)
                found[name] = _read_member(archive, info, name)
    return found


def _student_member(member: str) -> str | None:
    """The student file a zip member stands for, or None if the grader ignores the member."""
    parts = member.split("/")
    if parts[-1] not in GRADED_FILES or any(part in IGNORED_FOLDERS for part in parts[:-1]):
        return None
    if member.startswith("/") or ".." in parts:
        raise SubmissionError(f"{parts[-1]} has an unsafe path in the zip (absolute or with '..'): "
                              "zip the files themselves")
    return parts[-1] if len(parts) <= 2 else None


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, name: str) -> bytes:
    """The member's contents, decompressed to at most its cap + 1 bytes whatever its declared size."""
    unsupported = f"{name} uses an unsupported zip feature: zip it again with the usual compression and no password"
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise SubmissionError(f"{BAD_ZIP}: {unsupported}")  # bzip2 and lzma decompress without a cap
    try:
        with archive.open(info) as member:
            data = member.read(size_cap(name) + 1)
    except NotImplementedError:
        reason = unsupported
    except RuntimeError:
        reason = f"{name} is encrypted: zip it again without a password"
    except UnicodeError:
        reason = "a file name in it is not valid UTF-8"
    except ZIP_ERRORS:
        reason = f"{name} is damaged (bad checksum or truncated data)"
    else:
        if len(data) > size_cap(name):
            raise SubmissionError(too_large(name))
        return data
    raise SubmissionError(f"{BAD_ZIP}: {reason}")


# ------------------------------------------------------------------------------------------- common
def _require_regular(name: str, mode: int) -> None:
    if not stat.S_ISREG(mode):
        what = next((kind for test, kind in KINDS if test(mode)), "not a regular file")
        raise SubmissionError(f"{name} is {what}: submit the file itself")


def _require_new(found: dict[str, bytes], name: str) -> None:
    if name in found:
        raise SubmissionError(f"{name} appears more than once in the submission, so which one to grade is "
                              "ambiguous: keep a single copy, at the top level or in one folder")
