"""The planner and the segmenters must run on a real robot: they never load the simulator."""
import subprocess
import sys

import pytest

PLANNER_MODULES = ["perception.types", "perception.oracle", "perception.segmenter",
                   "picker.occlusion", "picker.support", "picker.strategies",
                   "picker.suction_point", "picker.filters", "picker.push", "picker.look",
                   "picker.episode", "picker.cup", "picker.plan", "picker.extrinsics", "scenes.observation",
                   "scenes.catalog", "scenes.masks",
                   # the arm's kinematics, collision checks and trajectories: planning only
                   "motion.robot", "motion.ik", "motion.collision", "motion.trajectory",
                   "motion.planner", "motion.bounds", "motion.cups"]


@pytest.mark.parametrize("module", PLANNER_MODULES)
def test_module_does_not_import_pybullet(module):
    code = f"import sys, {module}; sys.exit(3 if 'pybullet' in sys.modules else 0)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{module} loads pybullet:\n{proc.stderr[-2000:]}"



def test_the_packages_never_import_the_tools():
    """tools/ holds the research and release tools (like detectron2's tools/ and projects/):
    they may use the product; the product, packages and demo, never leans on them."""
    import ast
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    files = [p for package in ("scenes", "perception", "motion", "picker")
             for p in sorted((root / package).rglob("*.py"))] + [root / "run_demo.py"]
    offenders = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.relative_to(root)}: {n}" for n in names
                          if n == "tools" or n.startswith("tools.")]
    assert len(files) > 50 and offenders == []


@pytest.mark.parametrize("package", ["scenes", "perception", "motion", "picker"])
def test_each_package_states_its_public_api(package):
    """`__all__` names what a user imports; for the packages that import nothing by themselves
    (so that the planner's modules load without pybullet), it names their public modules."""
    import importlib
    from pathlib import Path
    mod = importlib.import_module(package)
    assert mod.__doc__ and mod.__all__
    root = Path(mod.__file__).parent
    for name in mod.__all__:
        assert (hasattr(mod, name) or (root / f"{name}.py").exists()
                or (root / name / "__init__.py").exists()), f"{package}.{name}"
