"""Open Inference Protocol (KServe v2 REST) schemas."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field


class TensorInput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] = Field(
        default_factory=dict, description="binary_data_size: the tensor's bytes follow the JSON header."
    )
    data: Any = Field(default=None, description="Row-major values, flat or nested.")


class RequestedOutput(BaseModel):
    name: str
    parameters: dict[str, Any] = Field(default_factory=dict, description="binary_data: true for raw bytes.")


class InferenceRequest(BaseModel):
    id: str | None = None
    parameters: dict[str, Any] = Field(
        default_factory=dict, description="binary_data_output: every output as raw bytes; seed."
    )
    inputs: list[TensorInput] = Field(min_length=1)
    outputs: list[RequestedOutput] | None = None


class TensorOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list[Any] | None = None


class InferenceResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    outputs: list[TensorOutput]


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class ServerLive(BaseModel):
    live: bool


class ServerReady(BaseModel):
    ready: bool


class ModelReady(BaseModel):
    name: str
    ready: bool


class OipError(BaseModel):
    error: str
