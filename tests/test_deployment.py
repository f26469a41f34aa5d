"""Docker images, compose and Kubernetes manifests, checked without a Docker engine.

No engine runs on this machine, so these tests check what can be checked without
one: each Dockerfile's instructions (slim base, CPU torch with a CUDA build argument,
a non-root user, the port, a health check of ``/healthz``, a ``chaser`` command that
parses), that the files the images copy build the package with its data files,
that ``compose.yaml`` and ``docker/k8s`` agree with each other and with the
settings the services read (images, ports, environment variables, probes), and
then the images' own commands run here for real: a server started with a
Dockerfile's command and environment (bound to loopback instead of every address),
probed by that Dockerfile's ``HEALTHCHECK`` command.
"""

from __future__ import annotations

import fnmatch
import http.client
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml

from chaser.cli import build_parser
from detector_service.settings import DetectorServerSettings
from sim_server.settings import SimServerSettings
from trainer_client.local_server import free_port
from trainer_client.settings import TrainerSettings

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("sim", "detector", "trainer")
SETTINGS: dict[str, Any] = {
    "sim": SimServerSettings,
    "detector": DetectorServerSettings,
    "trainer": TrainerSettings,
}
PORT_VAR = {"sim": "CHASER_SIM_PORT", "detector": "CHASER_DETECTOR_PORT"}
HOST_VAR = {"sim": "CHASER_SIM_HOST", "detector": "CHASER_DETECTOR_HOST"}
PYTHON_VARS = {
    "PYTHONDONTWRITEBYTECODE",
    "PYTHONUNBUFFERED",
    "PIP_NO_CACHE_DIR",
    "PIP_DISABLE_PIP_VERSION_CHECK",
}
NON_ROOT_UID = 10001


# ---- parsing ----------------------------------------------------------------------------


@dataclass
class Dockerfile:
    path: Path
    instructions: list[tuple[str, str]] = field(default_factory=list)

    @classmethod
    def read(cls, path: Path) -> Dockerfile:
        lines: list[str] = []
        pending = ""
        for raw in path.read_text().splitlines():
            line = raw.strip()
            if not pending and (not line or line.startswith("#")):
                continue
            if line.endswith("\\"):
                pending += line[:-1] + " "
                continue
            lines.append(pending + line)
            pending = ""
        assert not pending, f"{path}: a continuation line ends the file"
        out = cls(path)
        for line in lines:
            word, _, rest = line.partition(" ")
            out.instructions.append((word.upper(), rest.strip()))
        return out

    def all(self, word: str) -> list[str]:
        return [rest for w, rest in self.instructions if w == word]

    def one(self, word: str) -> str:
        found = self.all(word)
        assert len(found) == 1, f"{self.path.name}: expected one {word}, found {len(found)}"
        return found[0]

    def env(self) -> dict[str, str]:
        values: dict[str, str] = {}
        for rest in self.all("ENV"):
            for item in shlex.split(rest):
                key, _, value = item.partition("=")
                values[key] = value
        return values

    def args(self) -> dict[str, str]:
        return dict(a.partition("=")[::2] for a in self.all("ARG"))

    def exec_form(self, word: str) -> list[str]:
        return list(json.loads(self.one(word)))

    def healthcheck_command(self) -> list[str] | None:
        rest = self.one("HEALTHCHECK")
        if rest == "NONE":
            return None
        command = rest[rest.index("CMD ") + 4 :]
        return list(json.loads(command))


def dockerfile(service: str) -> Dockerfile:
    return Dockerfile.read(ROOT / "docker" / f"{service}.Dockerfile")


def dockerignore() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    return [x.strip() for x in lines if x.strip() and not x.startswith("#")]


def ignored(relative: str, patterns: list[str]) -> bool:
    parts = relative.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    for pattern in patterns:
        if pattern.startswith("**/"):
            tail = pattern[3:]
            if any(fnmatch.fnmatch("/".join(parts[i:]), tail) for i in range(len(parts))):
                return True
            if any(fnmatch.fnmatch(p, tail) for p in parts):
                return True
        elif any(fnmatch.fnmatch(p, pattern) for p in prefixes):
            return True
    return False


def interpolate(value: object) -> str:
    """Compose's ``${VAR:-default}`` with nothing set: the default."""
    return re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", r"\1", str(value))


def compose() -> dict[str, Any]:
    doc = yaml.safe_load((ROOT / "compose.yaml").read_text())
    assert isinstance(doc, dict)
    return doc


def compose_env(service: str) -> dict[str, str]:
    env = compose()["services"][service]["environment"]
    assert isinstance(env, dict), "environment as a mapping"
    return {k: interpolate(v) for k, v in env.items()}


def k8s_documents() -> list[dict[str, Any]]:
    docs: list[dict[str, Any]] = []
    for path in sorted((ROOT / "docker" / "k8s").glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(path.read_text()) if d]
    return docs


def k8s(kind: str, name: str) -> dict[str, Any]:
    found = [d for d in k8s_documents() if d["kind"] == kind and d["metadata"]["name"] == name]
    assert len(found) == 1, f"expected one {kind} {name}, found {len(found)}"
    return found[0]


def k8s_container(service: str) -> dict[str, Any]:
    kind = "Job" if service == "trainer" else "Deployment"
    containers = k8s(kind, service)["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1
    container: dict[str, Any] = containers[0]
    return container


def k8s_env(service: str) -> dict[str, Any]:
    return {e["name"]: e.get("value", e.get("valueFrom")) for e in k8s_container(service)["env"]}


def read_vars(service: str) -> set[str]:
    return set(SETTINGS[service].env_names().values())


def deploy_vars(service: str) -> set[str]:
    module = sys.modules[SETTINGS[service].__module__]
    names = SETTINGS[service].env_names()
    return {names[f] for f in module.DEPLOY_FIELDS}


# ---- Dockerfiles --------------------------------------------------------------------------


@pytest.mark.parametrize("service", SERVICES)
def test_dockerfile_instructions(service: str) -> None:
    image = dockerfile(service)
    base = image.one("FROM")
    assert re.fullmatch(r"python:\$\{PYTHON_VERSION\}-slim", base), base
    assert image.args()["PYTHON_VERSION"] == "3.11"
    # CPU torch by default, a build argument for the CUDA build.
    assert image.args()["TORCH_INDEX"] == "https://download.pytorch.org/whl/cpu"
    runs = image.all("RUN")
    assert any("--index-url" in r and "${TORCH_INDEX}" in r for r in runs)
    assert runs.index(next(r for r in runs if "TORCH_INDEX" in r)) < runs.index(
        next(r for r in runs if "pip install ." in r)
    ), "torch first, so the package's torch requirement is already met by the CPU build"
    # A non-root user, after everything that needs root.
    user = image.one("USER")
    assert user.split(":")[0] == str(NON_ROOT_UID), "a numeric non-root uid (runAsNonRoot)"
    words = [w for w, _ in image.instructions]
    assert words.index("USER") > max(i for i, w in enumerate(words) if w == "RUN")
    assert any(f"--uid {NON_ROOT_UID}" in r for r in runs)
    # Configuration by environment: every variable set is one the service reads.
    env = image.env()
    assert set(env) - PYTHON_VARS <= read_vars(service), set(env) - PYTHON_VARS
    # The command is a real `chaser` command.
    command = image.exec_form("CMD")
    assert command[0] == "chaser"
    build_parser().parse_args(command[1:])
    if service != "trainer":
        assert image.one("STOPSIGNAL") == "SIGTERM", "the server drains on SIGTERM"


@pytest.mark.parametrize("service", ["sim", "detector"])
def test_server_images_listen_beyond_loopback_and_probe_healthz(service: str) -> None:
    image = dockerfile(service)
    env = image.env()
    assert env[HOST_VAR[service]] == "0.0.0.0", "a container must listen beyond loopback"
    assert image.one("EXPOSE") == env[PORT_VAR[service]]
    assert image.healthcheck_command() == ["python", "-m", "chaser.healthcheck", service]
    rest = image.one("HEALTHCHECK")
    assert "--interval=" in rest and "--timeout=" in rest and "--start-period=" in rest


def test_trainer_image_has_no_server_to_probe_and_a_writable_run_volume() -> None:
    image = dockerfile("trainer")
    assert image.healthcheck_command() is None, "HEALTHCHECK NONE, said on purpose"
    assert json.loads(image.one("VOLUME")) == ["/runs"]
    assert image.env()["CHASER_TRAIN_OUT"].startswith("/runs/")
    assert any("chown 10001:10001 /runs" in r for r in image.all("RUN"))
    assert "--resume" in image.exec_form("CMD"), "a restarted container continues its run"


def test_the_files_the_images_copy_build_the_package(tmp_path: Path) -> None:
    """Copy what the Dockerfiles COPY (less .dockerignore) and build the wheel from it."""
    patterns = dockerignore()
    sources: set[str] = set()
    for service in SERVICES:
        for rest in dockerfile(service).all("COPY"):
            *srcs, _ = rest.split()
            sources.update(srcs)
    context = tmp_path / "context"
    for src in sorted(sources):
        path = ROOT / src
        assert path.exists(), f"COPY {src}: not in the repository"
        assert not ignored(src, patterns), f"COPY {src}: excluded by .dockerignore"
        files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
        for file in files:
            relative = file.relative_to(ROOT).as_posix()
            if ignored(relative, patterns):
                continue
            (context / relative).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(file, context / relative)
    assert not list(context.rglob("__pycache__")), ".dockerignore keeps caches out"
    wheels = tmp_path / "wheels"
    pip = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
    build = subprocess.run(
        [*pip, "-w", str(wheels), str(context)],
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("chaser-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in (
        "chaser/healthcheck.py",
        "sim_server/assets/quadrotor.urdf",
        "sim_server/assets/airframe.json",
        "sim_server/assets/view.html",
        "trainer_client/policies/shipped.pt",
    ):
        assert needed in names, f"the image would lack {needed}"
    weights = ROOT / "detector_service" / "weights" / "detector.pt"
    if weights.exists():
        assert "detector_service/weights/detector.pt" in names


def test_dockerignore_keeps_the_context_small() -> None:
    patterns = dockerignore()
    for path in (".git", ".venv", "runs/x/checkpoint.pt", "data/frames/1.png", "tests/x.py"):
        assert ignored(path, patterns), path
    assert ignored("sim_server/__pycache__/app.cpython-311.pyc", patterns)
    for path in ("sim_server/app.py", "pyproject.toml", "README.md"):
        assert not ignored(path, patterns), path


# ---- compose ------------------------------------------------------------------------------


def test_compose_structure() -> None:
    doc = compose()
    services = doc["services"]
    assert set(services) == set(SERVICES)
    for name in SERVICES:
        service = services[name]
        assert service["image"] == f"chaser-{name}:latest"
        build = service["build"]
        assert (ROOT / build["context"] / build["dockerfile"]).resolve() == (
            ROOT / "docker" / f"{name}.Dockerfile"
        )
        assert "container_name" not in service, "a fixed name would break --scale"
    # Start order by health, not by start.
    assert services["sim"]["depends_on"] == {"detector": {"condition": "service_healthy"}}
    assert services["trainer"]["depends_on"] == {"sim": {"condition": "service_healthy"}}
    # Health checks: the images' own probe of /healthz.
    for name in ("sim", "detector"):
        check = services[name]["healthcheck"]
        assert check["test"] == ["CMD", *(dockerfile(name).healthcheck_command() or [])]
        assert {"interval", "timeout", "retries", "start_period"} <= set(check)
    # Runs and checkpoints in a named volume.
    (mount,) = services["trainer"]["volumes"]
    volume, _, target = mount.partition(":")
    assert volume in doc["volumes"] and target == "/runs"
    assert compose_env("trainer")["CHASER_TRAIN_OUT"].startswith(target + "/")
    # The sim scales: no single host port, a range of at least 4, on loopback only.
    for spec in services["sim"]["ports"]:
        host_part, _, container = spec.rpartition(":")
        address, _, host_ports = host_part.partition(":")
        assert address == "127.0.0.1" and container == compose_env("sim")["CHASER_SIM_PORT"]
        low, _, high = host_ports.partition("-")
        assert high and int(high) - int(low) + 1 >= 4
    for spec in services["detector"].get("ports", []):
        assert spec.startswith("127.0.0.1:"), "published on the host's loopback only"
    # Graceful stop: longer than the sim's drain.
    grace = int(str(services["sim"]["stop_grace_period"]).rstrip("s"))
    assert grace > SimServerSettings().graceful_timeout_s


@pytest.mark.parametrize("service", SERVICES)
def test_compose_sets_what_each_service_reads(service: str) -> None:
    env = compose_env(service)
    assert deploy_vars(service) <= set(env), deploy_vars(service) - set(env)
    unread = set(env) - read_vars(service)
    assert not unread, f"set in compose but not read by the {service}: {unread}"
    assert env["CHASER_TOKEN"] == "", "the token comes from the user's environment, off by default"
    raw = compose()["services"][service]["environment"]["CHASER_TOKEN"]
    assert raw == "${CHASER_TOKEN:-}"
    SETTINGS[service].from_env(environ=env)  # valid as the service will read it


def test_compose_wires_the_services_to_each_other() -> None:
    sim, det, trainer = (compose_env(s) for s in SERVICES)
    assert sim["CHASER_DETECTOR_URL"] == f"http://detector:{det['CHASER_DETECTOR_PORT']}"
    assert trainer["CHASER_SIMS"] == f"dns+http://sim:{sim['CHASER_SIM_PORT']}"
    assert sim["CHASER_SIM_HOST"] == det["CHASER_DETECTOR_HOST"] == "0.0.0.0"


# ---- Kubernetes ---------------------------------------------------------------------------


def test_k8s_has_the_expected_objects() -> None:
    sim_service = k8s("Service", "sim")
    assert sim_service["spec"]["clusterIP"] == "None", "headless: DNS lists every pod"
    assert k8s("Service", "detector")["spec"].get("clusterIP") != "None"
    k8s("Deployment", "sim")
    k8s("Deployment", "detector")
    job = k8s("Job", "trainer")
    assert job["spec"]["template"]["spec"]["restartPolicy"] == "OnFailure"
    claim = job["spec"]["template"]["spec"]["volumes"][0]["persistentVolumeClaim"]["claimName"]
    k8s("PersistentVolumeClaim", claim)
    kustomization = yaml.safe_load((ROOT / "docker" / "k8s" / "kustomization.yaml").read_text())
    listed = set(kustomization["resources"])
    on_disk = {p.name for p in (ROOT / "docker" / "k8s").glob("*.yaml")} - {"kustomization.yaml"}
    assert listed == on_disk
    for name in ("sim", "detector"):
        service, deployment = k8s("Service", name), k8s("Deployment", name)
        labels = deployment["spec"]["template"]["metadata"]["labels"]
        assert service["spec"]["selector"].items() <= labels.items()
        assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()


@pytest.mark.parametrize("service", SERVICES)
def test_k8s_agrees_with_compose(service: str) -> None:
    container = k8s_container(service)
    assert container["image"] == compose()["services"][service]["image"]
    env = k8s_env(service)
    ours = compose_env(service)
    assert set(env) == set(ours), set(env) ^ set(ours)
    token = env["CHASER_TOKEN"]["secretKeyRef"]
    assert token["optional"] is True, "runs without the secret, like compose without the token"
    raw = compose()["services"][service]["environment"]
    for name, value in raw.items():
        if name == "CHASER_TOKEN" or "${" in str(value):
            continue
        assert env[name] == str(value), f"{service} {name}: {env[name]!r} vs compose {value!r}"
    pod = k8s("Job" if service == "trainer" else "Deployment", service)["spec"]["template"]
    assert pod["spec"]["securityContext"]["runAsNonRoot"] is True
    assert pod["spec"]["securityContext"]["runAsUser"] == NON_ROOT_UID
    if service == "trainer":
        assert env["CHASER_SIMS_MIN"] == str(k8s("Deployment", "sim")["spec"]["replicas"])
        mount = container["volumeMounts"][0]["mountPath"]
        assert env["CHASER_TRAIN_OUT"].startswith(mount + "/")
        return
    port = int(ours[PORT_VAR[service]])
    assert [p["containerPort"] for p in container["ports"]] == [port]
    assert k8s("Service", service)["spec"]["ports"][0]["port"] == port
    for probe in ("readinessProbe", "livenessProbe"):
        assert container[probe]["httpGet"] == {"path": "/healthz", "port": port}
    grace = pod["spec"]["terminationGracePeriodSeconds"]
    assert str(grace) + "s" == compose()["services"][service]["stop_grace_period"]


# ---- the images' commands, run here ---------------------------------------------------------


def image_environment(service: str, port: int, extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CHASER_")}
    env.update(dockerfile(service).env())
    env.update(compose_env(service))
    env.update({HOST_VAR[service]: "127.0.0.1", PORT_VAR[service]: str(port), **extra})
    return env


def healthcheck(service: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    command = dockerfile(service).healthcheck_command()
    assert command is not None and command[0] == "python"
    return subprocess.run(
        [sys.executable, *command[1:]],
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )


@pytest.mark.parametrize("service", ["sim", "detector"])
def test_image_command_serves_and_its_healthcheck_passes(
    service: str, fresh_weights: Path, tmp_path: Path
) -> None:
    port = free_port()
    extra = {"CHASER_TOKEN": "k8s-secret"}
    if service == "detector":
        extra["CHASER_DETECTOR_WEIGHTS"] = str(fresh_weights)
    env = image_environment(service, port, extra)
    assert healthcheck(service, env).returncode == 1, "nothing listens yet: unhealthy"
    command = dockerfile(service).exec_form("CMD")
    log = open(tmp_path / "server.log", "wb")  # noqa: SIM115
    server = subprocess.Popen(
        [sys.executable, "-m", "chaser", *command[1:]],
        env=env,
        stdout=log,
        stderr=log,
        start_new_session=True,
    )
    try:
        for _ in range(300):  # about 60 s at most
            if server.poll() is not None:
                pytest.fail(f"exited {server.returncode}: {(tmp_path / 'server.log').read_text()}")
            if healthcheck(service, env).returncode == 0:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the health check never passed")
        # The token guards everything else; the probe never needed it.
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", "/v1/info")
        assert conn.getresponse().status == 401
        conn.close()
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=5)
        log.close()
