"""What a user who installs only the core (``pip install -e .``, no ``sim`` or ``ml`` extra) can do: read,
make, inspect, draw and convert scenes. Run with torch, libsumo, CasADi, OSQP, numba and Ray made unimportable."""

from __future__ import annotations

import subprocess
import sys

import pytest

BLOCKER = """
import importlib.abc, sys
class Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "libsumo", "casadi", "osqp", "ray", "numba"):
            raise ImportError(f"{name} is not installed (an extra)")
sys.meta_path.insert(0, Blocked())
from sim.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _riskmap(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKER, *args], capture_output=True, text=True, timeout=300)


def test_the_blocker_blocks() -> None:
    result = _riskmap("train", "risk", "--help")  # parsing works; training would need torch
    assert result.returncode == 0, result.stderr
    probe = subprocess.run([sys.executable, "-c", BLOCKER.replace("from sim.cli import main", "import torch")],
                           capture_output=True, text=True, timeout=60)
    assert probe.returncode != 0 and "torch is not installed" in probe.stderr


@pytest.mark.sumo
def test_maps_inspect_render_and_convert_need_no_extra(tmp_path) -> None:
    shard = tmp_path / "maps.tfrecord"
    steps = [("scenes", "map", "--family", "left_turn", "--n", "1", "--seed", "0", "--out", str(shard)),
             ("inspect", str(shard), "--json"),
             ("render", str(shard), "--out", str(tmp_path / "scene.png")),
             ("convert", str(shard), "--out", str(tmp_path / "nets"))]
    for step in steps:
        result = _riskmap(*step)
        assert result.returncode == 0, (step, result.stderr[-2000:])
    assert (tmp_path / "scene.png").stat().st_size > 0
    assert (tmp_path / "nets" / "summary.parquet").is_file()
