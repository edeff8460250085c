"""Text to scene over HTTP."""

from __future__ import annotations

import pytest
from service_helpers import FAST, events

PROMPT = "a bedroom with a double bed, two nightstands and a purple elephant"


def test_text_job_completes_and_records_the_parsed_layout(client):
    r = client.post("/v1/jobs/text", json={"prompt": PROMPT, "seed": 3, "size": 256, "options": FAST})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["kind"] == "text" and job["text"]["prompt"] == PROMPT and job["text"]["parsed"] is None
    evs = events(client, job["id"])
    stages = [e.data for e in evs if e.event == "progress"]
    assert '"stage":"text"' in stages[0]
    final = client.get(f"/v1/jobs/{job['id']}").json()
    assert final["status"] == "succeeded", final["error"]
    parsed = final["text"]["parsed"]
    assert parsed["room_type"] == "bedroom"
    assert parsed["objects"] == [["bed", 1], ["nightstand", 2]] and "elephant" in parsed["unknown_words"]
    placed = sorted(o["label"] for o in final["objects"] if o["status"] == "placed")
    assert placed == sorted(label for label in parsed["labels"] if label not in parsed["not_placed"])
    assert final["stages"][0]["name"] == "text"
    names = {o["name"] for o in final["outputs"]}
    assert {"panorama.png", "scene.glb"} <= names
    png = client.get(f"/v1/jobs/{job['id']}/files/panorama.png")
    assert png.headers["content-type"] == "image/png" and png.content.startswith(b"\x89PNG")


@pytest.mark.parametrize(
    "body, code, words",
    [
        ({"prompt": ""}, "invalid_request", ["prompt"]),
        ({"prompt": "   "}, "invalid_prompt", ["empty"]),
        ({"prompt": "zxqv blorp"}, "invalid_prompt", ["zxqv"]),
        ({"prompt": "a kitchen"}, "invalid_prompt", ["no furniture"]),
        ({"prompt": "a bed", "size": 10}, "invalid_request", ["size"]),
        ({"prompt": "a bed", "colour": "red"}, "invalid_request", ["colour"]),
        ({"prompt": "a bed", "options": {"align": {"upright": "sideways"}}}, "invalid_options", ["align.upright"]),
    ],
)
def test_bad_text_requests_are_422(client, body, code, words):
    r = client.post("/v1/jobs/text", json=body)
    assert r.status_code == 422 and r.json()["code"] == code, r.text
    for w in words:
        assert w in r.json()["message"]
