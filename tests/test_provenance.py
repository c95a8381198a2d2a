from __future__ import annotations

import hashlib
import subprocess
from pathlib import Path

import pytest

from gtrefine import __version__
from gtrefine.io import provenance
from gtrefine.io.provenance import bytes_sha256, code_version, file_sha256

REPO = Path(__file__).parents[1]


def test_digests_are_sha256_of_the_bytes_read_in_chunks(tmp_path):
    data = bytes(range(256)) * 5000  # 1.28 MB: more than one read chunk
    path = tmp_path / "blob"
    path.write_bytes(data)
    expected = hashlib.sha256(data).hexdigest()
    assert file_sha256(path, chunk_bytes=4096) == expected == bytes_sha256(data)


def _git(*args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(REPO), *args], capture_output=True, text=True, check=True
    ).stdout.strip()


def test_code_version_names_the_checkouts_commit_and_whether_it_is_dirty():
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    version, _, commit = code_version("9.9.9").partition("+")
    assert version == "9.9.9" and commit, code_version("9.9.9")
    dirty = commit.endswith("-dirty")
    short = commit.removesuffix("-dirty").rpartition("-g")[2]  # "v1.0-3-gabc1234" or "abc1234"
    assert len(short) >= 7 and _git("rev-parse", "HEAD").startswith(short)
    assert dirty == bool(_git("status", "--porcelain", "--untracked-files=no"))


def test_code_version_is_the_bare_version_without_git(monkeypatch):
    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(provenance.subprocess, "run", no_git)
    assert code_version() == __version__
