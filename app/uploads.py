"""Streaming request bodies: multipart files go straight to disk, hashed on the way.

The size limit is enforced while streaming (and up front from Content-Length), so an
oversized upload is refused with 413 before its body has been read.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from fastapi import Request
from python_multipart import MultipartParser
from python_multipart.multipart import parse_options_header

from app.errors import InvalidInput, PayloadTooLarge
from app.storage import ArtifactStore

MAX_FIELD_BYTES = 64 * 1024


@dataclass
class StagedUpload:
    """A multipart form whose single file part has been staged in the artifact store."""

    fields: dict[str, str] = field(default_factory=dict)
    path: Path | None = None
    filename: str | None = None
    file_field: str | None = None
    sha256: str = ""
    size: int = 0

    def discard(self) -> None:
        if self.path is not None:
            self.path.unlink(missing_ok=True)


def check_declared_length(request: Request, limit: int) -> None:
    declared = request.headers.get("content-length")
    if declared and declared.isascii() and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(_too_large(limit))


def _too_large(limit: int) -> str:
    return f"the upload exceeds the limit of {limit / 2**20:g} MB (BCSERVE_MAX_UPLOAD_MB)"


async def read_limited_body(request: Request, limit: int) -> bytes:
    check_declared_length(request, limit)
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(_too_large(limit))
        chunks.append(chunk)
    return b"".join(chunks)


class _FormSink:
    """MultipartParser callbacks: text fields into memory, the ``file`` part onto disk."""

    def __init__(self, store: ArtifactStore, staged: StagedUpload) -> None:
        self.store, self.staged = store, staged
        self.header_field, self.header_value = bytearray(), bytearray()
        self.headers: dict[str, bytes] = {}
        self.name: str | None = None
        self.value = bytearray()
        self.out: BinaryIO | None = None
        self.digest = hashlib.sha256()

    def callbacks(self) -> Any:  # python-multipart's MultipartCallbacks TypedDict
        return {
            "on_part_begin": self.part_begin,
            "on_header_field": lambda d, s, e: self.header_field.extend(d[s:e]),
            "on_header_value": lambda d, s, e: self.header_value.extend(d[s:e]),
            "on_header_end": self.header_end,
            "on_headers_finished": self.headers_finished,
            "on_part_data": self.part_data,
            "on_part_end": self.part_end,
        }

    def part_begin(self) -> None:
        self.headers, self.name, self.value = {}, None, bytearray()

    def header_end(self) -> None:
        self.headers[self.header_field.decode("latin-1").lower()] = bytes(self.header_value)
        self.header_field, self.header_value = bytearray(), bytearray()

    def headers_finished(self) -> None:
        _, options = parse_options_header(self.headers.get("content-disposition", b""))
        self.name = options.get(b"name", b"").decode("utf-8", "replace")
        filename = options.get(b"filename")
        if filename is not None:
            if self.staged.path is not None:
                raise InvalidInput("send exactly one file part, named 'file'")
            self.staged.filename = filename.decode("utf-8", "replace")
            self.staged.path = self.store.temp_file()
            self.out = self.staged.path.open("wb")

    def part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self.out is not None:
            self.digest.update(chunk)
            self.staged.size += len(chunk)
            self.out.write(chunk)
        else:
            self.value.extend(chunk)
            if len(self.value) > MAX_FIELD_BYTES:
                raise InvalidInput(f"form field {self.name!r} is longer than 64 KiB")

    def part_end(self) -> None:
        if self.out is not None:
            self.out.close()
            self.out = None
            self.staged.sha256 = self.digest.hexdigest()
            self.staged.file_field = self.name
        elif self.name:
            self.staged.fields[self.name] = self.value.decode("utf-8", "replace")

    def close(self) -> None:
        if self.out is not None:
            out, self.out = self.out, None
            try:
                out.close()
            except OSError:  # its last write failed too (a full disk): the file is discarded
                pass


async def stage_multipart(request: Request, store: ArtifactStore, limit: int) -> StagedUpload:
    """Stream a multipart/form-data body; the file part lands in the store's temp area."""
    check_declared_length(request, limit)
    _, params = parse_options_header(request.headers.get("content-type", ""))
    boundary = params.get(b"boundary")
    if not boundary:
        raise InvalidInput("multipart/form-data needs a boundary in its Content-Type")
    staged = StagedUpload()
    sink = _FormSink(store, staged)
    parser = MultipartParser(boundary, sink.callbacks())
    received = 0
    try:
        async for chunk in request.stream():
            received += len(chunk)
            if received > limit:
                raise PayloadTooLarge(_too_large(limit))
            parser.write(chunk)
        parser.finalize()
    except (PayloadTooLarge, InvalidInput, OSError):  # OSError: e.g. no space left (a 507)
        sink.close()
        staged.discard()
        raise
    except Exception as exc:  # python-multipart raises its own error types on bad framing
        sink.close()
        staged.discard()
        raise InvalidInput(f"the multipart body could not be parsed: {exc}") from None
    sink.close()
    return staged
