"""Python client of the calibration service, and offline evaluation of its models.

>>> from calib_client import Client, load_model            # doctest: +SKIP
>>> api = Client("http://127.0.0.1:8000", key="calib_...")  # doctest: +SKIP
>>> res = api.forward("scanner-2", uv)                      # doctest: +SKIP
>>> res.points, res.version, res.out_of_domain              # doctest: +SKIP
>>> model = load_model(api.model("scanner-2", res.version)) # doctest: +SKIP
>>> model.forward(uv).points                                # doctest: +SKIP
"""

from __future__ import annotations

from .client import Client
from .errors import ApiError, CalibClientError, OutOfDomainError, TransportError
from .models import Model, ModelFormatError, load_model
from .result import TransformResult

__version__ = "0.1.0"

__all__ = [
    "ApiError",
    "CalibClientError",
    "Client",
    "Model",
    "ModelFormatError",
    "OutOfDomainError",
    "TransformResult",
    "TransportError",
    "load_model",
]
