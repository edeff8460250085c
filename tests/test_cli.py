import subprocess
import sys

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


def test_unknown_backend_error_names_the_alternatives():
    try:
        registry.get("crops", "nope")
    except KeyError as exc:
        assert "perspective" in str(exc)
    else:
        raise AssertionError("expected KeyError")


def test_no_command_prints_help():
    r = run()
    assert r.returncode == 2 and "usage: pano3d" in r.stdout
