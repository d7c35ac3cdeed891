"""assets/<task>.xml are what `python -m experiments.export_assets` writes from the code, and
each loads standalone as the model the env compiles."""
import dataclasses
import difflib
import os

import mujoco
import pytest

from experiments import export_assets
from mjx_envs import scene, shapes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ASSETS = os.path.join(ROOT, "assets")
REGENERATE = "regenerate them: python -m experiments.export_assets (from the repository root)"


def test_assets_are_the_ten_tasks():
    got = sorted(f for f in os.listdir(ASSETS) if f.endswith(".xml"))
    assert got == sorted(f"{t}.xml" for t in shapes.TASKS), f"assets/ holds {got}; {REGENERATE}"


@pytest.mark.parametrize("task", shapes.TASKS)
def test_committed_asset_is_what_the_code_writes(task):
    path = os.path.join(ASSETS, f"{task}.xml")
    with open(path) as fh:
        committed = fh.read()
    fresh = export_assets.task_xml(task)
    if committed != fresh:
        diff = "".join(list(difflib.unified_diff(committed.splitlines(True), fresh.splitlines(True),
                                                 f"assets/{task}.xml", "code", n=0))[:12])
        pytest.fail(f"assets/{task}.xml is out of date with mjx_envs/scene.py; {REGENERATE}\n{diff}")
    built, _ = scene.build_model(export_assets.scene_config(task))
    loaded = mujoco.MjModel.from_xml_path(path)
    assert (loaded.nbody, loaded.ngeom, loaded.nq, loaded.nu, loaded.nmesh) == \
        (built.nbody, built.ngeom, built.nq, built.nu, built.nmesh)
    assert export_assets.model_differences(built, loaded) == []


def test_exported_config_is_the_envs_default():
    from mjx_envs.env import EnvConfig
    for task in shapes.TASKS:
        assert EnvConfig(task=task).scene_config() == export_assets.scene_config(task)
    assert export_assets.scene_config("trapezoid").camera_mount == "bracket_v2"


def test_model_differences_sees_a_changed_scene():
    loaded = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, "triangle.xml"))
    base = export_assets.scene_config("triangle")
    wider, _ = scene.build_model(dataclasses.replace(base, clearance=base.clearance + 1e-4))
    assert "geom hole_wall_1: mesh vertices in the world frame" in " ".join(
        export_assets.model_differences(wider, loaded))
    slippery, _ = scene.build_model(dataclasses.replace(base, friction=0.31))
    assert export_assets.model_differences(slippery, loaded) == ["pair_friction differs"]
    other, _ = scene.build_model("square")
    assert "ngeom: 23 != 24" in export_assets.model_differences(other, loaded)


def test_export_writes_files_that_load(tmp_path):
    paths = export_assets.export(str(tmp_path / "out"), tasks=("x_shape",))
    assert paths == [str(tmp_path / "out" / "x_shape.xml")]
    with open(paths[0]) as fh, open(os.path.join(ASSETS, "x_shape.xml")) as ref:
        assert fh.read() == ref.read()


def test_export_cli_rejects_a_file_as_out(tmp_path):
    f = tmp_path / "f"
    f.write_text("")
    with pytest.raises(SystemExit, match=r"--out=.* is a file, not a directory"):
        export_assets.main([f"--out={f}"])
