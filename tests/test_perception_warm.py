"""Warm models on workers and readiness (issue 19): the worker process hook
(`worker.lifecycle._preload`, run after the fork) loads the models of
`PANO3D_WARM_BACKENDS` once, where the jobs' own loads find them; a worker without the
setting (the CPU worker) loads none; `pano3d info`'s and /readyz's readiness of the
learned backends checks files and packages without loading a model. Tiny
random-initialised models of the published classes, nothing downloaded."""

from __future__ import annotations

import pytest

pytest.importorskip("transformers", reason="the learned backends need the `models` extra (transformers)")

from perception_helpers import save_perception_models

from models.cache import ModelCache
from models.perception import loading
from models.perception.backend import DETECTOR_CLASS, SAM_CLASS
from models.perception.depth import DEPTH_CLASS
from pipeline import registry
from pipeline.backends import DEPTH_ANYTHING, GROUNDING_DINO, SAM
from pipeline.cli import learned_summary
from service.settings import Settings
from worker.lifecycle import _preload, warm_models

BOTH = "segment.grounded-sam,depth.depth-anything"


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    return save_perception_models(tmp_path_factory.mktemp("models"))


@pytest.fixture
def worker_env(models_dir, monkeypatch, tmp_path):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(models_dir))
    monkeypatch.setenv("PANO3D_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.delenv("PANO3D_WARM_BACKENDS", raising=False)
    monkeypatch.setattr(loading, "_cache", ModelCache())  # a fresh process's cache
    return monkeypatch


def _cached_models() -> set[str]:
    return {key[1] for key in loading._cache if key[1] != "tokenizer"}


def test_the_setting_is_a_comma_separated_list():
    assert Settings.from_env({}).warm_backends == []
    assert Settings.from_env({"PANO3D_WARM_BACKENDS": BOTH}).warm_backends == [
        "segment.grounded-sam",
        "depth.depth-anything",
    ]
    assert Settings.from_env({"PANO3D_WARM_BACKENDS": BOTH}).to_env()["PANO3D_WARM_BACKENDS"] == BOTH


def test_a_worker_without_warm_backends_loads_no_model(worker_env):
    _preload()
    assert loading._cache == {}


def test_a_warm_worker_loads_each_model_once_and_its_jobs_reuse_them(worker_env):
    worker_env.setenv("PANO3D_WARM_BACKENDS", BOTH)
    _preload()
    assert _cached_models() == {DETECTOR_CLASS, SAM_CLASS, DEPTH_CLASS}
    assert all(key[3] == "cpu" for key in loading._cache if key[1] != "tokenizer")  # device auto, no GPU here
    warm = dict(loading._cache)
    # What a job loads (device auto resolved the same way) is the warm object, not a new load.
    assert loading.load_model(GROUNDING_DINO, DETECTOR_CLASS, "cpu") is next(
        v for k, v in warm.items() if k[1] == DETECTOR_CLASS
    )
    assert loading.load_model(SAM, SAM_CLASS, "cpu") is next(v for k, v in warm.items() if k[1] == SAM_CLASS)
    assert loading.load_model(DEPTH_ANYTHING, DEPTH_CLASS, "cpu") is next(
        v for k, v in warm.items() if k[1] == DEPTH_CLASS
    )
    assert loading._cache == warm  # nothing loaded twice


def test_a_backend_that_cannot_warm_is_skipped_and_the_others_still_load(worker_env, tmp_path, caplog):
    worker_env.setenv(registry.MODELS_DIR_ENV, str(tmp_path / "empty"))
    loaded = warm_models(["segment.grounded-sam", "segment.no-such-backend"])
    assert loaded == {}
    assert "warming segment.grounded-sam on cpu failed" in caplog.text
    assert "warming segment.no-such-backend on cpu failed" in caplog.text


def test_readiness_checks_files_and_packages_and_loads_no_model(worker_env, models_dir, tmp_path):
    summary = learned_summary()
    assert "segment.backend=grounded-sam     ready" in summary
    assert "depth.backend=depth-anything     ready" in summary
    assert loading._cache == {}  # nothing loaded
    # A folder without its weights file is not ready, and says which folder.
    broken = tmp_path / "broken"
    (broken / GROUNDING_DINO.path).mkdir(parents=True)
    (broken / GROUNDING_DINO.path / "config.json").write_text("{}")
    (broken / SAM.path).mkdir()
    worker_env.setenv(registry.MODELS_DIR_ENV, str(broken))
    ready = {f"{b.stage}.{b.name}": av for b, av in registry.learned_readiness()}
    assert not ready["segment.grounded-sam"].ok
    assert "has no .safetensors weights" in ready["segment.grounded-sam"].reason
    assert "missing weights" in ready["depth.depth-anything"].reason
