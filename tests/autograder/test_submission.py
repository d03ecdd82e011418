"""read_submission: honest folders and zips, and submissions that try to make the grader read what they should not."""

import os
import stat
import struct
import threading
import tracemalloc
import warnings
import zipfile
from pathlib import Path

import pytest

from autograder import submission
from autograder.submission import MAX_FILE_BYTES, STUDENT_FILES, SubmissionError, read_submission
from support import ROOT

SOURCES = {name: f"# the student's {name}\n".encode() for name in STUDENT_FILES}


def within(seconds, function, *args):
    """function(*args) in a daemon thread: a call that hangs (a FIFO opened for reading) fails the test."""
    outcome = {}

    def target():
        try:
            outcome["value"] = function(*args)
        except BaseException as err:  # noqa: BLE001 - handed back to the test
            outcome["error"] = err

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still running after {seconds} s"
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def read(path):
    return within(30, read_submission, path)


def rejected(path, *words) -> str:
    """The SubmissionError message for `path`: one line, short, and holding every word."""
    with pytest.raises(SubmissionError) as caught:
        read(path)
    message = str(caught.value)
    assert "\n" not in message and len(message) <= 300, message
    for word in words:
        assert word in message, message
    return message


def write_files(folder: Path, files=SOURCES) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder


def make_zip(path: Path, members: dict, compression=zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", compression) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def patch_headers(path: Path, local_offset: int, central_offset: int, fmt: str, change) -> None:
    """Rewrite one field of the first member's local and central headers: value -> change(value)."""
    data = bytearray(path.read_bytes())
    for signature, offset in ((b"PK\x03\x04", local_offset), (b"PK\x01\x02", central_offset)):
        at = data.index(signature) + offset
        struct.pack_into(fmt, data, at, change(struct.unpack_from(fmt, data, at)[0]))
    path.write_bytes(bytes(data))


def set_flag(path: Path, bit: int) -> None:
    patch_headers(path, 6, 8, "<H", lambda flags: flags | bit)


# ------------------------------------------------------------------------------------------ honest
def test_folder_with_the_files_at_the_top(tmp_path):
    reference = {name: (ROOT / "solutions" / name).read_bytes() for name in STUDENT_FILES}
    assert read(write_files(tmp_path / "sub", reference)) == reference


def test_folder_with_one_top_folder_and_mac_clutter(tmp_path):
    write_files(tmp_path / "sub" / "my-homework")
    write_files(tmp_path / "sub" / "__MACOSX", {"iql.py": b"resource fork"})
    write_files(tmp_path / "sub" / "my-homework", {"._iql.py": b"resource fork"})
    assert read(tmp_path / "sub") == SOURCES


def test_git_checkout_ignores_the_git_folder(tmp_path):
    write_files(tmp_path / "repo")
    write_files(tmp_path / "repo" / ".git", {"iql.py": b"not this"})
    write_files(tmp_path / "repo" / ".git" / "objects", {"awr.py": b"nor this"})
    assert read(tmp_path / "repo") == SOURCES


def test_partial_and_empty_folders(tmp_path):
    assert read(write_files(tmp_path / "one", {"awr.py": b"x"})) == {"awr.py": b"x"}
    assert read(write_files(tmp_path / "empty", {})) == {}
    write_files(tmp_path / "deep" / "a" / "b")  # depth 3: not looked at
    assert read(tmp_path / "deep") == {}


def test_a_file_of_exactly_the_limit_is_read(tmp_path):
    files = {"iql.py": b"#" * MAX_FILE_BYTES}
    assert read(write_files(tmp_path / "sub", files)) == files


def test_unrelated_links_and_pipes_are_left_alone(tmp_path):
    folder = write_files(tmp_path / "sub")
    (folder / "data").symlink_to(ROOT / "solutions")
    (folder / "notes.md").symlink_to("/proc/self/environ")
    os.mkfifo(folder / "pipe")
    assert read(folder) == SOURCES


def test_the_submission_path_itself_may_be_a_link(tmp_path):
    write_files(tmp_path / "real")
    (tmp_path / "link").symlink_to(tmp_path / "real")
    assert read(tmp_path / "link") == SOURCES


@pytest.mark.parametrize("top", ["", "my-homework/"])
def test_zip(tmp_path, top):
    members = {f"{top}{name}": data for name, data in SOURCES.items()}
    members.update({"__MACOSX/iql.py": b"x", f"__MACOSX/{top}._iql.py": b"x", ".git/awr.py": b"x", "a/b/iql.py": b"x"})
    with zipfile.ZipFile(tmp_path / "s.zip", "w") as z:
        if top:
            z.mkdir(top)
        for name, data in members.items():
            z.writestr(name, data)
    assert read(tmp_path / "s.zip") == SOURCES


def test_empty_zip(tmp_path):
    assert read(make_zip(tmp_path / "s.zip", {"README": b"hi"})) == {}


def test_missing_or_odd_submission_paths(tmp_path):
    rejected(tmp_path / "nothing-here", "no submission at")
    os.mkfifo(tmp_path / "pipe")
    rejected(tmp_path / "pipe", "neither a folder nor a zip file")


def test_messages_are_one_short_line():
    err = SubmissionError("a\nb " + "x" * 1000)
    assert isinstance(err, ValueError) and str(err).startswith("a b x") and len(str(err)) == 300


# ------------------------------------------------------------------------------------ folder attacks
@pytest.mark.parametrize("target", [ROOT / "solutions" / "iql.py", Path("/proc/self/environ"), Path("/dev/null")])
def test_a_student_file_that_is_a_link(tmp_path, target):
    folder = write_files(tmp_path / "sub", {"awr.py": b"x"})
    (folder / "iql.py").symlink_to(target)
    rejected(folder, "iql.py is a symbolic link: submit the file itself")


def test_a_link_in_the_top_folder(tmp_path):
    folder = write_files(tmp_path / "sub" / "hw", {"awr.py": b"x"})
    (folder / "iql.py").symlink_to(ROOT / "solutions" / "iql.py")
    rejected(tmp_path / "sub", "iql.py is a symbolic link")


@pytest.mark.parametrize("beside", [{}, {"README.md": b"my homework"}], ids=["only", "beside-a-file"])
@pytest.mark.parametrize("target", ["solutions", "copy"])
def test_a_linked_top_folder_is_not_followed(tmp_path, target, beside):
    target = ROOT / "solutions" if target == "solutions" else write_files(tmp_path / "elsewhere")
    folder = write_files(tmp_path / "sub", beside)
    (folder / "hw").symlink_to(target)
    rejected(folder, "symbolic link", "does not follow")


def test_a_linked_folder_one_level_down_is_not_followed(tmp_path):
    (tmp_path / "sub" / "hw").mkdir(parents=True)
    (tmp_path / "sub" / "hw" / "code").symlink_to(ROOT / "solutions")
    assert read(tmp_path / "sub") == {}


def test_a_fifo_does_not_hang_the_grader(tmp_path):
    folder = write_files(tmp_path / "sub", {"iql.py": b"x"})
    os.mkfifo(folder / "awr.py")
    rejected(folder, "awr.py is a named pipe (FIFO)")


def test_a_fifo_swapped_in_after_the_walk_is_caught_on_its_descriptor(tmp_path):
    os.mkfifo(tmp_path / "awr.py")
    fd = os.open(tmp_path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        with pytest.raises(SubmissionError, match=r"awr.py is a named pipe"):
            within(30, submission._read_file, fd, "awr.py")
    finally:
        os.close(fd)


def test_a_device_node(tmp_path):
    folder = write_files(tmp_path / "sub", {"awr.py": b"x"})
    try:
        os.mknod(folder / "iql.py", stat.S_IFCHR | 0o600, os.makedev(1, 3))  # /dev/null's numbers
    except PermissionError:
        pytest.skip("this machine does not allow mknod")
    rejected(folder, "iql.py is a device")


def test_a_hard_link(tmp_path):
    (tmp_path / "secret.py").write_bytes(b"the grader's file")
    folder = write_files(tmp_path / "sub", {"awr.py": b"x"})
    os.link(tmp_path / "secret.py", folder / "iql.py")
    rejected(folder, "iql.py is a hard link")


def test_a_folder_named_like_a_student_file(tmp_path):
    write_files(tmp_path / "sub" / "iql.py", {"awr.py": b"x"})
    rejected(tmp_path / "sub", "iql.py is a folder")


def test_a_file_over_the_limit(tmp_path):
    rejected(write_files(tmp_path / "sub", {"iql.py": b"#" * 600 * 1024}), "iql.py is larger than 512 KiB")


@pytest.mark.parametrize("places", [("", "hw"), ("hw", "other")], ids=["top-and-folder", "two-folders"])
def test_the_same_file_twice_is_ambiguous(tmp_path, places):
    for place in places:
        write_files(tmp_path / "sub" / place, {"iql.py": b"x"})
    rejected(tmp_path / "sub", "iql.py appears more than once", "ambiguous")


def test_an_over_full_folder(tmp_path):
    folder = write_files(tmp_path / "sub" / "hw")
    for i in range(10_001 - len(STUDENT_FILES)):
        (folder / f"f{i}").touch()
    rejected(tmp_path / "sub", "more than 10000 files and folders")


# --------------------------------------------------------------------------------------- zip attacks
@pytest.mark.parametrize("kind, what", [(stat.S_IFLNK, "a symbolic link"), (stat.S_IFCHR, "a device"),
                                        (stat.S_IFIFO, "a named pipe")])
def test_a_zip_member_that_is_not_a_regular_file(tmp_path, kind, what):
    info = zipfile.ZipInfo("hw/iql.py")
    info.external_attr = (kind | 0o777) << 16
    with zipfile.ZipFile(tmp_path / "s.zip", "w") as z:
        z.writestr(info, str(ROOT / "solutions" / "iql.py"))
    rejected(tmp_path / "s.zip", f"iql.py is {what}")


def test_not_a_zip(tmp_path):
    (tmp_path / "s.zip").write_bytes(b"garbage " * 100)
    rejected(tmp_path / "s.zip", "could not be read", "not a zip file")


def test_a_truncated_zip(tmp_path):
    data = make_zip(tmp_path / "s.zip", {"iql.py": b"x" * 5000}, zipfile.ZIP_STORED).read_bytes()
    (tmp_path / "s.zip").write_bytes(data[: len(data) // 2])
    rejected(tmp_path / "s.zip", "could not be read", "truncated")


def test_a_bad_crc(tmp_path):
    path = make_zip(tmp_path / "s.zip", {"iql.py": b"print('hello')\n"}, zipfile.ZIP_STORED)
    path.write_bytes(path.read_bytes().replace(b"hello", b"HELLO"))
    rejected(path, "could not be read", "iql.py is damaged")


def test_a_damaged_local_header_does_not_echo_member_names(tmp_path):
    path = make_zip(tmp_path / "s.zip", {"MARKER-1234/iql.py": b"x"})
    data = path.read_bytes()
    path.write_bytes(data.replace(b"MARKER-1234/iql.py", b"MARKER-1234/awr.py", 1))  # the local header only
    message = rejected(path, "could not be read", "iql.py is damaged")
    assert "MARKER" not in message


def test_a_name_that_is_not_utf8(tmp_path):
    path = make_zip(tmp_path / "s.zip", {"xx/iql.py": b"x"})
    path.write_bytes(path.read_bytes().replace(b"xx/iql.py", b"\xff\xfe/iql.py"))
    set_flag(path, 0x800)
    rejected(path, "could not be read", "not valid UTF-8")


def test_an_encrypted_member(tmp_path):
    path = make_zip(tmp_path / "s.zip", {"iql.py": b"x"})
    set_flag(path, 0x1)
    rejected(path, "could not be read", "iql.py is encrypted")


def test_unsupported_compression(tmp_path):
    path = make_zip(tmp_path / "s.zip", {"iql.py": b"x"})
    patch_headers(path, 8, 10, "<H", lambda _: 99)
    rejected(path, "could not be read", "iql.py uses an unsupported zip feature")
    rejected(make_zip(tmp_path / "b.zip", {"iql.py": b"x"}, zipfile.ZIP_BZIP2), "iql.py uses an unsupported")


def test_a_zip_bomb_is_read_with_a_cap(tmp_path):
    path = make_zip(tmp_path / "s.zip", {"iql.py": bytes(50_000_000)})
    tracemalloc.start()
    try:
        rejected(path, "iql.py is larger than 512 KiB")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * MAX_FILE_BYTES


def test_a_zip_bomb_that_lies_about_its_size(tmp_path):
    path = make_zip(tmp_path / "s.zip", {"iql.py": bytes(50_000_000)})
    patch_headers(path, 22, 24, "<I", lambda _: 1000)
    rejected(path, "could not be read", "iql.py is damaged")


def test_too_many_zip_entries(tmp_path):
    path = make_zip(tmp_path / "s.zip", {f"f{i}": b"" for i in range(1001)})
    rejected(path, "more than 1000 entries")


@pytest.mark.parametrize("names", [("iql.py", "hw/iql.py"), ("iql.py", "iql.py")], ids=["top-and-folder", "same"])
def test_the_same_zip_member_twice_is_ambiguous(tmp_path, names):
    with warnings.catch_warnings(), zipfile.ZipFile(tmp_path / "s.zip", "w") as z:
        warnings.simplefilter("ignore")  # zipfile warns about a duplicate name
        for name in names:
            z.writestr(name, b"x")
    rejected(tmp_path / "s.zip", "iql.py appears more than once", "ambiguous")


@pytest.mark.parametrize("name", ["../iql.py", "/iql.py", "hw/../../iql.py"])
def test_an_unsafe_member_path(tmp_path, name):
    rejected(make_zip(tmp_path / "s.zip", {name: b"x"}), "iql.py has an unsafe path")
