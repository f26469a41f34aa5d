"""TLS across hosts through a reverse proxy: real nginx in front of a real sim server.

docs/deployment.md's recipe, run: ``openssl`` makes a self-signed certificate for
``localhost``, nginx (Debian's ``nginx-light``, installed by ``.ci/run``) terminates
TLS on a loopback port and proxies to a sim server holding the token, under a path
prefix. The trainer's client talks ``https://`` to it, verifying the certificate
through ``SSL_CERT_FILE``; a client that does not trust the certificate is refused.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from shared_schemas.auth import TOKEN_ENV
from shared_schemas.config import EnvConfig
from trainer_client.local_server import LocalSimServer, free_port
from trainer_client.sim_client import SimClient, SimClientError, SimUnavailable

NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
OPENSSL = shutil.which("openssl")
TOKEN = "tls-token"

pytestmark = pytest.mark.skipif(
    NGINX is None or OPENSSL is None,
    reason="nginx (Debian nginx-light, .ci/run) or openssl is not installed",
)

NGINX_CONF = """
worker_processes 1;
pid {root}/nginx.pid;
error_log {root}/error.log warn;
{user}
events {{ worker_connections 64; }}
http {{
    access_log {root}/access.log;
    client_body_temp_path {root}/body;
    proxy_temp_path {root}/proxy;
    fastcgi_temp_path {root}/fastcgi;
    uwsgi_temp_path {root}/uwsgi;
    scgi_temp_path {root}/scgi;
    upstream sim {{ server 127.0.0.1:{sim_port}; keepalive 8; }}
    server {{
        listen 127.0.0.1:{port} ssl;
        server_name localhost;
        ssl_certificate {root}/cert.pem;
        ssl_certificate_key {root}/key.pem;
        location /sim1/ {{
            proxy_pass http://sim/;
            proxy_http_version 1.1;
            proxy_set_header Connection "";
            proxy_set_header X-Request-ID $request_id;
            proxy_read_timeout 120s;
            client_max_body_size 1m;
        }}
    }}
}}
"""


@pytest.fixture(scope="module")
def proxy(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    assert NGINX is not None and OPENSSL is not None
    root = tmp_path_factory.mktemp("tls")
    subject = ["-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost"]
    files = ["-keyout", str(root / "key.pem"), "-out", str(root / "cert.pem")]
    subprocess.run(
        [OPENSSL, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", *subject, *files],
        check=True,
        capture_output=True,
        timeout=60,
    )
    port = free_port()
    with LocalSimServer(log_path=root / "sim.log", env={TOKEN_ENV: TOKEN}) as sim_url:
        sim_port = int(sim_url.rsplit(":", 1)[1])
        user = "user root;" if os.geteuid() == 0 else ""
        conf = NGINX_CONF.format(root=root, port=port, sim_port=sim_port, user=user)
        (root / "nginx.conf").write_text(conf)
        nginx = subprocess.Popen(
            [NGINX, "-p", str(root), "-c", str(root / "nginx.conf"), "-g", "daemon off;"],
            stdout=subprocess.DEVNULL,
            stderr=open(root / "nginx.out", "wb"),  # noqa: SIM115
            start_new_session=True,
        )
        try:
            url = f"https://localhost:{port}/sim1"
            trust = {**os.environ, "SSL_CERT_FILE": str(root / "cert.pem")}
            for _ in range(100):  # ~10 s at most
                if nginx.poll() is not None:
                    pytest.fail(f"nginx exited: {(root / 'nginx.out').read_text()}")
                if _answers(url, trust):
                    break
                time.sleep(0.1)
            else:
                pytest.fail("nginx never answered")
            yield url, root
        finally:
            os.killpg(nginx.pid, signal.SIGTERM)
            try:
                nginx.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(nginx.pid, signal.SIGKILL)
                nginx.wait(timeout=5)


def _answers(url: str, env: dict[str, str]) -> bool:
    """A health request through the proxy, from a child that trusts the certificate."""
    probe = (
        "import sys; from trainer_client.sim_client import SimClient, SimUnavailable\n"
        "try:\n    SimClient(sys.argv[1], timeout_s=2, token='').health()\n"
        "except SimUnavailable:\n    sys.exit(1)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe, url], env=env, capture_output=True, timeout=30, check=False
    )
    return done.returncode == 0


def test_the_trainer_client_trains_through_the_tls_proxy(
    proxy: tuple[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    url, root = proxy
    monkeypatch.setenv("SSL_CERT_FILE", str(root / "cert.pem"))
    with SimClient(url, timeout_s=20, token=TOKEN) as client:
        assert client.info().service == "chaser-sim"
        env_id = client.create_env(
            EnvConfig.model_validate({"camera": {"width": 64, "height": 48}})
        ).env_id
        client.reset(env_id, seed=2)
        for _ in range(5):
            client.step_batch({env_id: [0.1, 0.0, 0.0, 0.0]})  # one kept-alive TLS connection
        assert len(client.render(env_id, fmt="jpeg")) > 100
        client.delete_env(env_id)
    with SimClient(url, timeout_s=20, token="") as client, pytest.raises(SimClientError) as no:
        client.list_envs()
    assert no.value.status == 401, "the token still guards the server behind the proxy"


def test_an_untrusted_certificate_is_refused(
    proxy: tuple[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    url, _ = proxy
    monkeypatch.delenv("SSL_CERT_FILE", raising=False)
    with SimClient(url, timeout_s=5, token=TOKEN) as client, pytest.raises(SimUnavailable) as bad:
        client.info()
    assert "CERTIFICATE_VERIFY_FAILED" in bad.value.reason
