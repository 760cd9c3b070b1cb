"""Python client for bcserve: ``Client``, typed responses, errors by status, ``RemotePolicy``."""

from bcserve_client.client import Client
from bcserve_client.errors import (
    ApiError,
    BadRequest,
    BcserveError,
    ClientError,
    Conflict,
    ConnectionFailed,
    Forbidden,
    InvalidInput,
    NotFound,
    PayloadTooLarge,
    RateLimited,
    ServerError,
    ServiceUnavailable,
    Unauthorized,
    UnsupportedMediaType,
)
from bcserve_client.progress import ProgressBar
from bcserve_client.remote import RemotePolicy
from bcserve_client.resources import JobTimeout
from bcserve_client.types import (
    Alias,
    AliasChange,
    ApiKey,
    Dataset,
    Env,
    Job,
    Page,
    Policy,
    PolicyVersion,
    Prediction,
    RewardScores,
)

__all__ = [
    "Alias", "AliasChange", "ApiError", "ApiKey", "BadRequest", "BcserveError", "Client", "ClientError",
    "Conflict", "ConnectionFailed", "Dataset", "Env", "Forbidden", "InvalidInput", "Job", "JobTimeout",
    "NotFound", "Page", "PayloadTooLarge", "Policy", "PolicyVersion", "Prediction", "ProgressBar",
    "RateLimited", "RemotePolicy", "RewardScores", "ServerError", "ServiceUnavailable", "Unauthorized",
    "UnsupportedMediaType",
]
