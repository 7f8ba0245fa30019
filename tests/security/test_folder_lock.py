"""Issue 24, case 6: the folder lock cannot be defeated and ``--force`` deletes only what taichi-cov wrote.

A manifest that lists the lock (or the manifest, or any name taichi-cov never writes) does not make
``--force`` delete it; a live lock survives; user files that merely look like our temp files or stale
lock renames stay; a lock holding an impossible pid (<= 0) or unreadable bytes is stale and taken over.
"""
from __future__ import annotations

import json
import os

import pytest

from taichi_cov.files.results import LOCK_NAME, MANIFEST_NAME, FolderLock, ResultsFolderError, remove_previous_run, \
    written_by_us


def test_a_manifest_listing_the_lock_cannot_make_force_delete_a_live_lock(tmp_path):
    out = tmp_path / "out"
    with FolderLock(out) as lock:
        (out / MANIFEST_NAME).write_text(json.dumps({"files": [LOCK_NAME, "summary.json", "notes.txt", MANIFEST_NAME,
                                                               f"{LOCK_NAME}.stale-1"]}))
        for name in ("summary.json", "notes.txt"):
            (out / name).write_text("x")
        removed = {p.name for p in remove_previous_run(out)}
        assert removed == {"summary.json"}
        assert (out / LOCK_NAME).exists() and (out / "notes.txt").exists()
        with pytest.raises(ResultsFolderError, match="in use by another taichi-cov command"):
            FolderLock(out).acquire()  # a second run still cannot share the folder
        assert json.loads((out / LOCK_NAME).read_text())["token"] == lock._token


def test_force_keeps_user_files_that_look_like_temp_files_or_stale_locks(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / MANIFEST_NAME).write_text(json.dumps({"files": ["summary.json"]}))
    ours = [".summary.json.k3j4h5g6.tmp", f"{LOCK_NAME}.stale-4242", f".{MANIFEST_NAME}.abcdefgh.tmp"]
    users = [".notes.tmp", ".my-draft.txt.abcdefgh.tmp", f"{LOCK_NAME}.stale-mine", f"{LOCK_NAME}.stale-1.bak"]
    for name in ours + users + ["summary.json"]:
        (out / name).write_text("x")
    removed = {p.name for p in remove_previous_run(out)}
    assert removed == set(ours) | {"summary.json"}
    assert sorted(p.name for p in out.iterdir()) == sorted(users)


def test_only_names_taichi_cov_writes_are_ours():
    assert written_by_us("coverage.npz") and written_by_us("agents.gif") and written_by_us("my-run.gif")
    for name in (LOCK_NAME, MANIFEST_NAME, f"{LOCK_NAME}.stale-1", "notes.txt", "../summary.json", ".hidden.gif",
                 "data.npz", "", ".", ".."):
        assert not written_by_us(name), name


@pytest.mark.parametrize("content", [b'{"pid": -1, "host": "%s", "started": null}',
                                     b'{"pid": 0, "host": "%s", "started": null}', b"\xff\xfe\x00garbage\x80"])
def test_an_impossible_or_unreadable_lock_is_stale(tmp_path, content):
    import socket

    out = tmp_path / "out"
    out.mkdir()
    lock = out / LOCK_NAME
    lock.write_bytes(content.replace(b"%s", socket.gethostname().encode()) if b"%s" in content else content)
    notices = []
    with FolderLock(out, notice=notices.append):  # fresh (mtime now) and still taken over at once
        rec = json.loads(lock.read_text())
        assert rec["pid"] == os.getpid()
    assert notices and "took over a stale lock" in notices[0]
    assert not lock.exists()
