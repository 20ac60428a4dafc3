"""Resumable, checksum-verified HTTP downloads with the standard library only.

:func:`download` streams a URL into ``<dest>.part`` and renames it to ``dest`` once complete, so
``dest`` never exists half-written. An interrupted download keeps its ``.part`` file and the next
call resumes it with an HTTP ``Range`` request. Google Drive's "can't scan this file for viruses"
confirmation page (served as HTML instead of the file for large files) is recognised and
answered; a Drive page that offers no way on (quota exceeded, file not shared) is a
:class:`~skimo_cli.errors.DownloadError`.

Every network failure (DNS, refused connection, timeout, dropped connection, HTTP error) is a
:class:`~skimo_cli.errors.DownloadError` with a one-line message naming the URL. All socket
operations use ``timeout``, so an unreachable host fails within it.

``$SKIMO_GDRIVE_BASE`` (or the ``base_url`` argument of :func:`gdrive_url`) replaces the Drive
host, which lets tests point Drive URLs at a server on 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import html
import http.client
import http.cookiejar
import os
import re
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from html.parser import HTMLParser
from pathlib import Path

from skimo_cli import __version__
from skimo_cli.errors import DownloadError
from skimo_cli.fsutil import sha256_file

GDRIVE_BASE_ENV = "SKIMO_GDRIVE_BASE"
DEFAULT_GDRIVE_BASE = "https://drive.usercontent.google.com"

ProgressCallback = Callable[[int, int | None], None]
"""Called as ``progress(bytes_done, bytes_total_or_None)`` after every chunk written."""

_USER_AGENT = f"skimo/{__version__} (python urllib)"
_MAX_PAGE_BYTES = 2 << 20  # an HTML confirmation page is a few KiB; never read more than 2 MiB
_MAX_CONFIRM_ROUNDS = 3  # Drive needs one; more means it keeps answering with pages
_MAX_RESTARTS = 2  # restarts from byte 0 after an unusable Range answer
_DRIVE_ID_RE = re.compile(r"[A-Za-z0-9_-]+")
_CONFIRM_RE = re.compile(r"[?&]confirm=([0-9A-Za-z_-]+)")
_CONTENT_RANGE_RE = re.compile(r"bytes\s+(?:(\d+)-(\d+)|\*)/(\d+|\*)", re.IGNORECASE)


def gdrive_base(base_url: str | None = None) -> str:
    """The Drive download host: ``base_url``, else ``$SKIMO_GDRIVE_BASE``, else Google's."""
    return (base_url or os.environ.get(GDRIVE_BASE_ENV) or DEFAULT_GDRIVE_BASE).rstrip("/")


def gdrive_url(file_id: str, *, base_url: str | None = None) -> str:
    """The direct-download URL of a public Google Drive file.

    Uses the ``drive.usercontent.google.com/download?id=...&export=download`` endpoint (where
    ``drive.google.com/uc?export=download`` redirects to today). :func:`download` handles both
    the current confirmation form and the older cookie / ``confirm=`` link variant.
    """
    if not _DRIVE_ID_RE.fullmatch(file_id or ""):
        raise ValueError(f"not a Google Drive file id: {file_id!r}")
    query = urllib.parse.urlencode({"id": file_id, "export": "download"})
    return f"{gdrive_base(base_url)}/download?{query}"


def download(
    url: str,
    dest: str | os.PathLike[str],
    *,
    expected_sha256: str | None = None,
    timeout: float = 30.0,
    progress: ProgressCallback | None = None,
    chunk_size: int = 1 << 20,
    alternatives: str | None = None,
) -> str:
    """Download ``url`` to ``dest`` and return the file's sha256 (hex).

    The bytes go to ``dest`` + ``.part`` first; an existing ``.part`` is resumed with
    ``Range: bytes=N-`` (206 appends, 200 means the server ignored the range and the download
    restarts, 416 means the part is already complete or unusable). When ``expected_sha256`` is
    given and differs, the part is deleted and DownloadError names both digests. Only a verified,
    complete file is renamed to ``dest``.

    ``alternatives`` is appended to network-failure messages to tell the user what else they can
    do (e.g. "use `--from FILE` with a copy of the file, or `--source generate`").
    """
    if timeout <= 0:
        raise ValueError(f"timeout must be positive, got {timeout}")
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    _check_scheme(url, url)
    dest = Path(dest)
    part = dest.with_name(dest.name + ".part")
    dest.parent.mkdir(parents=True, exist_ok=True)
    hint = f"; instead, {alternatives}" if alternatives else ""

    _Transfer(url, part, timeout, progress, chunk_size, hint).run()

    digest = sha256_file(part)
    if expected_sha256 and digest != expected_sha256.strip().lower():
        with contextlib.suppress(FileNotFoundError):
            part.unlink()
        raise DownloadError(
            f"{url}: sha256 mismatch (expected {expected_sha256.strip().lower()}, got {digest}); "
            "the downloaded file was deleted -- run again to re-download it, or check the "
            "expected checksum"
        )
    os.replace(part, dest)
    return digest


class _Transfer:
    """One download: the request loop that brings ``part`` to the complete file."""

    def __init__(
        self,
        url: str,
        part: Path,
        timeout: float,
        progress: ProgressCallback | None,
        chunk_size: int,
        hint: str,
    ) -> None:
        self.url = url
        self.part = part
        self.timeout = timeout
        self.progress = progress
        self.chunk_size = chunk_size
        self.hint = hint
        self.jar = http.cookiejar.CookieJar()
        self.opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(self.jar))

    def run(self) -> None:
        request_url, body = self.url, None
        rounds = restarts = 0
        while True:
            offset = self.part.stat().st_size if self.part.exists() else 0
            headers = {"User-Agent": _USER_AGENT, "Accept-Encoding": "identity"}
            if offset:
                headers["Range"] = f"bytes={offset}-"
            request = urllib.request.Request(request_url, data=body, headers=headers)
            try:
                response = self.opener.open(request, timeout=self.timeout)
            except urllib.error.HTTPError as e:
                with e:
                    if e.code == 416 and offset:
                        total = _parse_content_range(e.headers.get("Content-Range"))[2]
                        if total == offset:
                            return  # the part already holds the whole file
                        restarts = self._restart(restarts, "the server refused to resume it")
                        continue
                    raise DownloadError(
                        f"{request_url}: the server answered HTTP {e.code} {_one_line(e.reason)}"
                        f"{self.hint}"
                    ) from None
            except (OSError, http.client.HTTPException, ValueError) as e:
                raise DownloadError(
                    f"cannot download {request_url}: {_reason(e)}{self.hint}"
                ) from None

            with response:
                if response.headers.get_content_type() == "text/html":
                    rounds += 1
                    request_url, body = self._answer_page(response, request_url, rounds)
                    continue
                if response.status == 206:
                    start, _end, total = _parse_content_range(response.headers.get("Content-Range"))
                    if start != offset:
                        restarts = self._restart(
                            restarts, f"the server resumed at byte {start}, not {offset}"
                        )
                        continue
                    self._stream(response, "ab", offset, total)
                else:  # 200: a fresh copy (also when the server ignored our Range header)
                    length = _content_length(response)
                    self._stream(response, "wb", 0, length)
                return

    def _restart(self, restarts: int, why: str) -> int:
        """Delete the part file so the next request starts from byte 0."""
        if restarts >= _MAX_RESTARTS:
            raise DownloadError(
                f"{self.url}: cannot resume the partial download {self.part} ({why}); "
                f"delete it and try again{self.hint}"
            )
        with contextlib.suppress(FileNotFoundError):
            self.part.unlink()
        return restarts + 1

    def _answer_page(
        self, response: http.client.HTTPResponse, request_url: str, rounds: int
    ) -> tuple[str, bytes | None]:
        """The follow-up request for a Drive confirmation page, or DownloadError."""
        raw = response.read(_MAX_PAGE_BYTES)
        charset = response.headers.get_content_charset() or "utf-8"
        try:
            text = raw.decode(charset, errors="replace")
        except LookupError:
            text = raw.decode("utf-8", errors="replace")
        page_url = response.geturl() or request_url
        title = _page_title(text)
        described = f" (page title: {title!r})" if title else ""
        if rounds > _MAX_CONFIRM_ROUNDS:
            raise DownloadError(
                f"{self.url}: Google Drive kept returning a confirmation page instead of the "
                f"file{described}; try again later{self.hint}"
            )
        follow_up = confirmation_request(text, page_url, request_url, self.jar)
        if follow_up is None:
            raise DownloadError(
                f"{self.url}: Google Drive returned a web page instead of the file{described} "
                "(download quota exceeded, or the file is not shared publicly?); try again "
                f"later{self.hint}"
            )
        _check_scheme(follow_up[0], self.url)
        return follow_up

    def _stream(
        self, response: http.client.HTTPResponse, mode: str, offset: int, total: int | None
    ) -> None:
        """Write the response body to the part file, fsync it, and check it is complete."""
        length = _content_length(response)
        if total is None and length is not None:
            total = offset + length
        received = 0
        with open(self.part, mode) as f:
            if self.progress is not None:
                self.progress(offset, total)
            try:
                while True:
                    block = response.read(self.chunk_size)
                    if not block:
                        break
                    f.write(block)
                    received += len(block)
                    if self.progress is not None:
                        self.progress(offset + received, total)
            except (OSError, http.client.HTTPException) as e:
                f.flush()
                os.fsync(f.fileno())
                raise DownloadError(
                    f"download of {self.url} interrupted after {offset + received} bytes "
                    f"({_reason(e)}); the partial file {self.part} is kept -- run the same "
                    f"command again to resume{self.hint}"
                ) from None
            f.flush()
            os.fsync(f.fileno())
        if length is not None and received < length:
            raise DownloadError(
                f"download of {self.url} interrupted: the connection closed after "
                f"{offset + received} of {offset + length} bytes; the partial file {self.part} "
                f"is kept -- run the same command again to resume{self.hint}"
            )


class _PageScanner(HTMLParser):
    """Collects the forms (with their hidden inputs) and the link targets of a page."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.forms: list[dict] = []
        self.links: list[str] = []
        self._form: dict | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k.lower(): (v or "") for k, v in attrs}
        if tag == "form":
            self._form = {
                "id": a.get("id", ""),
                "action": a.get("action", ""),
                "method": (a.get("method") or "get").lower(),
                "inputs": {},
            }
            self.forms.append(self._form)
        elif tag == "input" and self._form is not None:
            if a.get("type", "").lower() == "hidden" and a.get("name"):
                self._form["inputs"][a["name"]] = a.get("value", "")
        elif tag == "a" and a.get("href"):
            self.links.append(a["href"])

    def handle_endtag(self, tag: str) -> None:
        if tag == "form":
            self._form = None


def confirmation_request(
    page: str, page_url: str, request_url: str, jar: http.cookiejar.CookieJar | None = None
) -> tuple[str, bytes | None] | None:
    """Find how to get past a Google Drive confirmation page; ``(url, post_body)`` or None.

    Tried in order:

    1. ``<form id="download-form" action=...>`` (today's Drive): submit its hidden inputs
       (``id``, ``export``, ``confirm``, ``uuid``) to its action, as the browser would.
    2. a ``download_warning*`` cookie (older Drive): re-request with ``confirm=<cookie value>``.
    3. a link whose target carries ``confirm=`` (older Drive's "Download anyway" link).
    4. any ``confirm=<token>`` in the page text: re-request with that token.
    """
    scanner = _PageScanner()
    with contextlib.suppress(Exception):  # a malformed page still yields what was parsed
        scanner.feed(page)
        scanner.close()

    forms = [f for f in scanner.forms if f["id"] == "download-form"]
    forms += [f for f in scanner.forms if f["id"] != "download-form" and "confirm" in f["inputs"]]
    for form in forms:
        if not form["inputs"]:
            continue
        action = urllib.parse.urljoin(page_url, form["action"] or page_url)
        encoded = urllib.parse.urlencode(form["inputs"])
        if form["method"] == "post":
            return action, encoded.encode("ascii")
        base = urllib.parse.urlsplit(action)._replace(query=encoded, fragment="")
        return urllib.parse.urlunsplit(base), None

    if jar is not None:
        for cookie in jar:
            if cookie.name.startswith("download_warning") and cookie.value:
                return _with_query(request_url, confirm=cookie.value), None

    for href in scanner.links:
        if _CONFIRM_RE.search(href):
            return urllib.parse.urljoin(page_url, href), None

    match = _CONFIRM_RE.search(page.replace("&amp;", "&"))
    if match:
        return _with_query(request_url, confirm=match.group(1)), None
    return None


def _with_query(url: str, **params: str) -> str:
    """``url`` with the given query parameters set (replacing existing values)."""
    parts = urllib.parse.urlsplit(url)
    query = [(k, v) for k, v in urllib.parse.parse_qsl(parts.query) if k not in params]
    query += list(params.items())
    return urllib.parse.urlunsplit(parts._replace(query=urllib.parse.urlencode(query)))


def _check_scheme(url: str, origin: str) -> None:
    scheme = urllib.parse.urlsplit(url).scheme.lower()
    if scheme not in ("http", "https"):
        raise DownloadError(f"{origin}: refusing to download from a {scheme or 'relative'} URL")


def _content_length(response: http.client.HTTPResponse) -> int | None:
    value = (response.headers.get("Content-Length") or "").strip()
    return int(value) if value.isdigit() else None


def _parse_content_range(value: str | None) -> tuple[int | None, int | None, int | None]:
    """``bytes 100-199/200`` -> (100, 199, 200); ``bytes */200`` -> (None, None, 200)."""
    match = _CONTENT_RANGE_RE.fullmatch((value or "").strip())
    if not match:
        return None, None, None
    start, end, total = match.groups()
    return (
        int(start) if start else None,
        int(end) if end else None,
        int(total) if total and total != "*" else None,
    )


def _page_title(text: str) -> str:
    match = re.search(r"<title[^>]*>(.*?)</title>", text, re.IGNORECASE | re.DOTALL)
    return _one_line(html.unescape(match.group(1)))[:80] if match else ""


def _reason(error: BaseException) -> str:
    """A one-line reason for a network error (unwrapping URLError)."""
    if isinstance(error, urllib.error.URLError) and not isinstance(error, urllib.error.HTTPError):
        inner = error.reason
        if isinstance(inner, BaseException):
            error = inner
        else:
            return _one_line(str(inner)) or "network error"
    if isinstance(error, TimeoutError) or type(error).__name__ == "timeout":
        return "timed out"
    text = _one_line(str(error))
    return text or type(error).__name__


def _one_line(text: object) -> str:
    return " ".join(str(text).split())
