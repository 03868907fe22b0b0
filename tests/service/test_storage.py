"""Streaming upload parser: bounded memory, running byte limit, exact hash, nothing left behind."""
import asyncio

import psutil
import pytest

from service.api.errors import http_status
from service.ingest import IngestError
from service.storage import UploadTooLarge, commit_upload, receive_upload
from tests.factories import BOUNDARY, CHUNK, MULTIPART_CT, multipart_body

def _run(coro):
    return asyncio.run(coro)



def test_small_upload_round_trip(tmp_path):
    body, sha = multipart_body(3)
    up = _run(receive_upload(MULTIPART_CT, body, tmp_path / "tmp", limit=10 * CHUNK))
    assert up.size == 3 * CHUNK and up.sha256 == sha and up.fields == {"method": "m", "units": "mm"}
    assert up.path.read_bytes() == (bytes(range(256)) * (CHUNK // 256)) * 3
    assert up.path.name.startswith("tmp-") and up.path.suffix == ".npy"
    rel = commit_upload(up, tmp_path, case_pk=7)
    assert (tmp_path / rel).exists() and rel.parts[:2] == ("uploads", "7") and not list((tmp_path / "tmp").iterdir())


def test_memory_stays_bounded_while_streaming_64_mib(tmp_path):
    rss = []
    base = psutil.Process().memory_info().rss
    body, _ = multipart_body(64, rss=rss)
    up = _run(receive_upload(MULTIPART_CT, body, tmp_path / "tmp", limit=100 * CHUNK))
    assert up.size == 64 * CHUNK and up.path.stat().st_size == 64 * CHUNK
    growth = max(rss) - base
    assert growth < 16 * CHUNK, f"RSS grew by {growth / CHUNK:.1f} MiB for a 64 MiB upload"


def test_running_limit_aborts_and_removes_the_temp_file(tmp_path):
    body, _ = multipart_body(20)
    with pytest.raises(UploadTooLarge) as exc:
        _run(receive_upload(MULTIPART_CT, body, tmp_path / "tmp", limit=5 * CHUNK))
    assert http_status(exc.value) == 413
    assert list((tmp_path / "tmp").iterdir()) == []


def test_unknown_format_is_refused_before_anything_is_written(tmp_path):
    body, _ = multipart_body(2, filename="f.exe")
    with pytest.raises(IngestError) as exc:
        _run(receive_upload(MULTIPART_CT, body, tmp_path / "tmp", limit=5 * CHUNK))
    assert http_status(exc.value) == 415 and not (tmp_path / "tmp").exists()


def test_truncated_body_is_a_400(tmp_path):
    async def gen():
        yield (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"field\"; filename=\"f.npy\"\r\n\r\n").encode()
        yield b"\0" * 1000

    with pytest.raises(IngestError) as exc:
        _run(receive_upload(MULTIPART_CT, gen(), tmp_path / "tmp", limit=5 * CHUNK))
    assert http_status(exc.value) == 400 and list((tmp_path / "tmp").iterdir()) == []
