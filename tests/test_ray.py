"""Ray workers give the results of local processes: a tiny evaluation (``agents.evaluate``, resumed on Ray
too) and a tiny sweep (``localization.sweep``), each run through the command line on local worker processes
and on a Ray instance that the command starts itself (``--ray-address local``), and compared.

Skipped, with the reason printed, only where Ray cannot be imported (``pip install -e ".[ray]"``).
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("ray", reason='Ray is not installed; pip install -e ".[ray]" to run the Ray tests')

ROOT = Path(__file__).resolve().parent.parent
# tests/test_sweep.py's tiny sweep: one anatomy, seed and target, 64 px frames, two methods
TINY = ["--targets", "RMB", "--anatomies", "0", "--seeds", "0", "--image-size", "64", "--methods", "BT,B1"]
TINY += ["--no-progress"]
TIMING_KEYS = ("seconds", "latency_ms")  # a sweep cell's wall times: the only fields that differ between runs


def _command(module: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    done = subprocess.run(
        [sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600
    )
    assert done.returncode == 0, done.stderr
    return done


def test_pool_on_ray_actors() -> None:
    """The pool's Ray backend: the results of the caller's process, each actor keeping its one worker, a
    worker's exception raised as its own type, the Ray instance it started shut down at the end."""
    import ray
    import ray.cloudpickle
    from test_pool import Counter  # tests/ is on pytest's path, not on the actors': sent by value

    from bronchosim.pool import WorkerPool

    ray.cloudpickle.register_pickle_by_value(sys.modules[Counter.__module__])
    inline = WorkerPool(functools.partial(Counter, 7)).map(range(6))
    with WorkerPool(functools.partial(Counter, 7), 2, ray_address="local") as pool:
        assert pool.backend == "ray" and ray.is_initialized()
        results = pool.map(range(6))
        with pytest.raises(KeyError, match="negative item -2"):
            pool.map([-2])
    assert not ray.is_initialized()
    assert [r[0] for r in results] == [r[0] for r in inline]
    per_actor: dict[int, list[int]] = {}
    for _, pid, count in results:
        per_actor.setdefault(pid, []).append(count)
    assert os.getpid() not in per_actor and 1 <= len(per_actor) <= 2
    assert all(sorted(counts) == list(range(1, len(counts) + 1)) for counts in per_actor.values())


def test_evaluation_on_ray_matches_local_processes(tmp_path: Path) -> None:
    common = ["--policy", "scripted", "--anatomies", "101", "--targets", "RMB,LMB", "--max-steps", "400"]
    common += ["--no-progress"]
    local, on_ray = tmp_path / "local.json", tmp_path / "ray.json"
    _command("agents.evaluate", *common, "--workers", "2", "--json", str(local))
    _command("agents.evaluate", *common, "--workers", "2", "--ray-address", "local", "--json", str(on_ray))
    a, b = json.loads(local.read_text()), json.loads(on_ray.read_text())
    assert [(e["target"], e["success"]) for e in a["episodes"]] == [("RMB", True), ("LMB", True)]
    assert a["episodes"] == b["episodes"]  # every field of every row: steps, path, SPL, forces, localization
    assert {k: v for k, v in a.items() if k != "provenance"} == {k: v for k, v in b.items() if k != "provenance"}
    assert "--ray-address local" in b["provenance"]["command"]

    # the file as Ray's run left it after its first episode: --resume on Ray runs only the other one
    first = b["episodes"][0]
    on_ray.write_text(json.dumps({**b, "episodes": [first], "complete": False}))
    _command("agents.evaluate", *common, "--ray-address", "local", "--resume", "--json", str(on_ray))
    resumed = json.loads(on_ray.read_text())
    assert resumed["complete"] is True and resumed["episodes"] == a["episodes"]


def _cells(folder: Path) -> list[dict[str, Any]]:
    doc = json.loads((folder / "sweep.json").read_text())
    assert doc["cells_done"] == doc["cells_total"] == 2
    return [{k: v for k, v in c.items() if k not in TIMING_KEYS} for c in doc["cells"]]


def test_sweep_on_ray_matches_local_processes(tmp_path: Path) -> None:
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    _command("localization.sweep", "--param", "speed=10,15", *TINY, "--workers", "2", "--out", str(local))
    done = _command(
        "localization.sweep", "--param", "speed=10,15", *TINY, "--ray-address", "local", "--out", str(on_ray)
    )
    assert "0 already done, 2 to run" in done.stderr
    cells = _cells(local)
    assert [c["status"] for c in cells] == ["ok", "ok"] and cells == _cells(on_ray)
    assert (
        json.loads((local / "sweep.json").read_text())["summary"]
        == json.loads((on_ray / "sweep.json").read_text())["summary"]
    )
    for c in cells:  # the recordings and the per-frame predictions, byte for byte
        for name in ("labels.csv", "predictions.csv"):
            rel = Path("cells") / c["cell"] / c["sequence"] / name
            assert (local / rel).read_bytes() == (on_ray / rel).read_bytes(), rel


def test_throughput_on_ray_actors_beside_local_processes(tmp_path: Path) -> None:
    """``benchmarks.throughput --ray-address local``: each worker count runs locally and on Ray actors (two
    actors in two processes, started together by the barrier actor), and each Ray row is compared with the
    local row of as many workers."""
    out = tmp_path / "throughput.json"
    _command("benchmarks.throughput", "--steps", "3", "--workers", "1,2", "--ray-address", "local", "--json", str(out))
    d = json.loads(out.read_text())
    assert d["config"]["ray_address"] == "local"
    runs = {(r["workers"], r["backend"]): r for r in d["runs"]}
    assert list(runs) == [(1, "inline"), (1, "ray"), (2, "processes"), (2, "ray")]
    for workers in (1, 2):
        ray_row, local_row = runs[workers, "ray"], runs[workers, "inline" if workers == 1 else "processes"]
        assert ray_row["steps"] == local_row["steps"] == 3 * workers
        assert ray_row["ratio_to_local"] == ray_row["steps_per_s"] / local_row["steps_per_s"]
        assert local_row["ratio_to_local"] is None
    assert runs[2, "ray"]["ratio_to_one"] == runs[2, "ray"]["steps_per_s"] / runs[1, "ray"]["steps_per_s"]
