"""What the sync and async clients share: httpx (imported on first use), retry delays, the
upload form and headers, and :class:`_Base` (URL, key, timeouts, retry settings).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toothseg.client.errors import ServiceError

if TYPE_CHECKING:
    import httpx

#: the longest ``Prefer: wait`` the service honours (seconds)
MAX_WAIT_S = 60

#: HTTP statuses retried after their ``Retry-After`` (or the backoff)
RETRY_STATUSES = (503,)

PathLike = str | Path


def _httpx() -> Any:
    try:
        import httpx
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("toothseg.client needs httpx: pip install 'toothseg[client]'") from exc
    return httpx


def _retryable_exceptions() -> tuple[type[BaseException], ...]:
    httpx = _httpx()
    return (httpx.TransportError,)


def _retry_delay(
    response: httpx.Response | None, attempt: int, backoff_s: float, max_delay_s: float
) -> float:
    """Seconds before retry number ``attempt`` (0-based): the answer's ``Retry-After`` when it
    has one (delta-seconds), else ``backoff_s * 2**attempt``; at most ``max_delay_s``.
    """
    if response is not None:
        value = response.headers.get("retry-after", "").strip()
        if value.isdigit():
            return min(float(value), max_delay_s)
    return float(min(backoff_s * (2**attempt), max_delay_s))


def _scan_bytes(scan: PathLike | bytes, filename: str | None) -> tuple[bytes, str]:
    if isinstance(scan, bytes | bytearray | memoryview):
        if not filename:
            raise ValueError(
                "filename is required when the scan is given as bytes (its extension "
                "names the format)"
            )
        return bytes(scan), filename
    path = Path(scan)
    return path.read_bytes(), filename or path.name


def _form(jaw: str, formats: Iterable[str] | str, callback_url: str | None) -> dict[str, str]:
    fmt = formats if isinstance(formats, str) else ",".join(formats)
    data = {"jaw": jaw, "formats": fmt}
    if callback_url:
        data["callback_url"] = callback_url
    return data


def _wait_header(wait_s: float) -> dict[str, str]:
    n = int(max(0, min(MAX_WAIT_S, round(wait_s))))
    return {"Prefer": f"wait={n}"} if n > 0 else {}


def _load_mesh(data: bytes, filename: str) -> Any:
    from toothseg.io.mesh_io import load_mesh

    ext = filename.rsplit(".", 1)[-1].lower() if "." in filename else None
    return load_mesh(data, file_type=ext)


class _Base:
    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        *,
        timeout_s: float = 30.0,
        retries: int = 4,
        backoff_s: float = 0.5,
        max_retry_delay_s: float = 30.0,
    ) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.url = url.rstrip("/")
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)
        self.max_retry_delay_s = float(max_retry_delay_s)
        self.headers = {"Accept": "application/json, application/problem+json"}
        if api_key:
            self.headers["Authorization"] = f"Bearer {api_key}"

    def _timeout(self, wait_s: float) -> Any:
        # a request that waits (Prefer: wait=N) must not time out while the server waits
        return _httpx().Timeout(self.timeout_s + (min(wait_s, MAX_WAIT_S) if wait_s > 0 else 0.0))

    def _check(self, response: httpx.Response, ok: tuple[int, ...]) -> httpx.Response:
        if response.status_code not in ok:
            raise ServiceError.from_response(response)
        return response


def _volume_bytes(volume: PathLike | bytes, filename: str | None) -> tuple[bytes, str]:
    """The bytes and file name of a CT volume (a DICOM series must be a zip of it)."""
    if not isinstance(volume, bytes | bytearray | memoryview) and Path(volume).is_dir():
        raise ValueError(
            f"{volume} is a folder: send a DICOM series as a zip of it (or NIfTI / NRRD)"
        )
    if isinstance(volume, bytes | bytearray | memoryview) and not filename:
        raise ValueError(
            "filename is required when the volume is given as bytes (its extension names "
            "the format: .nii, .nii.gz, .nrrd or .zip)"
        )
    return _scan_bytes(volume, filename)


def _formats(formats: Iterable[str] | str) -> str:
    return formats if isinstance(formats, str) else ",".join(formats)


def _landmarks_json(landmarks: Any) -> str:
    """The ``landmarks`` form field: JSON text as it is, a path's file content, a mapping or
    list of pairs as JSON, or a ``(ct, optical)`` pair of (k, 3) arrays as ``{"pairs": ...}``.
    """
    import json

    if isinstance(landmarks, str):
        return landmarks
    if isinstance(landmarks, Path):
        return landmarks.read_text()
    if (
        isinstance(landmarks, tuple)
        and len(landmarks) == 2
        and all(hasattr(a, "tolist") for a in landmarks)
    ):
        ct, optical = (a.tolist() for a in landmarks)
        pairs = [{"ct": c, "optical": o} for c, o in zip(ct, optical, strict=True)]
        return json.dumps({"pairs": pairs})
    return json.dumps(landmarks)


def _ct_upload(
    volume: PathLike | bytes,
    *,
    jaw: str,
    threshold_hu: float | None,
    formats: Iterable[str] | str,
    filename: str | None,
    callback_url: str | None,
) -> dict[str, Any]:
    """The ``files`` and ``data`` of ``POST /v1/ct``."""
    data, name = _volume_bytes(volume, filename)
    form = {"jaw": jaw, "formats": _formats(formats)}
    if threshold_hu is not None:
        form["threshold_hu"] = repr(float(threshold_hu))
    if callback_url:
        form["callback_url"] = callback_url
    return {"files": {"file": (name, data, "application/octet-stream")}, "data": form}


def _reconstruction_upload(
    volume: PathLike | bytes,
    *,
    optical: PathLike | bytes | None,
    segmentation_job: str | None,
    jaw: str | None,
    landmarks: Any,
    formats: Iterable[str] | str,
    filename: str | None,
    optical_filename: str | None,
    callback_url: str | None,
) -> dict[str, Any]:
    """The ``files`` and ``data`` of ``POST /v1/reconstructions``."""
    if (optical is None) == (segmentation_job is None):
        raise ValueError("give exactly one of optical (a scan) and segmentation_job (a job id)")
    data, name = _volume_bytes(volume, filename)
    files: dict[str, Any] = {"file": (name, data, "application/octet-stream")}
    form = {"formats": _formats(formats)}
    if optical is not None:
        scan, scan_name = _scan_bytes(optical, optical_filename)
        files["optical"] = (scan_name, scan, "application/octet-stream")
    else:
        assert segmentation_job is not None
        form["segmentation_job"] = segmentation_job
    if jaw is not None:
        form["jaw"] = jaw
    if landmarks is not None:
        form["landmarks"] = _landmarks_json(landmarks)
    if callback_url:
        form["callback_url"] = callback_url
    return {"files": files, "data": form}
