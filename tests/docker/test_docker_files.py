"""Static checks of the container files (the image itself is built and run by .ci/container).

The image installs docker/requirements.txt: it must be the project's pinned runtime closure, agree with
pyproject.toml and hold one OpenCV; the Dockerfiles and compose file must keep the service's contract (non-root,
port, health check, exec-form `gsdt serve`, GSDT_* settings that exist).
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
DOCKERFILES = [DOCKER / "Dockerfile", DOCKER / "Dockerfile.cuda"]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"docker_{name}", DOCKER / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pins(lines: list[str]) -> dict[str, str]:
    out = {}
    for line in lines:
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            out[re.sub(r"[-_.]+", "-", name).lower()] = version
    return out


def _instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out, current = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line.startswith("#") or not line:
            continue
        current += " " + line[:-1] if line.endswith("\\") else " " + line
        if not line.endswith("\\"):
            word, _, rest = current.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
            current = ""
    return out


def test_the_environment_is_the_lock():
    """.ci/setup installs the lock with --no-deps; the lock must be exactly the runtime (and dev) closure."""
    lock = _load("lock")
    assert (DOCKER / "requirements.txt").read_text() == lock.render(lock.runtime_closure()), (
        "the environment is not docker/requirements.txt: bash .ci/setup, or renew it: python3 docker/lock.py --renew"
    )
    assert (DOCKER / "requirements-dev.txt").read_text() == lock.render(lock.dev_closure(), lock.DEV_HEADER)


def test_the_lock_follows_requirement_extras():
    """selenium (dev) needs urllib3[socks]: the closure must hold what urllib3's socks extra names (PySocks)."""
    lock = _load("lock")
    assert "pysocks" in lock.dev_closure()
    assert "pysocks==" in (DOCKER / "requirements-dev.txt").read_text()


def test_every_install_takes_the_lock_without_resolving():
    """An upstream release must change nothing: setup and both images install the lock with --no-deps."""
    setup = (ROOT / ".ci" / "setup").read_text()
    assert "--no-deps -r docker/requirements.txt -r docker/requirements-dev.txt" in setup
    assert re.search(r"pip install -q pip==[\w.]+", setup), "pip itself is pinned"
    for line in setup.splitlines():
        if "pip install" in line and not line.lstrip().startswith("#"):
            assert "--no-deps" in line or "pip==" in line, f"resolves dependencies: {line.strip()}"
    for dockerfile in DOCKERFILES:
        assert re.search(r'pip install -q "\$@" --no-deps -r /tmp/requirements', dockerfile.read_text()), dockerfile


def test_lock_agrees_with_pyproject_pins():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lock = _pins((DOCKER / "requirements.txt").read_text().splitlines())
    for dep in project["dependencies"]:  # exact pins (a pin may carry an environment marker)
        req = Requirement(dep)
        (pin,) = req.specifier
        assert pin.operator == "==", f"{dep}: expected an exact pin"
        name, version = re.sub(r"[-_.]+", "-", req.name).lower(), pin.version
        assert name in lock, f"{name} (pyproject) is missing from docker/requirements.txt"
        assert lock[name].split("+")[0] == version, f"{name}: pyproject {version}, image {lock[name]}"
    assert lock["torch"].endswith("+cpu"), "the CPU image must take torch's CPU build"


def test_exactly_one_opencv_and_trackeval_without_deps():
    lock = _pins((DOCKER / "requirements.txt").read_text().splitlines())
    assert [n for n in lock if n.startswith("opencv")] == ["opencv-python-headless"]
    assert "trackeval" not in lock
    setup_pin = re.search(r"--no-deps trackeval==([\w.]+)", (ROOT / ".ci" / "setup").read_text()).group(1)
    for dockerfile in DOCKERFILES:
        assert f"--no-deps trackeval=={setup_pin}" in dockerfile.read_text(), dockerfile.name


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_contract(dockerfile: Path):
    ins = _instructions(dockerfile)
    names = [i for i, _ in ins]
    froms = [a for i, a in ins if i == "FROM"]
    assert len(froms) >= 2, "multi-stage: build tools and wheels stay in the build stage"
    assert ins[0][0] == "ARG" and ins[0][1].startswith("BASE=")
    if dockerfile.name == "Dockerfile":
        assert ins[0][1] == "BASE=python:3.11-slim"
    else:
        assert "nvidia/cuda:" in ins[0][1]
    final = ins[len(ins) - 1 - names[::-1].index("FROM"):]
    final_names = [i for i, _ in final]
    assert "COPY --from=build /opt/gsdt /opt/gsdt" in [f"{i} {a}" for i, a in final]
    user = [a for i, a in final if i == "USER"]
    assert user and not user[-1].startswith(("0", "root")), "the image must run as a non-root user"
    assert ("EXPOSE", "8000") in final
    health = [a for i, a in final if i == "HEALTHCHECK"]
    assert health and "healthcheck.py" in health[0] and "CMD [" in health[0]
    entry = [a for i, a in final if i == "ENTRYPOINT"]
    assert entry and json.loads(entry[-1]) == ["/opt/gsdt/bin/gsdt", "serve"], "exec form: gsdt serve is PID 1"
    assert final_names.index("USER") < final_names.index("ENTRYPOINT")
    env = " ".join(a for i, a in final if i == "ENV")
    assert "GSDT_HOST=0.0.0.0" in env and "GSDT_PORT=8000" in env
    fields = set(Settings.model_fields)
    for var in re.findall(r"\bGSDT_([A-Z0-9_]+)=", env):
        assert var.lower() in fields, f"ENV GSDT_{var} is not a service setting"
    text = dockerfile.read_text()
    assert "-r /tmp/requirements" in text and "COPY docker/requirements.txt" in text
    assert "--no-index --find-links /wheelhouse" in text, "the air-gapped path"
    assert not re.search(r"apt-get install[^\n]*\b(gcc|build-essential|g\+\+)\b", text)


def test_dockerignore_lets_in_what_the_dockerfile_copies():
    allowed = [line[1:] for line in (ROOT / ".dockerignore").read_text().splitlines() if line.startswith("!")]
    for dockerfile in DOCKERFILES:
        for i, args in _instructions(dockerfile):
            if i != "COPY" or args.startswith("--from"):
                continue
            for src in args.split()[:-1]:
                src = src.rstrip("/").replace("*", "")
                if src == "${WHEELHOUSE}":
                    src = "docker/wheelhouse"
                assert any(src == a or src.startswith(a + "/") for a in allowed), f"{src} is ignored"
                assert (ROOT / src).exists() or src == "README.md", f"{dockerfile.name} copies a missing {src}"


def test_compose_settings_exist_and_healthcheck():
    text = (DOCKER / "compose.yaml").read_text()
    fields = set(Settings.model_fields)
    service = text.split("my-app:")[0]  # the gsdt service (the calling app's example has its own variables)
    for var in set(re.findall(r"\bGSDT_([A-Z0-9_]+):", service)):
        assert var.lower() in fields, f"compose sets GSDT_{var}, which is not a service setting"
    assert '"/opt/gsdt/healthcheck.py"' in text and "healthcheck:" in text
    assert "dockerfile: docker/Dockerfile" in text and "context: .." in text
    assert re.search(r"^\s*#\s*my-app:", text, re.M), "a commented example of a calling service"


def test_every_setting_reads_a_gsdt_variable():
    # The container is configured only through GSDT_* variables: each setting must have one.
    for name, field in Settings.model_fields.items():
        assert Settings.model_config["env_prefix"] == "GSDT_"
        assert field.alias is None, f"{name} has an alias: its variable would not be GSDT_{name.upper()}"


@pytest.mark.parametrize(
    "script", ["build.sh", "smoke.sh", "engine.sh", "latency.sh", "../.ci/container", "../.ci/cluster"]
)
def test_shell_scripts_parse(script: str):
    subprocess.run(["bash", "-n", str(DOCKER / script)], check=True)


def test_python_helpers_compile():
    for name in ("lock", "healthcheck", "image_check", "smoke_client"):
        path = DOCKER / f"{name}.py"
        compile(path.read_text(), str(path), "exec")


def test_scale_compose_runs_three_replicas_on_redis_behind_the_shipped_proxy():
    text = (DOCKER / "compose.scale.yaml").read_text()
    fields = set(Settings.model_fields)
    replica = text.split("services:")[0]  # the x-gsdt anchor every replica is
    for var in set(re.findall(r"\bGSDT_([A-Z0-9_]+):", replica)):
        assert var.lower() in fields, f"compose.scale.yaml sets GSDT_{var}, which is not a service setting"
    assert "GSDT_REDIS_URL: redis://redis:6379/0" in replica and "image: gsdt:local" in replica
    assert '"/opt/gsdt/healthcheck.py"' in replica
    for name in ("gsdt1", "gsdt2", "gsdt3"):
        assert re.search(rf"^  {name}: \*gsdt$", text, re.M), name
    assert "./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro" in text
    assert re.search(r"command: \[\"redis-server\", \"--save\", \"\", \"--appendonly\", \"no\"", text)
    # the proxy's environment names exactly the addresses docker/haproxy.cfg reads
    config = (DOCKER / "haproxy.cfg").read_text()
    wanted = set(re.findall(r"\$\{(GSDT_[A-Z0-9_]+)\}", config))
    assert wanted == {"GSDT_PROXY_BIND", "GSDT_REPLICA_1", "GSDT_REPLICA_2", "GSDT_REPLICA_3"}
    for var in wanted:
        assert re.search(rf"^      {var}: ", text, re.M), f"the proxy service does not set {var}"


def test_haproxy_config_is_valid_and_hashes_the_session_id():
    config = (DOCKER / "haproxy.cfg").read_text()
    assert "balance hash path,field(4,/)" in config and "hash-type consistent" in config
    assert "option httpchk GET /readyz" in config
    haproxy = shutil.which("haproxy") or ("/usr/sbin/haproxy" if Path("/usr/sbin/haproxy").exists() else None)
    if haproxy is None:
        message = "haproxy is not installed (apt-get install haproxy; .ci/run installs it via .ci/cluster)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    env = {**os.environ, "GSDT_PROXY_BIND": "127.0.0.1:18000", "GSDT_REPLICA_1": "127.0.0.1:18001",
           "GSDT_REPLICA_2": "127.0.0.1:18002", "GSDT_REPLICA_3": "127.0.0.1:18003"}
    checked = subprocess.run([haproxy, "-c", "-f", str(DOCKER / "haproxy.cfg")], env=env, capture_output=True,
                             text=True, timeout=30)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "Configuration file is valid" in checked.stdout + checked.stderr
    assert "WARNING" not in checked.stdout + checked.stderr, checked.stdout + checked.stderr


@pytest.mark.parametrize("python_full_version", ["3.11.2", "3.11.7"], ids=["image-bookworm", "host"])
def test_the_lock_is_whole_for_the_images_python_too(python_full_version: str):
    """The image installs the lock with --no-deps on Debian bookworm's python3 (3.11.2): every requirement that
    applies there must be in the lock too, markers evaluated for that Python, not only for this one (redis
    needs async-timeout below 3.11.3, and the image's `pip check` failed without it)."""
    import importlib.metadata as md

    from packaging.requirements import Requirement

    lock = _pins((DOCKER / "requirements.txt").read_text().splitlines())
    env = {"python_full_version": python_full_version, "python_version": "3.11", "extra": ""}
    missing = []
    for name in lock:
        for text in md.distribution(name).requires or []:
            req = Requirement(text)
            if req.marker is not None and not req.marker.evaluate(env):
                continue
            if re.sub(r"[-_.]+", "-", req.name).lower() not in lock:
                missing.append(f"{name} needs {req}")
    assert not missing, missing
