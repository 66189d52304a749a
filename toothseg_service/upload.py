"""Streaming multipart parser for POST /v1/jobs.

The body is read chunk by chunk from the ASGI stream and fed to python-multipart's
push parser; the file part goes straight to a temp file while its sha256 is computed.
A byte counter aborts with 413 as soon as the limit is crossed — the rest of the body
is never read — and a ``Content-Length`` above the limit is refused before reading.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from toothseg_jobs.problems import ProblemError
from toothseg_jobs.storage import Storage

MAX_FIELD_BYTES = 8192
MAX_PARTS = 16


@dataclass
class FilePart:
    """A further file part of an upload (a reconstruction's ``optical`` scan)."""

    path: Path | None = None
    filename: str | None = None
    content_type: str | None = None
    size: int = 0
    sha256: str = ""

    def discard(self) -> None:
        if self.path is not None:
            self.path.unlink(missing_ok=True)
            self.path = None


@dataclass
class Upload:
    """What a multipart upload carried: the ``file`` part, the form fields and any further
    file parts the route takes (``parts``)."""

    path: Path | None = None
    filename: str | None = None
    content_type: str | None = None
    size: int = 0
    sha256: str = ""
    fields: dict[str, list[str]] = field(default_factory=dict)
    body_bytes: int = 0
    parts: dict[str, FilePart] = field(default_factory=dict)

    def discard(self) -> None:
        if self.path is not None:
            self.path.unlink(missing_ok=True)
            self.path = None
        for part in self.parts.values():
            part.discard()


def _too_large(limit: int) -> ProblemError:
    return ProblemError(
        413,
        f"request body exceeds the server's limit of {limit} bytes",
        code="payload-too-large",
        max_upload_bytes=limit,
    )


async def parse_upload(
    request: Request,
    storage: Storage,
    limit: int,
    file_field: str = "file",
    extra_files: tuple[str, ...] = (),
) -> Upload:
    """Parse a ``multipart/form-data`` body with at most ``limit`` bytes.

    The file part ``file_field`` becomes the upload's own file; the file parts named in
    ``extra_files`` go to ``Upload.parts`` (each to its own temp file, hashed as it streams);
    any other file part is refused.

    Raises
    ------
    ProblemError
        413 (too large), 415 (not multipart), 400 (malformed multipart / disconnect).
    """
    ctype, params = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data":
        raise ProblemError(
            415,
            f"POST {request.url.path} takes multipart/form-data with the scan in the 'file' part",
            code="unsupported-media-type",
        )
    boundary = params.get(b"boundary")
    if not boundary:
        raise ProblemError(
            400, "multipart/form-data without a boundary parameter", code="bad-multipart"
        )
    cl = request.headers.get("content-length")
    if cl is not None:
        try:
            if int(cl) > limit:
                raise _too_large(limit)
        except ValueError:
            raise ProblemError(400, "invalid Content-Length", code="bad-request") from None

    up = Upload()
    hashers: dict[str, hashlib._Hash] = {file_field: hashlib.sha256()}
    cur: dict[str, object] = {}
    header_field = bytearray()
    header_value = bytearray()
    headers: dict[str, bytes] = {}
    fd: list[int | None] = [None]
    value = bytearray()
    parts = [0]
    errors: list[ProblemError] = []

    def on_part_begin() -> None:
        headers.clear()
        cur.clear()
        value.clear()
        parts[0] += 1
        if parts[0] > MAX_PARTS:
            errors.append(
                ProblemError(400, f"more than {MAX_PARTS} multipart parts", code="bad-multipart")
            )

    def on_header_field(data: bytes, start: int, end: int) -> None:
        header_field.extend(data[start:end])

    def on_header_value(data: bytes, start: int, end: int) -> None:
        header_value.extend(data[start:end])

    def on_header_end() -> None:
        headers[header_field.decode("latin-1").lower()] = bytes(header_value)
        header_field.clear()
        header_value.clear()

    def on_headers_finished() -> None:
        _, disp = parse_options_header(headers.get("content-disposition", b""))
        name = disp.get(b"name", b"").decode("utf-8", "replace")
        fname = disp.get(b"filename")
        cur["name"] = name
        cur["is_file"] = fname is not None
        if fname is not None:
            if name != file_field and name not in extra_files:
                shown = " or ".join(repr(n) for n in (file_field, *extra_files))
                errors.append(
                    ProblemError(
                        422,
                        f"unexpected file part {name!r}; send the scan as {shown}",
                        code="validation-error",
                    )
                )
                cur["is_file"] = False
                cur["skip"] = True
                return
            if (up.path is not None) if name == file_field else (name in up.parts):
                errors.append(
                    ProblemError(422, f"more than one {name!r} part", code="validation-error")
                )
                cur["skip"] = True
                return
            filename = os.path.basename(fname.decode("utf-8", "replace").replace("\\", "/"))
            ctype = headers.get("content-type", b"").decode("latin-1") or None
            handle, path = storage.temp_file()
            fd[0] = handle
            if name == file_field:
                up.filename, up.content_type, up.path = filename, ctype, path
            else:
                up.parts[name] = FilePart(path, filename, ctype)
                hashers[name] = hashlib.sha256()
            cur["file"] = name

    def on_part_data(data: bytes, start: int, end: int) -> None:
        if cur.get("skip"):
            return
        chunk = data[start:end]
        if cur.get("is_file"):
            name = str(cur["file"])
            hashers[name].update(chunk)
            if name == file_field:
                up.size += len(chunk)
            else:
                up.parts[name].size += len(chunk)
            assert fd[0] is not None
            os.write(fd[0], chunk)
        else:
            value.extend(chunk)
            if len(value) > MAX_FIELD_BYTES:
                errors.append(
                    ProblemError(
                        422, f"form field {cur.get('name')!r} is too long", code="validation-error"
                    )
                )
                cur["skip"] = True

    def on_part_end() -> None:
        if cur.get("is_file") and fd[0] is not None:
            os.close(fd[0])
            fd[0] = None
        elif not cur.get("skip"):
            up.fields.setdefault(str(cur.get("name", "")), []).append(
                value.decode("utf-8", "replace")
            )

    parser = MultipartParser(
        boundary,
        callbacks={
            "on_part_begin": on_part_begin,
            "on_part_data": on_part_data,
            "on_part_end": on_part_end,
            "on_header_field": on_header_field,
            "on_header_value": on_header_value,
            "on_header_end": on_header_end,
            "on_headers_finished": on_headers_finished,
        },
    )
    try:
        async for chunk in request.stream():
            up.body_bytes += len(chunk)
            if up.body_bytes > limit:
                raise _too_large(limit)
            if chunk:
                parser.write(chunk)
            if errors:
                raise errors[0]
        parser.finalize()
        if errors:
            raise errors[0]
    except ProblemError:
        _close(fd)
        up.discard()
        raise
    except ClientDisconnect:
        _close(fd)
        up.discard()
        raise ProblemError(
            400, "the client disconnected during the upload", code="client-disconnect"
        ) from None
    except Exception as exc:  # python-multipart raises its own errors on malformed bodies
        _close(fd)
        up.discard()
        raise ProblemError(400, f"malformed multipart body: {exc}", code="bad-multipart") from None
    _close(fd)
    up.sha256 = hashers[file_field].hexdigest()
    for name, part in up.parts.items():
        part.sha256 = hashers[name].hexdigest()
    return up


def _close(fd: list[int | None]) -> None:
    if fd[0] is not None:
        try:
            os.close(fd[0])
        except OSError:
            pass
        fd[0] = None
