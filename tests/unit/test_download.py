"""skimo_cli.data.download against loopback HTTP servers (no internet needed).

The fixture server on 127.0.0.1 imitates what matters of the real world: a plain file host with
Range support, one that ignores Range, one that drops the connection halfway, Google Drive's
confirmation flows (today's download form; the older cookie and ``confirm=`` link), a Drive page
that offers no way on, and a 404.
"""

from __future__ import annotations

import hashlib
import http.server
import socket
import threading
import time
import urllib.parse
from pathlib import Path

import pytest

from skimo_cli.data import download as dl
from skimo_cli.errors import DownloadError

PAYLOAD = bytes(range(256)) * 40 + b"tail"  # 10 KiB + 4: several chunks at chunk_size=1000
PAYLOAD_SHA = hashlib.sha256(PAYLOAD).hexdigest()
DRIVE_ID = "abcDEF123_-x"
UUID = "5b7f-uuid-42"
COOKIE_TOKEN = "Tk3n_cookie"
LINK_TOKEN = "Tk3n_link"
ALTERNATIVES = "use `--from FILE` with a copy of the file, or `--source generate`"

FORM_PAGE = f"""<!DOCTYPE html><html><head><title>Google Drive - Virus scan warning</title></head>
<body><p>Google Drive can't scan this file for viruses.</p>
<form id="download-form" action="/download" method="get">
<input type="submit" id="uc-download-link" value="Download anyway"/>
<input type="hidden" name="id" value="{DRIVE_ID}">
<input type="hidden" name="export" value="download">
<input type="hidden" name="confirm" value="t">
<input type="hidden" name="uuid" value="{UUID}">
</form></body></html>"""

QUOTA_PAGE = """<html><head><title>Google Drive - Quota exceeded</title></head><body>
<p>Too many users have viewed or downloaded this file recently. Please try again later.</p>
</body></html>"""


class _Handler(http.server.BaseHTTPRequestHandler):
    """Routes by the first path segment; records every request on the server."""

    def log_message(self, format: str, *args: object) -> None:  # keep pytest output clean
        pass

    def do_GET(self) -> None:
        url = urllib.parse.urlsplit(self.path)
        query = dict(urllib.parse.parse_qsl(url.query))
        srv = self.server
        srv.requests.append(
            {
                "path": url.path,
                "query": query,
                "range": self.headers.get("Range"),
                "cookie": self.headers.get("Cookie") or "",
            }
        )
        route = url.path.strip("/").split("/")[0]
        if route == "file":
            self._send_file(PAYLOAD)
        elif route == "norange":
            self._send_file(PAYLOAD, ranges=False)
        elif route == "flaky":
            srv.flaky_calls += 1
            if srv.flaky_calls == 1:
                self._send_file(PAYLOAD, cut_at=len(PAYLOAD) // 2)
            else:
                self._send_file(PAYLOAD)
        elif route == "download":  # today's Drive: a form page, then the file
            if query.get("confirm") == "t" and query.get("uuid") == UUID:
                self._send_file(PAYLOAD)
            else:
                self._send_html(FORM_PAGE)
        elif route == "uc-cookie":  # older Drive: a download_warning cookie holds the token
            if query.get("confirm") == COOKIE_TOKEN and COOKIE_TOKEN in self.headers.get(
                "Cookie", ""
            ):
                self._send_file(PAYLOAD)
            else:
                self._send_html(
                    "<html><body>This file is too big to scan.</body></html>",
                    cookie=f"download_warning_13058_{DRIVE_ID}={COOKIE_TOKEN}; Path=/",
                )
        elif route == "uc-link":  # older Drive: a "Download anyway" link carries confirm=
            if query.get("confirm") == LINK_TOKEN:
                self._send_file(PAYLOAD)
            else:
                self._send_html(
                    '<html><body><a id="uc-download-link" '
                    f'href="/uc-link?export=download&amp;confirm={LINK_TOKEN}&amp;id={DRIVE_ID}">'
                    "Download anyway</a></body></html>"
                )
        elif route == "quota":
            self._send_html(QUOTA_PAGE)
        elif route == "pageloop":
            self._send_html(FORM_PAGE.replace('action="/download"', 'action="/pageloop"'))
        elif route == "badaction":
            self._send_html(FORM_PAGE.replace('action="/download"', 'action="file:///etc/passwd"'))
        else:
            self.send_error(404, "Not Found")

    def _send_html(self, page: str, cookie: str | None = None) -> None:
        body = page.encode("utf-8")
        self.send_response(200)
        self.send_header("Content-Type", "text/html; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        if cookie:
            self.send_header("Set-Cookie", cookie)
        self.end_headers()
        self.wfile.write(body)

    def _send_file(self, data: bytes, *, ranges: bool = True, cut_at: int | None = None) -> None:
        start = 0
        header = self.headers.get("Range")
        if ranges and header and header.startswith("bytes="):
            first = header[len("bytes=") :].split("-")[0]
            start = int(first)
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        self.send_header("Content-Type", "application/octet-stream")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body if cut_at is None else body[:cut_at])
        self.wfile.flush()
        self.close_connection = True


@pytest.fixture()
def server(monkeypatch: pytest.MonkeyPatch):
    """A threaded HTTP server on 127.0.0.1 (port 0); yields it with ``base`` and ``requests``."""
    for var in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.daemon_threads = True
    srv.requests = []
    srv.flaky_calls = 0
    srv.base = f"http://127.0.0.1:{srv.server_address[1]}"
    thread = threading.Thread(target=srv.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield srv
    finally:
        srv.shutdown()
        srv.server_close()
        thread.join(timeout=5)


def _part(dest: Path) -> Path:
    return dest.with_name(dest.name + ".part")


# --------------------------------------------------------------------------- plain downloads


def test_plain_download_returns_sha_and_reports_progress(server, tmp_path: Path) -> None:
    dest = tmp_path / "sub" / "data.gz"
    calls: list[tuple[int, int | None]] = []
    digest = dl.download(
        f"{server.base}/file/data.gz",
        dest,
        expected_sha256=PAYLOAD_SHA.upper(),
        progress=lambda done, total: calls.append((done, total)),
        chunk_size=1000,
    )
    assert digest == PAYLOAD_SHA
    assert dest.read_bytes() == PAYLOAD
    assert not _part(dest).exists()
    assert calls[0] == (0, len(PAYLOAD)) and calls[-1] == (len(PAYLOAD), len(PAYLOAD))
    assert len(calls) > 5
    assert server.requests[0]["range"] is None


def test_existing_part_is_resumed_with_range(server, tmp_path: Path) -> None:
    dest = tmp_path / "data.gz"
    _part(dest).write_bytes(PAYLOAD[:3000])
    assert dl.download(f"{server.base}/file/data.gz", dest) == PAYLOAD_SHA
    assert dest.read_bytes() == PAYLOAD
    assert server.requests[-1]["range"] == "bytes=3000-"


def test_server_ignoring_range_restarts_from_zero(server, tmp_path: Path) -> None:
    dest = tmp_path / "data.gz"
    _part(dest).write_bytes(b"stale bytes that must not survive")
    assert dl.download(f"{server.base}/norange/data.gz", dest) == PAYLOAD_SHA
    assert dest.read_bytes() == PAYLOAD
    assert server.requests[-1]["range"] == "bytes=33-"


def test_416_with_complete_part_finishes_without_body(server, tmp_path: Path) -> None:
    dest = tmp_path / "data.gz"
    _part(dest).write_bytes(PAYLOAD)
    assert dl.download(f"{server.base}/file/data.gz", dest) == PAYLOAD_SHA
    assert dest.read_bytes() == PAYLOAD
    assert len(server.requests) == 1


def test_416_with_oversized_part_restarts(server, tmp_path: Path) -> None:
    dest = tmp_path / "data.gz"
    _part(dest).write_bytes(PAYLOAD + b"junk at the end")
    assert dl.download(f"{server.base}/file/data.gz", dest) == PAYLOAD_SHA
    assert dest.read_bytes() == PAYLOAD
    assert [r["range"] for r in server.requests] == [f"bytes={len(PAYLOAD) + 15}-", None]


def test_dropped_connection_keeps_part_and_second_call_resumes(server, tmp_path: Path) -> None:
    dest = tmp_path / "data.gz"
    url = f"{server.base}/flaky/data.gz"
    with pytest.raises(DownloadError) as err:
        dl.download(url, dest, chunk_size=1000, alternatives=ALTERNATIVES)
    msg = err.value.message
    assert url in msg and "run the same command again to resume" in msg and "\n" not in msg
    assert not dest.exists()
    half = len(PAYLOAD) // 2
    assert _part(dest).read_bytes() == PAYLOAD[:half]

    assert dl.download(url, dest, expected_sha256=PAYLOAD_SHA) == PAYLOAD_SHA
    assert server.requests[-1]["range"] == f"bytes={half}-"
    assert dest.read_bytes() == PAYLOAD
    assert not _part(dest).exists()


def test_checksum_mismatch_leaves_nothing(server, tmp_path: Path) -> None:
    dest = tmp_path / "data.gz"
    wrong = "0" * 64
    with pytest.raises(DownloadError) as err:
        dl.download(f"{server.base}/file/data.gz", dest, expected_sha256=wrong)
    assert wrong in err.value.message and PAYLOAD_SHA in err.value.message
    assert not dest.exists() and not _part(dest).exists()
    assert list(tmp_path.iterdir()) == []


def test_checksum_mismatch_does_not_touch_an_existing_dest(server, tmp_path: Path) -> None:
    dest = tmp_path / "data.gz"
    dest.write_bytes(b"previous good copy")
    with pytest.raises(DownloadError):
        dl.download(f"{server.base}/file/data.gz", dest, expected_sha256="f" * 64)
    assert dest.read_bytes() == b"previous good copy"


def test_http_error_names_status_and_url(server, tmp_path: Path) -> None:
    url = f"{server.base}/missing/data.gz"
    with pytest.raises(DownloadError) as err:
        dl.download(url, tmp_path / "data.gz")
    assert "HTTP 404" in err.value.message and url in err.value.message
    assert not (tmp_path / "data.gz").exists()


def test_non_http_urls_are_refused(tmp_path: Path) -> None:
    with pytest.raises(DownloadError, match="refusing to download from a file URL"):
        dl.download("file:///etc/hostname", tmp_path / "x")


# --------------------------------------------------------------------------- Google Drive


def test_gdrive_url_forms_and_base_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(dl.GDRIVE_BASE_ENV, raising=False)
    assert dl.gdrive_url(DRIVE_ID) == (
        f"https://drive.usercontent.google.com/download?id={DRIVE_ID}&export=download"
    )
    monkeypatch.setenv(dl.GDRIVE_BASE_ENV, "http://127.0.0.1:9/")
    assert dl.gdrive_url(DRIVE_ID) == f"http://127.0.0.1:9/download?id={DRIVE_ID}&export=download"
    assert dl.gdrive_url(DRIVE_ID, base_url="http://h").startswith("http://h/download?")
    with pytest.raises(ValueError):
        dl.gdrive_url("bad id&x=1")


def test_drive_download_form_is_submitted(server, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(dl.GDRIVE_BASE_ENV, server.base)
    dest = tmp_path / "maze.gz"
    assert dl.download(dl.gdrive_url(DRIVE_ID), dest) == PAYLOAD_SHA
    assert dest.read_bytes() == PAYLOAD
    first, second = server.requests
    assert "confirm" not in first["query"]
    assert second["query"] == {"id": DRIVE_ID, "export": "download", "confirm": "t", "uuid": UUID}


def test_drive_form_flow_keeps_resuming(server, tmp_path: Path) -> None:
    dest = tmp_path / "maze.gz"
    _part(dest).write_bytes(PAYLOAD[:5000])
    assert dl.download(dl.gdrive_url(DRIVE_ID, base_url=server.base), dest) == PAYLOAD_SHA
    assert [r["range"] for r in server.requests] == ["bytes=5000-", "bytes=5000-"]


def test_drive_cookie_token(server, tmp_path: Path) -> None:
    dest = tmp_path / "kitchen.gz"
    url = f"{server.base}/uc-cookie?export=download&id={DRIVE_ID}"
    assert dl.download(url, dest) == PAYLOAD_SHA
    second = server.requests[1]
    assert second["query"]["confirm"] == COOKIE_TOKEN and second["query"]["id"] == DRIVE_ID
    assert COOKIE_TOKEN in second["cookie"]


def test_drive_confirm_link(server, tmp_path: Path) -> None:
    dest = tmp_path / "calvin.gz"
    url = f"{server.base}/uc-link?export=download&id={DRIVE_ID}"
    assert dl.download(url, dest) == PAYLOAD_SHA
    assert server.requests[1]["query"] == {
        "export": "download",
        "confirm": LINK_TOKEN,
        "id": DRIVE_ID,
    }


def test_drive_page_without_token_is_a_clear_error(server, tmp_path: Path) -> None:
    dest = tmp_path / "maze.gz"
    url = f"{server.base}/quota?id={DRIVE_ID}"
    with pytest.raises(DownloadError) as err:
        dl.download(url, dest, alternatives=ALTERNATIVES)
    msg = err.value.message
    assert url in msg and "web page instead of the file" in msg and "quota" in msg
    assert "Quota exceeded" in msg and ALTERNATIVES in msg and "\n" not in msg
    assert not dest.exists() and not _part(dest).exists()


def test_drive_page_loop_gives_up(server, tmp_path: Path) -> None:
    with pytest.raises(DownloadError, match="kept returning a confirmation page"):
        dl.download(f"{server.base}/pageloop?id={DRIVE_ID}", tmp_path / "maze.gz")
    assert len(server.requests) == 4


def test_drive_form_pointing_at_a_local_file_is_refused(server, tmp_path: Path) -> None:
    with pytest.raises(DownloadError, match="refusing to download from a file URL"):
        dl.download(f"{server.base}/badaction?id={DRIVE_ID}", tmp_path / "maze.gz")


@pytest.mark.parametrize(
    ("page", "expected"),
    [
        (
            FORM_PAGE,
            f"https://d.example/download?id={DRIVE_ID}&export=download&confirm=t&uuid={UUID}",
        ),
        (
            FORM_PAGE.replace('method="get"', 'method="POST"'),
            "https://d.example/download",
        ),
        (
            '<a href="/uc?export=download&amp;confirm=AbC&amp;id=X">go</a>',
            "https://d.example/uc?export=download&confirm=AbC&id=X",
        ),
        (
            "<script>var u = '/uc?id=X&amp;confirm=Zz9_';</script>",
            "https://d.example/uc?id=X&export=download&confirm=Zz9_",
        ),
        (QUOTA_PAGE, None),
        ("<html><body><form id='other'></form>", None),
    ],
)
def test_confirmation_request_parsing(page: str, expected: str | None) -> None:
    result = dl.confirmation_request(
        page, "https://d.example/uc?id=X", "https://d.example/uc?id=X&export=download"
    )
    if expected is None:
        assert result is None
    else:
        assert result is not None and result[0] == expected
        if "POST" in page:
            assert result[1] == (f"id={DRIVE_ID}&export=download&confirm=t&uuid={UUID}".encode())


# --------------------------------------------------------------------------- offline failures


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_url_fails_fast_with_alternatives(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{_free_port()}/download?id={DRIVE_ID}&export=download"
    start = time.monotonic()
    with pytest.raises(DownloadError) as err:
        dl.download(url, tmp_path / "maze.gz", alternatives=ALTERNATIVES)
    assert time.monotonic() - start < 5
    msg = err.value.message
    assert msg.startswith(f"cannot download {url}: ") and msg.endswith(f"; instead, {ALTERNATIVES}")
    assert "refused" in msg.lower() and "\n" not in msg
    assert err.value.exit_code == 4
    assert list(tmp_path.iterdir()) == []


def test_unresolvable_host_fails_fast(tmp_path: Path) -> None:
    url = "http://nonexistent-host.invalid/file.gz"
    start = time.monotonic()
    with pytest.raises(DownloadError, match=r"cannot download http://nonexistent-host\.invalid"):
        dl.download(url, tmp_path / "f.gz", timeout=5)
    assert time.monotonic() - start < 10


def test_silent_server_times_out(tmp_path: Path) -> None:
    with socket.socket() as listener:  # accepts connections (backlog) but never answers
        listener.bind(("127.0.0.1", 0))
        listener.listen(4)
        url = f"http://127.0.0.1:{listener.getsockname()[1]}/f.gz"
        start = time.monotonic()
        with pytest.raises(DownloadError) as err:
            dl.download(url, tmp_path / "f.gz", timeout=0.5, alternatives=ALTERNATIVES)
        assert time.monotonic() - start < 5
    assert "timed out" in err.value.message and url in err.value.message
