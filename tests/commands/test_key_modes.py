"""Every private key and secret the project makes is owner-only from its first byte, in an owner-only folder.

Each maker runs under ``umask 000`` (the most permissive a machine can have) while a thread watches
its folder; no private file, and not the folder, may be readable by group or others at any moment.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from mtf_grasp_app.commands.deploy_local import CERTS_SCRIPT, make_certificates, make_node_keys, write_new_file

DOCKER = CERTS_SCRIPT.parent
#: what the makers write that is meant to be public: certificates and public keys (0644, never writable)
PUBLIC_SUFFIXES = (".pub", ".crt", ".pem")
GROUP_OR_OTHERS = stat.S_IRWXG | stat.S_IRWXO


class FolderWatch(threading.Thread):
    """Polls a folder (which may not exist yet) and keeps every mode too open that it ever sees."""

    def __init__(self, folder: Path) -> None:
        super().__init__(daemon=True)
        self.folder, self.seen, self.too_open = folder, set(), []
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            self.look()

    def look(self) -> None:
        try:
            entries = [(self.folder, self.folder.lstat().st_mode), *((Path(e.path), e.stat(follow_symlinks=False)
                                                                       .st_mode) for e in os.scandir(self.folder))]
        except FileNotFoundError:  # not made yet, or a file replaced while listed
            return
        for path, mode in entries:
            self.seen.add(path.name)
            public = path != self.folder and path.suffix in PUBLIC_SUFFIXES
            allowed = stat.S_IWGRP | stat.S_IWOTH if public else GROUP_OR_OTHERS
            if mode & allowed:
                self.too_open.append(f"{path.name}: {stat.filemode(mode)}")


@contextmanager
def umask(mask: int) -> Iterator[None]:
    previous = os.umask(mask)
    try:
        yield
    finally:
        os.umask(previous)


def watched(folder: Path, make: Callable[[], object]) -> FolderWatch:
    """Run ``make`` under umask 000 while ``folder`` is watched; check the final modes too."""
    watch = FolderWatch(folder)
    watch.start()
    try:
        with umask(0):
            make()
    finally:
        watch.done.set()
        watch.join()
    watch.look()  # the final state, whatever the thread's last look saw
    assert watch.too_open == []
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    for path in folder.iterdir():
        expected = 0o644 if path.suffix in PUBLIC_SUFFIXES else 0o600
        assert stat.S_IMODE(path.stat().st_mode) == expected, path.name
    return watch


def test_deploy_local_node_keys(tmp_path: Path):
    folder = tmp_path / "keys"
    watch = watched(folder, lambda: make_node_keys(folder, [f"supernode-{i}" for i in range(4)]))
    assert {"supernode-0", "supernode-0.pub", "supernode-3"} <= watch.seen
    # made again over the first ones (a work folder reused): still owner-only, still no moment open
    watched(folder, lambda: make_node_keys(folder, ["supernode-0"]))


def test_a_new_file_ignores_the_umask_both_ways(tmp_path: Path):
    with umask(0):
        write_new_file(tmp_path / "secret", b"x")
    with umask(0o077):
        write_new_file(tmp_path / "public.pub", b"y", mode=0o644)
    assert stat.S_IMODE((tmp_path / "secret").stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "public.pub").stat().st_mode) == 0o644


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_deploy_local_certificates(tmp_path: Path):
    folder = tmp_path / "certs"
    watch = watched(folder, lambda: make_certificates(folder))
    assert {"ca.key", "server.key", "ca.crt", "server.pem"} <= watch.seen


def run_script(name: str, *args: str) -> None:
    subprocess.run(["bash", str(DOCKER / name), *args], check=True, capture_output=True, timeout=300,
                   env={**os.environ, "FORCE": "1"})


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_docker_certificates_script(tmp_path: Path):
    folder = tmp_path / "certs"
    watch = watched(folder, lambda: run_script("certs.sh", str(folder)))
    assert {"ca.key", "server.key"} <= watch.seen


@pytest.mark.skipif(shutil.which("ssh-keygen") is None, reason="ssh-keygen not installed")
def test_docker_node_keys_script(tmp_path: Path):
    folder = tmp_path / "keys"
    watch = watched(folder, lambda: run_script("node-keys.sh", str(folder), "3"))
    assert {"supernode-0", "supernode-2.pub"} <= watch.seen


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_docker_superexec_secrets_script(tmp_path: Path):
    folder = tmp_path / "secrets"
    watch = watched(folder, lambda: run_script("superexec-secrets.sh", str(folder), "3"))
    assert {"superexec-serverapp", "superexec-2"} <= watch.seen
