"""The planner and the segmenters must run on a real robot: they never load the simulator."""
import subprocess
import sys

import pytest

PLANNER_MODULES = ["perception.types", "perception.oracle", "perception.segmenter",
                   "picker.occlusion", "picker.strategies", "picker.suction_point",
                   "picker.filters", "scenes.observation", "scenes.catalog", "scenes.masks"]


@pytest.mark.parametrize("module", PLANNER_MODULES)
def test_module_does_not_import_pybullet(module):
    code = f"import sys, {module}; sys.exit(3 if 'pybullet' in sys.modules else 0)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{module} loads pybullet:\n{proc.stderr[-2000:]}"
