"""What the routes read from a request: a JSON body (bounded), a multipart upload (capped
while it streams in), flags, numbers and points; and error messages without the
workspace's folders."""
from __future__ import annotations

import numpy as np
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import Request

from jaxrace.app.studio import AppError

#: Largest JSON body of a request [bytes].
MAX_JSON_BYTES = 2 * 1024 * 1024


class UploadTooLarge(AppError):
    def __init__(self, limit: int):
        super().__init__(f"upload too large: at most {limit / 2 ** 20:.0f} MB", status=413)


async def read_json(request: Request) -> dict:
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_JSON_BYTES:
            raise AppError(f"request body over {MAX_JSON_BYTES // 2 ** 20} MB", status=413)
    if not body:
        return {}
    import json
    try:
        data = json.loads(bytes(body))
    except ValueError as err:
        raise AppError(f"the request is not JSON ({err})") from None
    if not isinstance(data, dict):
        raise AppError("expected a JSON object")
    return data


async def read_form(request: Request, limit: int, max_files: int = 4):
    """The multipart form of an upload, refused (413) once more than ``limit`` bytes arrive."""
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:
        raise UploadTooLarge(limit)
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise AppError("expected a multipart/form-data upload")

    async def capped():
        total = 0
        async for chunk in request.stream():
            total += len(chunk)
            if total > limit:
                raise UploadTooLarge(limit)
            yield chunk

    parser = MultiPartParser(request.headers, capped(), max_files=max_files, max_fields=8,
                             max_part_size=64 * 1024)
    try:
        return await parser.parse()
    except MultiPartException as err:
        raise AppError(f"bad upload: {err.message}") from None


def _files(form) -> list:
    return [v for _, v in form.multi_items() if isinstance(v, UploadFile)]


def _flag(value) -> bool:
    return str(value).lower() in ("1", "true", "on", "yes")


def _number(value, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise AppError(f"{what}: expected a number, got {str(value)[:40]!r}") from None
    if not np.isfinite(x):
        raise AppError(f"{what}: expected a finite number")
    return x


def _point(value, what: str):
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise AppError(f"{what}: expected [x, y] in metres")
    return (_number(value[0], what), _number(value[1], what))


def _scrub(message: str, *folders) -> str:
    """An error message without the workspace's absolute folders (the page shows names)."""
    for folder in folders:
        message = message.replace(f"{folder}/", "").replace(str(folder), "")
    return message
