"""launch/loop_closure.launch.py: every argument declared is used, and `params_file:=fgf_net.yaml` alone runs FGF-Net.

Jazzy's `launch` and `launch_ros` are not on PyPI (PyPI's `launch` is another package, and `import launch` at the
repository root finds the launch/ folder), so the file is checked by parsing it and running its one pure function;
where the real launch_ros is installed, it is also loaded through launch's own API.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

from lpr_core.config import read_params_file

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / "launch" / "loop_closure.launch.py"
CONFIG = REPO / "config"
EXPECTED = {"model", "params_file", "namespace", "use_sim_time", "points", "odom", "image", "camera_info",
            "loop_closures", "loop_closure_edges", "large_data", "rviz"}


def tree() -> ast.Module:
    return ast.parse(LAUNCH_FILE.read_text())


def declared_arguments(module: ast.Module) -> list[str]:
    return [node.args[0].value for node in ast.walk(module) if isinstance(node, ast.Call)
            and getattr(node.func, "id", None) == "DeclareLaunchArgument" and isinstance(node.args[0], ast.Constant)]


def used_arguments(module: ast.Module) -> set[str]:
    """Names read with arg("...") or LaunchConfiguration("..."), and the REMAPS each become a remapping."""
    used = {node.args[0].value for node in ast.walk(module) if isinstance(node, ast.Call)
            and getattr(node.func, "id", None) in ("arg", "LaunchConfiguration")
            and node.args and isinstance(node.args[0], ast.Constant)}
    for node in module.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", None) == "REMAPS":
            used |= set(ast.literal_eval(node.value))
    return used


def pure_function(name: str) -> object:
    """One function of the launch file, compiled alone (it needs only os)."""
    module = tree()
    function = next(n for n in module.body if isinstance(n, ast.FunctionDef) and n.name == name)
    constants = [n for n in module.body if isinstance(n, ast.Assign)]
    namespace: dict = {}
    body = ast.fix_missing_locations(ast.Module(body=[*ast.parse("import os").body, *constants, function], type_ignores=[]))
    exec(compile(body, str(LAUNCH_FILE), "exec"), namespace)
    return namespace[name]


def test_every_launch_argument_is_declared_once_and_used():
    module = tree()
    declared = declared_arguments(module)
    assert sorted(declared) == sorted(set(declared)), "an argument is declared twice"
    assert set(declared) == EXPECTED
    assert set(declared) <= used_arguments(module), f"declared but never read: {set(declared) - used_arguments(module)}"


@pytest.mark.parametrize(
    ("model", "params_file", "runs"),
    [
        ("", "", "scan_context"),  # nothing given: Scan Context with its own file
        ("", "fgf_net.yaml", "fgf_net"),  # the file alone names the model
        ("fgf_net", "", "fgf_net"),  # the model alone picks its file
        ("scan_context", "fgf_net.yaml", "scan_context"),  # both: the model argument wins
    ],
)
def test_the_model_comes_from_the_params_file_unless_given(model: str, params_file: str, runs: str):
    node_parameters = pure_function("node_parameters")
    path, overrides = node_parameters(model, params_file, str(CONFIG))
    assert Path(path).is_file()
    # what the node ends up with: the file's parameters, then the launch file's overrides
    effective = {**read_params_file(path), **overrides}
    assert effective["model"] == runs
    if not model:
        assert "model" not in overrides  # never the launch file's default over the params file's model
    assert effective["use_sim_time"] is False


def test_a_params_file_path_is_used_as_given(tmp_path: Path):
    node_parameters = pure_function("node_parameters")
    mine = tmp_path / "mine.yaml"
    mine.write_text((CONFIG / "fgf_net.yaml").read_text())
    path, overrides = node_parameters("", str(mine), str(CONFIG), use_sim_time=True)
    assert path == str(mine) and overrides == {"use_sim_time": True}


def test_the_installed_files_the_launch_file_names_exist():
    text = LAUNCH_FILE.read_text()
    for name in ("fastdds_large_data.xml", "lpr_ros.rviz"):
        assert name in text and (CONFIG / name).is_file()
    setup = (REPO / "setup.py").read_text()
    assert 'glob("config/*.xml")' in setup and 'glob("config/*.rviz")' in setup


def real_launch_ros() -> bool:
    spec = importlib.util.find_spec("launch_ros")
    return spec is not None and spec.origin is not None and REPO not in Path(spec.origin).parents


@pytest.mark.skipif(not real_launch_ros(), reason="launch_ros (ROS 2 Jazzy) is not installed here")
def test_launch_api_builds_the_node_with_the_params_files_model():
    from launch.launch_description_sources import PythonLaunchDescriptionSource

    from launch import LaunchContext

    description = PythonLaunchDescriptionSource(str(LAUNCH_FILE)).get_launch_description(LaunchContext())
    context = LaunchContext()
    context.launch_configurations.update({"params_file": str(CONFIG / "fgf_net.yaml")})
    names = []
    for entity in description.entities:
        if type(entity).__name__ == "DeclareLaunchArgument":
            names.append(entity.name)
            context.launch_configurations.setdefault(entity.name, entity.default_value[0].perform(context)
                                                     if entity.default_value else "")
    assert set(names) == EXPECTED
    opaque = description.entities[-1]
    nodes = [a for a in opaque.execute(context) if type(a).__name__ == "Node"]
    assert len(nodes) == 1
