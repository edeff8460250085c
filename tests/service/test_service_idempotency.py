"""Idempotency-Key: replay, mismatch, in progress."""

from __future__ import annotations

import json
import uuid
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from service_helpers import FAST

from api.idempotency import IdempotencyStore

BODY = {"prompt": "an office with a desk", "seed": 1, "size": 128, "options": FAST}


@pytest.fixture(autouse=True)
def _cancel_created_jobs(client, jobs):
    """These tests only need the jobs to exist; canceling them spares the worker the runs."""
    before = {j.id for j in jobs.list(100)[0]}
    yield
    for job in jobs.list(100)[0]:
        if job.id not in before:
            jobs.request_cancel(job.id)


def post(client, key, body=BODY):
    return client.post("/v1/jobs/text", json=body, headers={"Idempotency-Key": key})


def test_same_key_same_body_returns_the_same_job(client):
    key = str(uuid.uuid4())
    first, second = post(client, key), post(client, key)
    assert first.status_code == second.status_code == 202
    assert first.json()["id"] == second.json()["id"]
    assert "idempotent-replayed" not in first.headers and second.headers["idempotent-replayed"] == "true"


def test_same_key_different_body_is_422(client):
    key = str(uuid.uuid4())
    assert post(client, key).status_code == 202
    r = post(client, key, {**BODY, "seed": 2})
    assert r.status_code == 422 and r.json()["code"] == "idempotency_key_reused"


def test_a_key_in_progress_is_409(client, rclient, settings):
    key = str(uuid.uuid4())
    lock = IdempotencyStore(rclient, settings.idempotency_ttl).lock_key(key)
    rclient.set(lock, "1", ex=30)  # what a concurrent first request holds while it creates the job
    try:
        r = post(client, key)
        assert r.status_code == 409 and r.json()["code"] == "idempotency_key_in_use" and r.headers["retry-after"]
    finally:
        rclient.delete(lock)
    assert post(client, key).status_code == 202


def test_concurrent_duplicates_create_one_job(server):
    key = str(uuid.uuid4())
    body = {**BODY, "seed": 7}

    def one(_):
        with httpx.Client(base_url=server, timeout=30) as c:
            return post(c, key, body)

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(one, range(8)))
    ids = {r.json()["id"] for r in answers if r.status_code == 202}
    assert len(ids) == 1 and all(r.status_code in (202, 409) for r in answers)


def test_a_malformed_key_is_400(client):
    r = post(client, "x" * 300)
    assert r.status_code == 400 and r.json()["code"] == "invalid_idempotency_key"


def test_the_same_upload_with_a_key_is_replayed(client):
    from service_helpers import example_files

    key = str(uuid.uuid4())
    data = {"options": json.dumps(FAST)}
    a = client.post("/v1/jobs", files=example_files(), data=data, headers={"Idempotency-Key": key})
    b = client.post("/v1/jobs", files=list(reversed(example_files())), data=data, headers={"Idempotency-Key": key})
    assert a.status_code == b.status_code == 202 and a.json()["id"] == b.json()["id"]
    c = client.post(
        "/v1/jobs", files=example_files(masks=False) + example_files()[2:3], data=data, headers={"Idempotency-Key": key}
    )
    assert c.status_code == 422 and c.json()["code"] == "idempotency_key_reused"
