"""ServiceSettings: one settings class, env prefix TOOTHSEG_, hashed keys, consistency checks."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from toothseg.config import PipelineSettings
from toothseg_jobs.settings import ServiceSettings, hash_api_key
from toothseg_service.auth import main as auth_main


def test_subclasses_pipeline_settings(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    assert issubclass(ServiceSettings, PipelineSettings)
    monkeypatch.setenv("TOOTHSEG_ONNX_THREADS", "3")
    monkeypatch.setenv("TOOTHSEG_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("TOOTHSEG_CALLBACK_ALLOWLIST", "127.0.0.1, hooks.example.com")
    monkeypatch.setenv("TOOTHSEG_CALLBACK_SECRET", "a-secret-of-24-characters")
    monkeypatch.setenv("TOOTHSEG_API_KEYS", '["' + hash_api_key("k1") + '"]')
    s = ServiceSettings()
    assert s.onnx_threads == 3 and s.data_dir == tmp_path
    assert s.callback_allowlist == ["127.0.0.1", "hooks.example.com"]
    assert s.api_keys == [hash_api_key("k1")]
    assert s.embedded and s.resolved_store_url.startswith("sqlite:///")
    assert s.result_ttl_s == 24 * 3600


def test_scale_out_store_defaults_to_broker_redis() -> None:
    s = ServiceSettings(broker_url="redis://r:6379/2")
    assert not s.embedded and s.resolved_store_url == "redis://r:6379/2"


def test_rejects_plain_keys_and_inconsistent_limits() -> None:
    with pytest.raises(ValidationError, match="sha256 hex digests"):
        ServiceSettings(api_keys=["my-plain-key"])
    with pytest.raises(ValidationError, match="api_keys is empty"):
        ServiceSettings(auth_enabled=True)
    with pytest.raises(ValidationError, match="visibility_timeout_s"):
        ServiceSettings(task_time_limit_s=500, visibility_timeout_s=400)
    with pytest.raises(ValidationError, match="soft"):
        ServiceSettings(task_soft_time_limit_s=400, task_time_limit_s=360)


def test_callbacks_need_a_real_secret() -> None:
    """An empty or short secret is refused as soon as callbacks are enabled (item 4)."""
    for secret in ("", "short", "x" * 15):
        with pytest.raises(ValidationError, match="callback_secret must be at least 16"):
            ServiceSettings(callback_allowlist=["127.0.0.1"], callback_secret=secret)
    assert (
        ServiceSettings(callback_allowlist=["127.0.0.1"], callback_secret="x" * 16).callback_secret
        == "x" * 16
    )
    assert (
        ServiceSettings(callback_secret="").callback_allowlist == []
    )  # callbacks off: no secret needed


def test_admin_keys_are_digests_and_enable_auth() -> None:
    s = ServiceSettings(auth_enabled=True, admin_api_keys=hash_api_key("ops"))
    assert s.admin_api_keys == [hash_api_key("ops")] and s.api_keys == []
    with pytest.raises(ValidationError, match="sha256 hex digests"):
        ServiceSettings(admin_api_keys=["ops"])


def test_hash_key_helper(capsys: pytest.CaptureFixture[str]) -> None:
    assert auth_main(["hash-key", "secret"]) == 0
    assert capsys.readouterr().out.strip() == hash_api_key("secret")
    assert len(hash_api_key("secret")) == 64
