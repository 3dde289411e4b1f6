"""The shipped data is found in a checkout and in the installed package layout."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from cmmvision.exceptions import InputError
from cmmvision.resources import DATA_FOLDERS, checkout_root, data_path, require

ROOT = Path(__file__).resolve().parents[1]


def test_resources_in_a_checkout_are_the_repository_folders():
    assert checkout_root() == ROOT
    assert data_path("collision", "demo", "scene.toml") == ROOT / "collision/demo/scene.toml"
    assert require(data_path("models", "cmm", "bridge.toml")).is_file()


def test_resources_reject_unknown_folders_and_name_missing_files(tmp_path):
    with pytest.raises(ValueError, match="first part must be one of"):
        data_path("cmmvision", "x")
    with pytest.raises(InputError, match=r"nope\.toml: shipped data file not found"):
        require(tmp_path / "nope.toml")


def test_wheel_force_include_ships_every_data_folder_as_the_repository_lays_it_out():
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())
    force = table["tool"]["hatch"]["build"]["targets"]["wheel"]["force-include"]
    assert force == {d: f"cmmvision/_data/{d}" for d in DATA_FOLDERS}


def test_installed_layout_finds_presets_and_demo_cell_from_any_folder(tmp_path):
    """The package copied as the wheel installs it (cmmvision/ + cmmvision/_data/...)."""
    site = tmp_path / "site"
    shutil.copytree(ROOT / "cmmvision", site / "cmmvision",
                    ignore=shutil.ignore_patterns("__pycache__"))
    for d in DATA_FOLDERS:
        shutil.copytree(ROOT / d, site / "cmmvision" / "_data" / d)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = ("import json, sys\n"
            "from cmmvision.cli import run\n"
            "import cmmvision.resources as r\n"
            "from cmmvision.demo import demo_cell\n"
            "cell = demo_cell()\n"
            "print(json.dumps({'root': str(r.data_root()), 'checkout': r.checkout_root(),\n"
            "                  'objects': [o.name for o in cell.true_scene.objects]}))\n"
            "sys.exit(run(['simulate', 'presets', '--json']))\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=elsewhere, capture_output=True,
                         text=True, timeout=300, env={"PYTHONPATH": str(site), "PATH": ""})
    assert res.returncode == 0, res.stderr
    first, presets = res.stdout.splitlines()
    got = json.loads(first)
    assert got["root"] == str(site / "cmmvision" / "_data") and got["checkout"] is None
    assert {"fixture-plate", "bracket", "clamp-extra"} <= set(got["objects"])
    shipped = {p.stem for p in (ROOT / "calibration" / "presets").glob("*.toml")}
    assert {"paper", "two-cameras"} <= shipped
    assert {p["name"] for p in json.loads(presets)} == shipped
