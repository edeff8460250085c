import subprocess
import sys
from pathlib import Path

import pipeline
from pipeline import registry


def run(*args):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, timeout=120)


def test_version():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"pano3d {pipeline.__version__}"


def test_info_lists_every_stage_and_backend():
    r = run("info")
    assert r.returncode == 0, r.stderr
    for stage in registry.STAGES:
        assert f"\n  {stage}\n" in r.stdout
    for b in registry.backends():
        assert b.name in r.stdout
    assert "[x] perspective" in r.stdout
    assert "Learned backends" in r.stdout and "segment.backend=grounded-sam" in r.stdout


def test_unknown_backend_error_names_the_alternatives():
    try:
        registry.get("crops", "nope")
    except KeyError as exc:
        assert "perspective" in str(exc)
    else:
        raise AssertionError("expected KeyError")


def test_a_panorama_without_instances_is_told_the_flags(tmp_path):
    """The library names the inputs by keyword (the service's fields); the CLI by its flags."""
    pano = Path(__file__).resolve().parents[1] / "examples" / "bedroom" / "panoramas" / "pano.png"
    r = run("compose", str(pano), "--out", str(tmp_path / "out"))
    assert r.returncode != 0 and "give one of --masks, --label-map, --coco or --boxes" in r.stderr, r.stderr


def test_no_command_prints_help():
    r = run()
    assert r.returncode == 2 and "usage: pano3d" in r.stdout


def test_the_compose_summary_prints_each_objects_warnings_and_the_scenes():
    from pipeline.commands.compose import summary_table
    from pipeline.scene import Background, ObjectResult, SceneResult

    chair = ObjectResult("chair_0", "chair", status="placed", warnings=["floating: bottom 1.00 m above the floor"])
    result = SceneResult([chair], Background(), 1.6, warnings=["input note", "1 of 1 placed objects are doubtful"])
    text = summary_table(result, 1.0, printed=["input note"])
    assert "warning: chair_0: floating: bottom 1.00 m above the floor" in text
    assert "warning: 1 of 1 placed objects are doubtful" in text
    assert "input note" not in text  # printed before the run already
