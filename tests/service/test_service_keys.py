"""API keys: 401 without a valid key, per-key isolation (404 for another key's job),
the keys file, `pano3d keys create`, and no public bind without keys."""

from __future__ import annotations

import subprocess
import sys

import pytest
from deployment import wait_for
from service_helpers import FAST, REPO, service_env, wait_job

from api.keys import KeyRing, hash_line, new_key
from api.serve import check_bind
from pipeline.errors import Pano3DError
from worker.redis_server import free_port

TEXT = {"prompt": "a bedroom with a double bed", "seed": 4, "size": 128, "options": FAST}


def assert_401(r) -> None:
    assert r.status_code == 401, r.text
    assert r.json()["code"] == "unauthorized" and r.headers["www-authenticate"].startswith("Bearer")


@pytest.fixture(scope="module")
def alices_job(deployment):
    with deployment.client("alice") as alice:
        r = alice.post("/v1/jobs/text", json=TEXT)
        assert r.status_code == 202, r.text
        final = wait_job(alice, r.json()["id"])
    assert final["status"] == "succeeded", final["error"]
    return final


def test_no_key_or_a_wrong_key_is_401(deployment, alices_job):
    job_url = f"/v1/jobs/{alices_job['id']}"
    with deployment.client(None) as anonymous:
        for method, url in [
            ("GET", "/v1/jobs"),
            ("GET", job_url),
            ("GET", job_url + "/events"),
            ("GET", job_url + "/files/scene.glb"),
            ("DELETE", job_url),
            ("POST", "/v1/jobs/text"),
        ]:
            assert_401(anonymous.request(method, url))
        forged = new_key()  # well-formed, never issued
        alice_id = deployment.key_ids["alice"]
        same_id = f"p3d_{alice_id}_{forged.split('_', 2)[2]}"  # alice's id with another secret
        for header in (
            f"Bearer {forged}",
            f"Bearer {same_id}",
            "Bearer nope",
            "Basic YWxpY2U6eA==",
            f"bearer{deployment.keys['alice']}",
        ):
            r = anonymous.get(job_url, headers={"Authorization": header})
            assert_401(r)
        assert (
            'error="invalid_token"'
            in anonymous.get(job_url, headers={"Authorization": f"Bearer {forged}"}).headers["www-authenticate"]
        )
    # Health and docs stay open (probes and scrapers carry no key).
    with deployment.client(None) as anonymous:
        assert anonymous.get("/healthz").status_code == 200 and anonymous.get("/readyz").status_code == 200


def test_another_keys_job_is_404_everywhere(deployment, alices_job):
    job_id = alices_job["id"]
    assert alices_job["owner"] == deployment.key_ids["alice"]
    with deployment.client("alice") as alice, deployment.client("bob") as bob:
        assert alice.get(f"/v1/jobs/{job_id}").status_code == 200
        assert alice.get(f"/v1/jobs/{job_id}/files/scene.glb", follow_redirects=True).status_code == 200
        assert job_id in [j["id"] for j in alice.get("/v1/jobs").json()["jobs"]]
        missing = bob.get("/v1/jobs/j_000000000000_0000000000").json()
        for method, url in [
            ("GET", f"/v1/jobs/{job_id}"),
            ("GET", f"/v1/jobs/{job_id}/events"),
            ("GET", f"/v1/jobs/{job_id}/files/scene.glb"),
            ("HEAD", f"/v1/jobs/{job_id}/files/scene.glb"),
            ("DELETE", f"/v1/jobs/{job_id}"),
        ]:
            r = bob.request(method, url)
            assert r.status_code == 404, (method, url, r.text)
            if method != "HEAD":  # the same answer as for a job that does not exist
                assert r.json()["code"] == "not_found" and r.json()["message"].startswith("no job")
        assert missing["code"] == "not_found"
        assert job_id not in [j["id"] for j in bob.get("/v1/jobs").json()["jobs"]]
        assert alice.get(f"/v1/jobs/{job_id}").json()["status"] == "succeeded"  # bob's DELETE did nothing


def test_idempotency_keys_are_per_api_key(deployment):
    body = {**TEXT, "seed": 5}
    headers = {"Idempotency-Key": "shared-key-1"}
    with deployment.client("alice") as alice, deployment.client("bob") as bob:
        a = alice.post("/v1/jobs/text", json=body, headers=headers).json()
        b = bob.post("/v1/jobs/text", json=body, headers=headers).json()
        assert a["id"] != b["id"] and a["owner"] != b["owner"]
        for client, job in ((alice, a), (bob, b)):
            client.delete(f"/v1/jobs/{job['id']}")


def test_a_key_added_to_the_file_works_without_a_restart(deployment):
    key = new_key()
    with deployment.client(None) as c:
        auth = {"Authorization": f"Bearer {key}"}
        assert_401(c.get("/v1/jobs", headers=auth))
        with open(deployment.keys_file, "a") as f:
            f.write(hash_line(key, "late") + "\n")
        wait_for(lambda: c.get("/v1/jobs", headers=auth).status_code == 200, 10, "the new key being accepted", 0.3)


def test_keys_create_prints_the_key_then_its_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "keys", "create", "--name", "ci-bot"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    key, line = r.stdout.splitlines()
    secret = key.split("_", 2)[2]  # the secret itself may contain "_"
    assert key.startswith("p3d_") and line.endswith(" ci-bot") and secret not in line
    (tmp_path / "keys.txt").write_text(line + "\n")
    ring = KeyRing(tmp_path / "keys.txt")
    assert ring.verify(key).name == "ci-bot" and ring.verify(new_key()) is None and len(ring) == 1


def test_a_public_bind_needs_keys(tmp_path):
    env = service_env()
    command = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "serve",
        "--host",
        "0.0.0.0",
        "--port",
        str(free_port()),
        "--data-dir",
        str(tmp_path / "data"),
    ]
    r = subprocess.run(command, capture_output=True, text=True, timeout=60, cwd=REPO, env=env)
    assert r.returncode == 1 and "refusing to listen on 0.0.0.0 without API keys" in r.stderr
    assert not (tmp_path / "data").exists()  # refused before starting anything
    (tmp_path / "keys.txt").write_text("# no keys yet\n")
    r = subprocess.run(
        command + ["--keys-file", str(tmp_path / "keys.txt")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=env,
    )
    assert r.returncode == 1 and "holds no keys" in r.stderr
    (tmp_path / "keys.txt").write_text(hash_line(new_key(), "ops") + "\n")
    for host in ("0.0.0.0", "::", "192.0.2.7", "example.com"):
        check_bind(host, KeyRing(tmp_path / "keys.txt"))
    for host in ("127.0.0.1", "localhost", "::1"):
        check_bind(host, KeyRing(None))
    with pytest.raises(Pano3DError, match="without API keys"):
        check_bind("example.com", KeyRing(None))


def test_a_malformed_keys_file_names_the_line(tmp_path):
    (tmp_path / "keys.txt").write_text(hash_line(new_key(), "ok") + "\nnot a key line\n")
    with pytest.raises(Pano3DError, match="line 2"):
        KeyRing(tmp_path / "keys.txt")
    (tmp_path / "keys.txt").write_text(new_key() + "\n")  # both lines of `keys create` appended
    with pytest.raises(Pano3DError, match="line 1 is an API key itself"):
        KeyRing(tmp_path / "keys.txt")
