"""The compose file's worker command and healthcheck, run against a real Celery worker.

No Docker engine runs here, so this does what Docker would: the worker runs the compose
``command`` verbatim (broker pointed at the Redis on 127.0.0.1:6379), and the
healthcheck's ``test`` goes through compose's interpolation and then, for ``CMD-SHELL``,
through ``/bin/sh -c`` with ``HOSTNAME`` set to the host name, as in a container.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml
from services import redis_or_skip

from toothseg_service.testing import base_env, model_for_tests

pytestmark = pytest.mark.redis

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker" / "compose.yaml"
REDIS_DB = 9


def _interp(text: str, env: dict[str, str]) -> str:
    """Compose's variable interpolation of ``text``.

    ``$$`` is a literal ``$``; ``$VAR``, ``${VAR}``, ``${VAR:-default}`` and
    ``${VAR:?message}`` are taken from ``env``, the environment of ``docker compose``
    (an unset variable becomes ``""``).
    """
    out, i = [], 0
    pattern = re.compile(r"\$\$|\$\{(\w+)(?:(:[-?])([^}]*))?\}|\$(\w+)")
    for m in pattern.finditer(text):
        out.append(text[i : m.start()])
        i = m.end()
        if m.group(0) == "$$":
            out.append("$")
            continue
        name = m.group(1) or m.group(4)
        op, arg, val = m.group(2), m.group(3) or "", env.get(m.group(1) or m.group(4), "")
        if op == ":-" and not val:
            val = arg
        elif op == ":?" and not val:
            raise ValueError(f"compose: {name}: {arg}")
        out.append(val)
    out.append(text[i:])
    return "".join(out)


def test_interpolation_rules():
    assert (
        _interp('ping -d "celery@$$HOSTNAME"', {"HOSTNAME": "host-machine"})
        == 'ping -d "celery@$HOSTNAME"'
    )
    assert _interp("celery@$HOSTNAME", {"HOSTNAME": "host-machine"}) == "celery@host-machine"
    assert _interp("${A:-x} ${B} $C", {"B": "b"}) == "x b "
    with pytest.raises(ValueError):
        _interp("${K:?set K}", {})


def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_worker_healthcheck_is_a_shell_command():
    hc = _compose()["services"]["worker"]["healthcheck"]
    assert hc["test"][0] == "CMD-SHELL" and len(hc["test"]) == 2
    cmd = _interp(hc["test"][1], {})
    assert '"celery@$HOSTNAME"' in cmd  # left for the container's shell to expand


def _seconds(text: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)s", str(text))
    assert m, f"compose duration {text!r} is not in seconds"
    return float(m.group(1))


@pytest.fixture(scope="module")
def worker(tmp_path_factory: pytest.TempPathFactory):
    r = redis_or_skip(REDIS_DB)
    d = tmp_path_factory.mktemp("compose-worker")
    doc = _compose()
    svc = doc["services"]["worker"]
    prefix = f"tshc-{uuid.uuid4().hex[:8]}:"
    # the compose environment, with placeholders filled as a deployment would
    env = {
        k: _interp(str(v), {"TOOTHSEG_API_KEYS": "a" * 64}) for k, v in svc["environment"].items()
    }
    env.update(
        {
            "TOOTHSEG_BROKER_URL": f"redis://127.0.0.1:6379/{REDIS_DB}",  # compose: redis://redis:6379/0
            "TOOTHSEG_REDIS_PREFIX": prefix,
            "TOOTHSEG_DATA_DIR": str(d / "data"),
            "TOOTHSEG_MODEL_PATH": str(model_for_tests(d)),
            "TOOTHSEG_ONNX_THREADS": "1",
        }
    )
    full = base_env(env)
    full["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{full.get('PATH', '')}"
    command = [str(c) for c in svc["command"]]
    assert command[:4] == ["celery", "-A", "toothseg_worker", "worker"]
    log = open(d / "worker.log", "ab")  # noqa: SIM115
    proc = subprocess.Popen(
        command, env=full, stdout=log, stderr=subprocess.STDOUT, cwd=d, start_new_session=True
    )
    log.close()
    try:
        yield {"env": full, "hc": svc["healthcheck"], "proc": proc, "log": d / "worker.log"}
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        for k in r.scan_iter(match=prefix + "*", count=500):
            r.delete(k)
        r.close()


def _run_test(
    test: list[str], env: dict[str, str], hostname: str, timeout: float
) -> tuple[int, float, str]:
    """Run a compose healthcheck ``test`` the way Docker does; (exit code, seconds, output)."""
    env = {**env, "HOSTNAME": hostname}  # Docker sets HOSTNAME to the container's host name
    kind, *rest = test
    if kind == "CMD-SHELL":
        argv = ["/bin/sh", "-c", _interp(rest[0], {})]
    else:
        assert kind == "CMD"
        argv = [_interp(a, {}) for a in rest]  # exec form: no shell, nothing expands $HOSTNAME
    t0 = time.monotonic()
    try:
        p = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return 124, time.monotonic() - t0, "timed out"
    return p.returncode, time.monotonic() - t0, p.stdout + p.stderr


def test_healthcheck_passes_against_the_running_worker(worker):
    hc = worker["hc"]
    timeout = _seconds(hc["timeout"])
    budget = _seconds(hc["start_period"]) + _seconds(hc["interval"]) * hc["retries"]
    host = socket.gethostname()  # the worker's node name is celery@<its host name>
    deadline = time.monotonic() + budget
    rc, took, out = 1, 0.0, ""
    while time.monotonic() < deadline:
        assert worker["proc"].poll() is None, worker["log"].read_text()[-3000:]
        rc, took, out = _run_test(hc["test"], worker["env"], host, timeout)
        if rc == 0:
            break
        time.sleep(1)
    assert rc == 0, (
        f"healthcheck never passed within {budget:.0f} s: "
        f"{out}\n{worker['log'].read_text()[-2000:]}"
    )
    assert took < timeout, f"healthcheck took {took:.1f} s, compose allows {timeout:.0f} s"
    assert f"celery@{host}: OK" in out and "pong" in out


def test_healthcheck_fails_for_another_host_and_in_exec_form(worker):
    hc = worker["hc"]
    timeout = _seconds(hc["timeout"])
    host = socket.gethostname()
    # the worker is up (the previous test saw it) ...
    assert _run_test(hc["test"], worker["env"], host, timeout)[0] == 0
    # ... a container whose worker is not this one fails the check
    rc, _, out = _run_test(hc["test"], worker["env"], f"not-{host}", timeout)
    assert rc != 0, out
    # and the old exec form never passes: "celery@$HOSTNAME" reaches celery unexpanded
    old = [
        "CMD",
        "celery",
        "-A",
        "toothseg_worker",
        "inspect",
        "ping",
        "--timeout",
        "5",
        "-d",
        "celery@$$HOSTNAME",
    ]
    rc, _, out = _run_test(old, worker["env"], host, timeout)
    assert rc != 0, out
