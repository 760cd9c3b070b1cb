"""Open Inference Protocol tensors: JSON ``data`` and the binary tensor data extension.

A binary request is ``JSON header`` + the raw bytes of each input that declares
``parameters.binary_data_size``, in input order; ``Inference-Header-Content-Length`` is the
header's length. Responses are built the same way for outputs that ask for binary data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
from pydantic import ValidationError

from app.errors import ServiceError
from app.schemas.oip import InferenceRequest

HEADER = "inference-header-content-length"
DATATYPES: dict[str, np.dtype] = {
    name: np.dtype(code)
    for name, code in {
        "BOOL": "?", "INT8": "<i1", "INT16": "<i2", "INT32": "<i4", "INT64": "<i8", "UINT8": "<u1",
        "UINT16": "<u2", "UINT32": "<u4", "UINT64": "<u8", "FP16": "<f2", "FP32": "<f4", "FP64": "<f8",
    }.items()
}
NAMES = {dtype: name for name, dtype in DATATYPES.items()}


class BadTensor(ServiceError):
    status, title = 400, "Bad tensor"


@dataclass
class Decoded:
    request: InferenceRequest
    tensors: dict[str, np.ndarray]


def _header(body: bytes, header_length: str | None) -> tuple[bytes, memoryview]:
    if header_length is None:
        return body, memoryview(b"")
    try:
        n = int(header_length)
    except ValueError:
        raise BadTensor(f"Inference-Header-Content-Length is not an integer: {header_length!r}") from None
    if not 0 < n <= len(body):
        raise BadTensor(f"Inference-Header-Content-Length {n} is outside the body's {len(body)} bytes")
    return body[:n], memoryview(body)[n:]


def _request(head: bytes) -> InferenceRequest:
    try:
        raw = orjson.loads(head)
    except orjson.JSONDecodeError as exc:
        raise BadTensor(f"the request is not valid JSON: {exc}") from None
    try:
        return InferenceRequest.model_validate(raw)
    except ValidationError as exc:
        where = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()[:3])
        raise BadTensor(where) from None


def decode(body: bytes, header_length: str | None) -> Decoded:
    """The request and its input tensors, or ``BadTensor`` saying which input is wrong."""
    head, binary = _header(body, header_length)
    request = _request(head)
    tensors: dict[str, np.ndarray] = {}
    offset = 0
    for tensor in request.inputs:
        where = f"input {tensor.name!r}"
        if tensor.name in tensors:
            raise BadTensor(f"{where} is given twice")
        if any(d < 0 for d in tensor.shape):
            raise BadTensor(f"{where}: shape {tensor.shape} has a negative dimension")
        dtype = DATATYPES.get(tensor.datatype)
        if dtype is None:
            raise BadTensor(f"{where}: datatype {tensor.datatype!r} is not supported; use FP32")
        count = math.prod(tensor.shape)
        size = tensor.parameters.get("binary_data_size")
        if size is not None:
            if not isinstance(size, int) or isinstance(size, bool) or size < 0:
                raise BadTensor(f"{where}: binary_data_size must be a non-negative integer")
            if size != count * dtype.itemsize:
                raise BadTensor(f"{where}: binary_data_size {size} is not {count} x {dtype.itemsize} bytes "
                                f"for shape {tensor.shape} {tensor.datatype}")
            if offset + size > len(binary):
                raise BadTensor(f"{where}: binary data ends after {len(binary) - offset} of {size} bytes")
            array = np.frombuffer(binary[offset : offset + size], dtype=dtype).reshape(tensor.shape)
            offset += size
        elif tensor.data is None:
            raise BadTensor(f"{where} has neither 'data' nor parameters.binary_data_size")
        else:
            array = _from_json(tensor.data, dtype, count, where).reshape(tensor.shape)
        tensors[tensor.name] = array
    if offset != len(binary):
        raise BadTensor(f"{len(binary) - offset} bytes of binary data follow the last binary input")
    return Decoded(request, tensors)


def _from_json(data: Any, dtype: np.dtype, count: int, where: str) -> np.ndarray:
    if not isinstance(data, list):
        raise BadTensor(f"{where}: 'data' must be a list")
    try:
        array = np.asarray(data, dtype=dtype) if dtype.kind not in "iu" else _integers(data, dtype, where)
    except (TypeError, ValueError, OverflowError):
        raise BadTensor(f"{where}: 'data' must be {NAMES[dtype]} numbers in a regular list") from None
    if array.size != count:
        raise BadTensor(f"{where}: 'data' has {array.size} values, the shape needs {count}")
    return array


def _integers(data: list[Any], dtype: np.dtype, where: str) -> np.ndarray:
    """Integer tensors (camera frames are UINT8): whole numbers in the type's range, never a
    float silently truncated or wrapped."""
    array = np.asarray(data)
    if array.size and array.dtype.kind not in "iu":
        raise BadTensor(f"{where}: 'data' must be {NAMES[dtype]} whole numbers, not {array.dtype.name}")
    info = np.iinfo(dtype)
    if array.size and (array.min() < info.min or array.max() > info.max):
        raise BadTensor(f"{where}: 'data' has values outside {info.min}..{info.max} ({NAMES[dtype]})")
    return array.astype(dtype)


def encode(header: dict[str, Any], outputs: list[tuple[str, np.ndarray, bool]]) -> tuple[bytes, int | None]:
    """The response body and, when any output is binary, its JSON header's length."""
    described, blobs = [], []
    for name, array, binary in outputs:
        array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
        entry: dict[str, Any] = {"name": name, "shape": list(array.shape), "datatype": NAMES[array.dtype]}
        if binary:
            blob = array.tobytes()
            entry["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            entry["data"] = array.ravel()
        described.append(entry)
    head = orjson.dumps({**header, "outputs": described}, option=orjson.OPT_SERIALIZE_NUMPY)
    if not blobs:
        return head, None
    return b"".join([head, *blobs]), len(head)
