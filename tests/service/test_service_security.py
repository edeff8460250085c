"""Security of what a client controls: job options never name server paths, the service
does not run as root unasked."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from service_helpers import REPO, assert_error, example_files, service_env, wait_job

from api.serve import check_user
from pipeline.errors import Pano3DError
from worker.jobconfig import job_config
from worker.queue import RUN_JOB, make_celery
from worker.redis_server import free_port

PATH_OPTIONS = [
    ({"generate": {"cache_dir": "{tmp}/cache"}}, "generate.cache_dir"),
    ({"generate": {"library": "{tmp}/lib"}}, "generate.library"),
    ({"generate": {"cache_dir": "../../../{tmp}/rel"}}, "generate.cache_dir"),
]


def _options(template: dict, tmp: Path) -> dict:
    return json.loads(json.dumps(template).replace("{tmp}", str(tmp)))


@pytest.mark.parametrize("template, key", PATH_OPTIONS)
def test_a_path_option_is_refused_before_anything_is_stored(client, tmp_path, template, key):
    options = _options(template, tmp_path)
    r = client.post("/v1/jobs/text", json={"prompt": "a bedroom with a bed", "options": options})
    message = assert_error(r, 422, "invalid_options", key, "server")
    assert str(tmp_path) not in message  # the client's path is not echoed back
    r = client.post("/v1/jobs", files=example_files(), data={"options": json.dumps(options)})
    assert_error(r, 422, "invalid_options", key)
    assert list(tmp_path.iterdir()) == []  # nothing was created where the client pointed


def test_the_worker_refuses_a_path_in_a_stored_record(client, jobs, settings, tmp_path):
    # A record written by something other than the API (or by an older API) is still the
    # worker's input: it must not create or read the folder either.
    job = jobs.create(
        jobs.new(
            kind="text",
            queue="cpu",
            options={"generate": {"cache_dir": str(tmp_path / "c")}},
            text={"prompt": "a bedroom with a bed", "seed": 0, "size": 128},
        )
    )
    make_celery(settings).send_task(RUN_JOB, args=[job.id], queue="cpu")
    final = wait_job(client, job.id)
    assert final["status"] == "failed" and final["error"]["code"] == "invalid_input", final["error"]
    assert "generate.cache_dir" in final["error"]["message"] and not (tmp_path / "c").exists()


def test_job_config_takes_paths_from_the_server_only(tmp_path):
    with pytest.raises(Pano3DError, match="generate.library"):
        job_config({"generate": {"library": "/etc"}})
    config = job_config({"generate": {"candidates": 2}}, asset_library=tmp_path)
    assert config.generate.library == str(tmp_path) and config.generate.candidates == 2
    assert job_config({}).generate.library is None  # the shipped library


def test_the_service_refuses_root_unless_allowed():
    with pytest.raises(Pano3DError, match="--allow-root"):
        check_user(allow_root=False, euid=0)
    check_user(allow_root=True, euid=0)
    check_user(allow_root=False, euid=1000)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="needs to run as root")
def test_serve_as_root_stops_before_starting_anything(tmp_path):
    env = {k: v for k, v in service_env().items() if k != "PANO3D_ALLOW_ROOT"}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "serve",
            "--port",
            str(free_port()),
            "--data-dir",
            str(tmp_path / "data"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=env,
    )
    assert r.returncode == 1 and "refusing to run the service as root" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "data").exists()
