from __future__ import annotations

import hashlib

from gtrefine import __version__
from gtrefine.io.provenance import bytes_sha256, code_version, file_sha256


def test_digests_are_sha256_of_the_bytes_read_in_chunks(tmp_path):
    data = bytes(range(256)) * 5000  # 1.28 MB: more than one read chunk
    path = tmp_path / "blob"
    path.write_bytes(data)
    expected = hashlib.sha256(data).hexdigest()
    assert file_sha256(path, chunk_bytes=4096) == expected == bytes_sha256(data)


def test_code_version_starts_with_the_package_version():
    version = code_version()
    assert version == __version__ or version.startswith(__version__ + "+")
    assert code_version("9.9.9").startswith("9.9.9")
