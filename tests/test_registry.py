"""The backend registry: declared devices and needs, routing, plugins, one stage order,
and the import boundaries between the library, the worker and the web package."""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pipeline import registry
from pipeline.config import config_from_dict
from pipeline.registry import Availability, Backend
from pipeline.runner import STAGE_WEIGHTS
from worker.queue import CPU_QUEUE, GPU_QUEUE, queue_for

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def toy_gpu_generator(tmp_path, monkeypatch):
    """A generator declared for CUDA whose own probe also wants a weights file."""
    weights = tmp_path / "toy" / "weights.bin"
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))

    def probe() -> Availability:
        return Availability(weights.exists(), "" if weights.exists() else f"no {weights}")

    backend = registry.register(
        Backend(
            "generate",
            "toy-gpu",
            "a test's GPU generator",
            "pipeline.stages.generate:library",
            probe=probe,
            device="cuda",
            weights=("toy/weights.bin",),
        )
    )
    yield backend, weights
    registry.unregister("generate", "toy-gpu")


def test_a_job_selecting_a_cuda_backend_goes_to_the_gpu_queue(toy_gpu_generator):
    from api.options import checked_config  # the API's own check, as for a submitted job

    backend, weights = toy_gpu_generator
    options = {"generate": {"backend": "toy-gpu"}}
    assert queue_for(config_from_dict(options)) == GPU_QUEUE
    assert checked_config(options)[1] == GPU_QUEUE
    # Routing reads the declaration, not whether this machine could run it: the API
    # host has neither a GPU nor the weights, the gpu worker has both.
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"w")
    assert queue_for(config_from_dict(options)) == GPU_QUEUE
    assert queue_for(config_from_dict({})) == CPU_QUEUE


def test_availability_checks_the_declarations_in_order(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    needs_module = Backend("generate", "x", "", "m:f", modules=("surely_not_a_module_here",))
    assert not needs_module.available().ok and "surely_not_a_module_here" in needs_module.available().reason
    needs_weights = Backend("generate", "x", "", "m:f", weights=("w/model.safetensors",))
    reason = needs_weights.available().reason
    assert not needs_weights.available().ok and str(tmp_path / "w" / "model.safetensors") in reason
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "model.safetensors").write_bytes(b"")
    assert needs_weights.available().ok
    broken = Backend("generate", "x", "", "m:f", probe=lambda: 1 / 0)
    assert not broken.available().ok and "probe failed" in broken.available().reason
    with pytest.raises(ValueError, match="device"):
        registry.register(Backend("generate", "x", "", "m:f", device="tpu"))  # type: ignore[arg-type]


def test_one_stage_order_with_a_weight_for_each_stage():
    assert set(STAGE_WEIGHTS) == set(registry.STAGES)
    assert {b.stage for b in registry.backends()} <= set(registry.STAGES)


def test_an_installed_package_registers_backends_through_its_entry_point(tmp_path):
    # A real distribution on the path (dist-info with entry_points.txt), found by
    # importlib.metadata exactly as an installed model package would be.
    (tmp_path / "toy_models.py").write_text(
        textwrap.dedent("""
        from pipeline.registry import Backend, register
        register(Backend("segment", "toy-sam", "a plugin's segmenter", "toy_models:run", device="cuda"))
    """)
    )
    info = tmp_path / "toy_models-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-models\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[pano3d.backends]\ntoy = toy_models\n")
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); from pipeline import registry; "
        "b = registry.get('segment', 'toy-sam'); print(b.device)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, cwd=REPO, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip() == "cuda", r.stderr


def _loaded_modules(code: str) -> set[str]:
    r = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys; print(' '.join(sys.modules))"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    return {m.split(".")[0] for m in r.stdout.split()}


SERVICE_PACKAGES = {"fastapi", "starlette", "celery", "kombu", "redis", "uvicorn"}


def test_the_library_never_imports_the_web_or_queue_packages():
    loaded = _loaded_modules(
        "import pipeline, pipeline.cli, pipeline.runner, pipeline.stages.generate\n"
        "from pipeline import registry; registry.backends()"
    )
    ours = {"api", "service", "worker"}
    assert not loaded & (SERVICE_PACKAGES | ours), loaded & (SERVICE_PACKAGES | ours)
    # `pano3d --help` lists the service's commands (an entry point) without loading the service.
    loaded = _loaded_modules("import pipeline.cli; pipeline.cli.build_parser()")
    assert not loaded & SERVICE_PACKAGES, loaded & SERVICE_PACKAGES


def test_stages_never_import_the_runner_that_loads_them():
    """Stage backends (a model package's too) build on pipeline.stages.base; an import of
    the runner, even inside a function, would run back up the layers."""
    modules = {b.factory.partition(":")[0] for b in registry.backends()}
    modules |= {f"pipeline.stages.{p.stem}" for p in (REPO / "pipeline" / "stages").glob("*.py")}
    offenders = []
    for module in sorted(modules):
        spec = importlib.util.find_spec(module)
        assert spec is not None and spec.origin is not None, module
        for node in ast.walk(ast.parse(Path(spec.origin).read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            offenders += [f"{module}:{node.lineno}" for n in names if n == "pipeline.runner"]
    assert "models.avggt.backend" in modules and not offenders, offenders


def test_the_library_reaches_the_models_only_through_the_registry():
    """No pipeline module imports `models` (not even inside a function): the registry's
    "module:attribute" strings (pipeline.backends) are the one way down, so the library
    installs and runs without the model packages."""
    offenders = []
    for path in sorted((REPO / "pipeline").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            rel = path.relative_to(REPO)
            offenders += [f"{rel}:{node.lineno}" for n in names if n == "models" or n.startswith("models.")]
    assert not offenders, offenders


def test_the_service_core_imports_neither_the_api_nor_the_worker():
    """api/ and worker/ both build on service/; an import of either from it would make
    the two halves depend on each other again."""
    loaded = _loaded_modules(
        "import service, service.settings, service.schemas, service.jobs, service.storage, service.storage.s3\n"
        "from service.storage import make_storage; from service.settings import Settings; make_storage(Settings())"
    )
    outside = {"api", "worker", "fastapi", "starlette", "celery", "uvicorn", "torch"}
    assert not loaded & outside, loaded & outside


def test_the_api_never_imports_torch_or_the_pipeline_stages():
    loaded = _loaded_modules(
        "from api.app import create_app\nfrom service.settings import Settings\ncreate_app(Settings())"
    )
    heavy = {"torch", "trimesh", "embreex", "cv2", "scipy"}
    assert not loaded & heavy, loaded & heavy


def test_the_api_reuses_the_config_of_equal_options_but_checks_each_time():
    from api.errors import ApiError
    from api.options import checked_config

    a, queue = checked_config({"align": {"iterations": 7}, "seed": 3})
    b, _ = checked_config({"seed": 3, "align": {"iterations": 7}})  # the same options, another key order
    assert a is b and a.align.iterations == 7 and queue == CPU_QUEUE
    assert checked_config({"seed": 4})[0] is not a
    for _ in range(2):  # a refusal is not remembered as a success
        with pytest.raises(ApiError) as refused:
            checked_config({"generate": {"backend": "no-such-generator"}})
        assert refused.value.status == 422
