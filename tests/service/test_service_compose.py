"""docker-compose.yml: what the README documents, the settings it uses exist, and
(where a docker client with compose exists) `docker compose config` accepts it. No
Docker engine is needed: nothing is built or started."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest
import yaml
from service_helpers import REPO

from service.env import ENV_PREFIX
from service.settings import Settings

COMPOSE = REPO / "docker-compose.yml"


def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def readme_tables() -> tuple[set[str], set[str]]:
    """(services, variables) of the README's docker compose section."""
    section = (REPO / "README.md").read_text().split("### Deploying with docker compose", 1)[1].split("\n## ", 1)[0]
    services, variables = set(), set()
    for line in section.splitlines():
        cells = line.split("|")
        if len(cells) < 3 or set(cells[1].strip()) <= {"-", " "}:
            continue
        names = re.findall(r"`([^`]+)`", cells[1])
        variables |= {n for n in names if re.fullmatch(r"[A-Z][A-Z0-9_]+", n)}
        services |= {n for n in names if re.fullmatch(r"[a-z][a-z0-9-]+", n)}
    return services, variables


def test_services_and_variables_match_the_readme():
    documented_services, documented_variables = readme_tables()
    assert set(compose()["services"]) == documented_services
    interpolated = set(re.findall(r"\$\{([A-Z0-9_]+)", COMPOSE.read_text()))
    assert interpolated == documented_variables


def test_container_settings_exist_and_are_documented():
    fields = {ENV_PREFIX + name.upper() for name in Settings.model_fields}
    settings_doc = (REPO / "docs" / "service.md").read_text()
    for name, service in compose()["services"].items():
        env = service.get("environment", {})
        for var in env:
            if var.startswith(ENV_PREFIX):
                assert var in fields, f"{name}: {var} is not a setting"
                assert f"`{var}`" in settings_doc, f"{var} is missing from docs/service.md"


def test_the_deployment_shape():
    services = compose()["services"]
    for name, service in services.items():
        assert "healthcheck" in service, f"{name} has no healthcheck"
    assert services["redis"]["command"][services["redis"]["command"].index("--appendonly") + 1] == "yes"
    gpu = services["worker-gpu"]
    assert gpu["profiles"] == ["gpu"]
    assert gpu["deploy"]["resources"]["reservations"]["devices"] == [
        {"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}
    ]
    assert services["api"]["environment"]["PANO3D_KEYS_FILE"] == "/run/secrets/pano3d_keys"
    assert services["api"]["environment"]["PANO3D_STORAGE"] == "s3"
    api = services["api"]["command"]
    assert api[api.index("--api-workers") + 1] == "${PANO3D_API_WORKERS:-1}"  # `pano3d serve`'s option
    assert "work:/data" in services["worker"]["volumes"] and "work:/data" in services["worker-gpu"]["volumes"]
    assert "models:/models:ro" in services["worker-gpu"]["volumes"]  # the weights, read-only
    assert "ENV PANO3D_DATA_DIR=/data PANO3D_MODELS_DIR=/models" in (REPO / "docker" / "Dockerfile.gpu").read_text()
    assert 'ARG EXTRAS="[gpu]"' in (REPO / "docker" / "Dockerfile.gpu").read_text()
    assert "PANO3D_WARM_BACKENDS" not in services["worker"]["environment"]  # the CPU worker loads no model
    for service in services.values():  # every image that is built exists, with its target
        build = service.get("build")
        if build:
            dockerfile = (REPO / build["dockerfile"]).read_text()
            assert "target" not in build or re.search(rf"^FROM .+ AS {build['target']}$", dockerfile, re.M)


def compose_command() -> list[str] | None:
    """`docker compose` (the plugin), else a standalone Compose v2 `docker-compose`."""
    for command in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(command[0]) is None:
            continue
        r = subprocess.run(command + ["version"], capture_output=True, text=True)
        if r.returncode == 0 and " v2." in r.stdout:
            return command
    return None


@pytest.mark.parametrize("profile", [[], ["--profile", "gpu"]], ids=["cpu", "gpu"])
def test_docker_compose_config_accepts_the_file(profile):
    command = compose_command()
    if command is None:
        pytest.skip("no docker compose (v2) here")
    r = subprocess.run(
        command + ["-f", str(COMPOSE), *profile, "config", "--quiet"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
