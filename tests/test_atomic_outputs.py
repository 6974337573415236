"""AtomicOutputs: the files of one command appear together or not at all, and never leave
temporaries behind; OS errors name the destination and the option."""

import errno
import os

import pytest

from sspn_ops.completion import atomic_outputs
from sspn_ops.completion.atomic_outputs import AtomicOutputs


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_all_appear_at_commit_and_nothing_else(tmp_path):
    a, b = tmp_path / "a.png", tmp_path / "b.npy"
    with AtomicOutputs({a: "--out", b: "--out"}) as out:
        out.write(a, b"A")
        out.write(b, b"B")
        assert not a.exists() and not b.exists()  # only the temporaries so far
        assert out.commit() == [a, b]
    assert _names(tmp_path) == ["a.png", "b.npy"] and a.read_bytes() == b"A" and b.read_bytes() == b"B"


def test_a_failure_between_writes_leaves_nothing(tmp_path, monkeypatch):
    a, b = tmp_path / "a.png", tmp_path / "b.npy"
    calls = []
    real = atomic_outputs.write_file

    def second_fails(path, data):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, data)

    monkeypatch.setattr(atomic_outputs, "write_file", second_fails)
    with pytest.raises(OSError, match=r"cannot write --out '.*b\.npy': No space left on device") as info:
        with AtomicOutputs({a: "--out", b: "--out"}) as out:
            out.write(a, b"A")
            out.write(b, b"B")
            out.commit()
    assert info.value.errno == errno.ENOSPC
    assert _names(tmp_path) == []


def test_existing_files_survive_a_failed_run_and_a_failed_rename(tmp_path, monkeypatch):
    a, b = tmp_path / "a.png", tmp_path / "b.npy"
    a.write_bytes(b"old A")
    b.write_bytes(b"old B")
    with pytest.raises(RuntimeError, match="the work failed"):
        with AtomicOutputs([a, b]) as out:
            out.write(a, b"new A")
            raise RuntimeError("the work failed")
    assert (a.read_bytes(), b.read_bytes()) == (b"old A", b"old B") and _names(tmp_path) == ["a.png", "b.npy"]
    # the second rename fails: the first is put back
    real = os.replace

    def second_rename_fails(src, dst):
        if str(dst) == str(b):
            raise PermissionError(errno.EACCES, "Permission denied")
        real(src, dst)

    monkeypatch.setattr(atomic_outputs.os, "replace", second_rename_fails)
    with pytest.raises(PermissionError, match="cannot write 'b.npy'|cannot write '.*b.npy': Permission denied"):
        with AtomicOutputs([a, b]) as out:
            out.write(a, b"new A")
            out.write(b, b"new B")
            out.commit()
    assert (a.read_bytes(), b.read_bytes()) == (b"old A", b"old B") and _names(tmp_path) == ["a.png", "b.npy"]


def test_new_files_are_removed_when_a_rename_fails(tmp_path, monkeypatch):
    a, b = tmp_path / "a.png", tmp_path / "b.npy"
    real = os.replace
    monkeypatch.setattr(
        atomic_outputs.os,
        "replace",
        lambda s, d: (_ for _ in ()).throw(OSError(5, "I/O error")) if d == b else real(s, d),
    )
    with pytest.raises(OSError, match="I/O error"):
        with AtomicOutputs([a, b]) as out:
            out.write(a, b"A")
            out.write(b, b"B")
            out.commit()
    assert _names(tmp_path) == []


@pytest.mark.parametrize(
    "make,path,error,message",
    [
        (lambda t: None, "no/such/x.png", FileNotFoundError, r"the folder '.*no/such' does not exist"),
        (lambda t: (t / "f").write_text("x"), "f/x.png", NotADirectoryError, r"'.*f' is a file, not a folder"),
        (lambda t: (t / "d.png").mkdir(), "d.png", IsADirectoryError, "it is a folder; give a file name"),
    ],
)
def test_bad_destinations_fail_at_once_with_the_option(tmp_path, make, path, error, message):
    make(tmp_path)
    before = _names(tmp_path)
    with pytest.raises(error, match=f"cannot write --out '.*{path}': {message}"):
        AtomicOutputs({tmp_path / path: "--out"})
    assert _names(tmp_path) == before


def test_a_read_only_folder_fails_at_once(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("running as root: file permissions are not enforced (the other bad destinations are tested)")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(PermissionError, match=r"cannot write --out '.*x\.png': Permission denied"):
            AtomicOutputs({ro / "x.png": "--out"})
    finally:
        ro.chmod(0o700)


def test_one_bad_destination_removes_the_others_reservations(tmp_path):
    (tmp_path / "d.png").mkdir()
    with pytest.raises(IsADirectoryError):
        AtomicOutputs([tmp_path / "a.png", tmp_path / "d.png"])
    assert _names(tmp_path) == ["d.png"]


def test_permissions_symlinks_and_devices(tmp_path):
    old = tmp_path / "old.png"
    old.write_bytes(b"x")
    old.chmod(0o640)
    with AtomicOutputs([old, tmp_path / "new.png"]) as out:
        out.write(old, b"y")
        out.write(tmp_path / "new.png", b"z")
        out.commit()
    umask = os.umask(0)
    os.umask(umask)
    assert old.stat().st_mode & 0o777 == 0o640  # a replaced file keeps its permissions
    assert (tmp_path / "new.png").stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would make it
    (tmp_path / "real").mkdir()
    link = tmp_path / "link.png"
    link.symlink_to(tmp_path / "real" / "target.png")
    with AtomicOutputs([link]) as out:
        out.write(link, b"via link")
        out.commit()
    assert link.is_symlink() and (tmp_path / "real" / "target.png").read_bytes() == b"via link"
    if os.path.exists("/dev/null"):
        with AtomicOutputs(["/dev/null"]) as out:  # written directly, never renamed over
            out.write("/dev/null", b"gone")
            out.commit()
        assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")


def test_commit_needs_every_file_written(tmp_path):
    with pytest.raises(RuntimeError, match="never written"):
        with AtomicOutputs([tmp_path / "a", tmp_path / "b"]) as out:
            out.write(tmp_path / "a", b"A")
            out.commit()
    assert _names(tmp_path) == []
    with pytest.raises(KeyError, match="not one of the outputs"):
        with AtomicOutputs([tmp_path / "a"]) as out:
            out.write(tmp_path / "zzz", b"")
    assert _names(tmp_path) == []
