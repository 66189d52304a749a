"""Python client of the ToothSeg HTTP service (sync :class:`Client`, async :class:`AsyncClient`).

>>> from toothseg.client import Client
>>> with Client("http://127.0.0.1:8000", api_key=None) as ts:         # doctest: +SKIP
...     seg = ts.segment("examples/lower_jaw.ply", jaw="lower")
>>> seg.labels, seg.face_labels, seg.jaw                                 # doctest: +SKIP

``segment`` uploads the scan with ``Prefer: wait`` (one round trip for a job of a few
seconds), waits for the job, downloads the Teeth3DS JSON and returns the same
:class:`toothseg.segmentation.Segmentation` as the in-process :func:`toothseg.segment`
(its ``mesh`` is the local file, parsed once).

Retries: a ``503`` (queue full, too many connections) is retried after its ``Retry-After``
and a connection error after an exponential backoff, ``retries`` times.  Every upload
carries an ``Idempotency-Key`` (a fresh UUID per call unless one is given), so a retried
upload whose first attempt did reach the server returns the same job instead of a second
one.  Errors raise :class:`ServiceError` (or a subclass) carrying the server's RFC 9457
problem document.

Needs ``httpx`` (``pip install 'toothseg[client]'``); it is imported when a client is
created, so ``import toothseg`` does not need it.

The package: :mod:`~toothseg.client.sync` (:class:`Client`), :mod:`~toothseg.client.aio`
(:class:`AsyncClient`), :mod:`~toothseg.client.transport` (what both share: httpx, retries,
the upload form), :mod:`~toothseg.client.documents` (:class:`Job`, the result as a
``Segmentation``) and :mod:`~toothseg.client.errors`.  Import from ``toothseg.client``.
"""

from toothseg.client.aio import AsyncClient
from toothseg.client.documents import TERMINAL_STATES, Job, segmentation_from_document
from toothseg.client.errors import (
    JobFailedError,
    JobTimeoutError,
    ServiceError,
    ServiceUnavailableError,
)
from toothseg.client.sync import Client
from toothseg.client.transport import MAX_WAIT_S, RETRY_STATUSES, PathLike

__all__ = [
    "MAX_WAIT_S",
    "RETRY_STATUSES",
    "TERMINAL_STATES",
    "AsyncClient",
    "Client",
    "Job",
    "JobFailedError",
    "JobTimeoutError",
    "PathLike",
    "ServiceError",
    "ServiceUnavailableError",
    "segmentation_from_document",
]
