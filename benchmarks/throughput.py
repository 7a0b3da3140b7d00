"""Closed-loop throughput: environment steps per second with the BronchoTop localizer in the loop, per process
and for 1, 2 and N workers of :class:`bronchosim.pool.WorkerPool`, and where a step's time goes.

``python -m benchmarks.throughput [--json PATH] [--steps N] [--workers 1,2,N] [--observation MODE]
[--anatomy SEED] [--ray-address ADDR]``

Each worker holds its own environment (the default topological observation: every frame goes through the
localizer) and drives the same episodes: seeds 0, 1, 2, ... toward the 14 non-root targets in turn, each
episode until it ends or :data:`EPISODE_STEPS` steps, until ``--steps`` steps are done. The policy is the
scripted one (:mod:`agents.scripted`), the closed loop that ``agents.evaluate --policy scripted`` runs: it
steers by the localizer's observation into the branches, so the frames are those of a navigation. A random
policy would mostly push the tip against the tracheal wall, where the camera sees one lumen or none and the
localizer's work is not a navigation's. ``--observation image`` and ``state`` give the scripted policy
nothing to steer by; the privileged oracle (:mod:`agents.oracle`, a fraction of a millisecond per step)
drives them instead.

The environment is built and warmed up (:data:`WARMUP_STEPS` untimed steps) in each worker before the
timed part; in a run of several workers a barrier starts their timed parts together, so each worker takes
one item and they overlap. The run's rate is all the workers' steps over the time from the first start to
the last end; the ratio divides it by the one-worker rate of the same backend. With ``--ray-address``,
every worker count runs twice, on local processes and then on Ray actors (one CPU each, the same worker
code; a Ray actor holding a ``threading.Barrier`` starts them together), and each Ray run's rate is
divided by the local run's of as many workers (``ratio_to_local``): Ray's own cost once the actors are up.
Every process, the caller's included (which is the one worker of ``workers=1``), renders with one llvmpipe
thread (``LP_NUM_THREADS=1``, set before MuJoCo is imported) and runs OpenCV and torch on one thread, so
that one worker is one core's worth of work.

A step's time is split by timing the environment's parts in place (wrapping the bound methods on the
instance; the code that runs is the environment's own): *physics* is ``Breathing.step`` (the
``frame_skip`` ``mj_step`` substeps), *render* ``Appearance.render`` (the tip-camera frame), *localizer*
the observation's ``build`` (``BronchoTop.update`` and the observation's arrays; with ``image`` or
``state`` only the arrays), *policy* ``act()``, and *rest* everything else in ``env.step`` (contact
forces, the centerline distance, the reward and info, Python). The rates count the resets between
episodes (what a rollout pays; a few per thousand steps), which are also timed on their own.

Each worker also reports its steps per CPU second (its process's CPU time, all threads): on cores shared
with other processes that is closer to what a free core gives than the wall-clock rate, and its CPU time
over its wall time below 0.9 marks the run's cores as shared (``shared_cores``). The JSON records the CPU
model, the core count, the load average and how busy each core was before the run, and
:func:`bronchosim.outputs.provenance`.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from benchmarks.cli import benchmark_parser
from benchmarks.simulation import SHARED_CORE_WARNING, core_busy, machine_info
from bronchosim.cli import InputError, entry
from bronchosim.pool import add_ray_argument

if TYPE_CHECKING:
    from collections.abc import Callable

OBSERVATIONS = ("topological", "image", "state")
POLICY = {"topological": "scripted", "image": "oracle", "state": "oracle"}
DEFAULT_STEPS = 5000  # per worker: a dozen or more episodes, into both lungs; about a minute on two free cores
WARMUP_STEPS = 20  # untimed steps after the environment is built (caches, the GL context, the localizer)
EPISODE_STEPS = 400  # most steps of one episode; then the next episode starts
BARRIER_TIMEOUT_S = 600.0  # the workers wait this long at most for each other before the timed part
MAX_WORKERS_PER_CPU = 4
PARTS = ("physics", "render", "localizer", "policy", "rest")


def _workers_arg(text: str) -> list[int]:
    """``--workers 1,2,N``: positive whole numbers, ``N`` for ``os.cpu_count()``; duplicates dropped."""
    cpus = os.cpu_count() or 1
    most = MAX_WORKERS_PER_CPU * cpus
    counts: list[int] = []
    for part in text.split(","):
        part = part.strip()
        value = cpus if part == "N" else int(part) if part.isdigit() else None
        if value is None or not 1 <= value <= most:
            raise argparse.ArgumentTypeError(
                f"must be worker counts from 1 to {most} ({MAX_WORKERS_PER_CPU} per CPU) separated by commas, "
                f"N for the {cpus} CPUs, got {text!r}"
            )
        if value not in counts:
            counts.append(value)
    return counts


def _parser() -> argparse.ArgumentParser:
    p = benchmark_parser(
        "throughput",
        "Environment steps per second with the localizer in the loop, for 1, 2 and N workers.",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=DEFAULT_STEPS,
        metavar="N",
        help=f"timed steps per worker, default {DEFAULT_STEPS}",
    )
    p.add_argument(
        "--workers",
        type=_workers_arg,
        default="1,2,N",
        metavar="1,2,N",
        help="worker counts to run, N for os.cpu_count(); default 1,2,N",
    )
    p.add_argument(
        "--observation",
        choices=OBSERVATIONS,
        default="topological",
        help="the environment's observation (topological: the localizer runs every step), default topological",
    )
    p.add_argument(
        "--anatomy", type=int, default=0, metavar="SEED", help="anatomy seed (0 = nominal airway), default 0"
    )
    add_ray_argument(p, "also run every worker count")
    return p


# ---------------------------------------------------------------- workers
def one_thread_per_process() -> None:
    """One thread for llvmpipe, OpenCV and torch, in every process (pool setup, and the caller before MuJoCo
    is imported): one worker is then one core's worth of work."""
    os.environ["LP_NUM_THREADS"] = "1"
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


@dataclass(frozen=True)
class Config:
    """What every worker of a run shares."""

    observation: str
    anatomy: int
    steps: int


@dataclass(frozen=True)
class Item:
    """One worker's timed part; ``barrier`` (anything with ``wait(timeout)``: a manager's proxy for local
    processes, a :class:`RayBarrier` for Ray actors) starts the workers of a run together."""

    worker: int
    barrier: Any = None


class _BarrierActor:
    """A ``threading.Barrier`` inside a Ray actor, whose ``wait`` calls run concurrently (``max_concurrency``)."""

    def __init__(self, parties: int) -> None:
        import threading

        self._barrier = threading.Barrier(parties)

    def wait(self, timeout: float) -> None:
        self._barrier.wait(timeout)


@dataclass(frozen=True)
class RayBarrier:
    """The Ray actors' barrier: a handle to a :class:`_BarrierActor` (picklable, as actor handles are)."""

    actor: Any

    @classmethod
    def start(cls, parties: int) -> RayBarrier:
        import ray

        remote = ray.remote(num_cpus=0, max_concurrency=parties)(_BarrierActor)
        return cls(remote.remote(parties))

    def wait(self, timeout: float) -> None:
        import ray

        ray.get(self.actor.wait.remote(timeout))


class PartTimer:
    """Wall seconds spent in named methods of objects, by wrapping the bound methods on the instances."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def wrap(self, owner: object, method: str, part: str) -> None:
        inner: Callable[..., Any] = getattr(owner, method)
        self.seconds.setdefault(part, 0.0)

        @functools.wraps(inner)
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[part] += time.perf_counter() - t0

        setattr(owner, method, timed)

    def take(self) -> dict[str, float]:
        """The seconds so far, and zero again."""
        out = dict(self.seconds)
        self.seconds = dict.fromkeys(self.seconds, 0.0)
        return out


class ThroughputWorker:
    """One environment and its policy, built once per worker; ``worker(item)`` runs the timed steps."""

    def __init__(self, config: Config) -> None:
        import envs  # noqa: F401  (selects the headless GL backend before MuJoCo renders)
        from agents.policies import make_policy
        from envs.bronchoscopy_env import BronchoscopyEnv
        from localization.tree import AirwayTree

        self.config = config
        tree = AirwayTree.load()
        self.targets = tree.resolve_targets("all")
        t0 = time.perf_counter()
        self.env = BronchoscopyEnv(self.targets[0], anatomy=config.anatomy, observation=config.observation, tree=tree)
        self.build_s = time.perf_counter() - t0
        self.policy = make_policy(POLICY[config.observation], self.env)
        self.timer = PartTimer()
        self.timer.wrap(self.env.breathing, "step", "physics")
        self.timer.wrap(self.env.appearance, "render", "render")
        self.timer.wrap(self.env._obs, "build", "localizer")
        obs = self._reset(0)
        for _ in range(WARMUP_STEPS):
            obs, _, terminated, truncated, _ = self.env.step(self.policy.act(obs))
            if terminated or truncated:
                obs = self._reset(0)

    def _reset(self, episode: int) -> object:
        obs, _ = self.env.reset(seed=episode, options={"target": self.targets[episode % len(self.targets)]})
        self.policy.reset()
        return obs

    def __call__(self, item: Item) -> dict[str, Any]:
        """``config.steps`` closed-loop steps: the wall time per part, the CPU time, episodes and resets."""
        if item.barrier is not None:
            item.barrier.wait(BARRIER_TIMEOUT_S)
        env, policy, timer = self.env, self.policy, self.timer
        steps = episodes = reached = 0
        step_s = act_s = reset_s = 0.0
        parts = dict.fromkeys(PARTS, 0.0)
        cpu0 = time.process_time()
        start = time.perf_counter()
        while steps < self.config.steps:
            t0 = time.perf_counter()
            obs = self._reset(episodes)
            reset_s += time.perf_counter() - t0
            timer.take()  # the reset's render and localizer update are the reset's
            episodes += 1
            for _ in range(min(EPISODE_STEPS, self.config.steps - steps)):
                t0 = time.perf_counter()
                action = policy.act(obs)
                t1 = time.perf_counter()
                obs, _, terminated, truncated, info = env.step(action)
                t2 = time.perf_counter()
                act_s += t1 - t0
                step_s += t2 - t1
                steps += 1
                if terminated or truncated:
                    reached += bool(info["success"])
                    break
            for part, s in timer.take().items():
                parts[part] += s
        end = time.perf_counter()
        cpu = time.process_time() - cpu0
        parts["policy"] = act_s
        parts["rest"] = step_s - parts["physics"] - parts["render"] - parts["localizer"]
        loop_s = step_s + act_s
        return {
            "worker": item.worker,
            "pid": os.getpid(),
            "start": start,
            "end": end,
            "wall_s": end - start,
            "cpu_s": cpu,
            "cpu_share": cpu / (end - start),
            "steps": steps,
            "episodes": episodes,
            "reached": reached,
            "steps_per_s": steps / (end - start),
            "steps_per_cpu_s": steps / cpu,
            "loop_ms_per_step": 1e3 * loop_s / steps,
            "reset_ms_mean": 1e3 * reset_s / episodes,
            "parts_ms_per_step": {p: 1e3 * s / steps for p, s in parts.items()},
            "build_s": self.build_s,
        }

    def close(self) -> None:
        """Release the environment's renderer."""
        self.env.close()


# ---------------------------------------------------------------- runs
def run_workers(config: Config, workers: int, ray_address: str | None = None) -> dict[str, Any]:
    """One run of ``workers`` workers, each timing ``config.steps`` steps at the same time as the others: local
    (the caller for one worker, processes for more) or, with ``ray_address``, Ray actors."""
    import multiprocessing

    from bronchosim.pool import WorkerPool

    started = time.perf_counter()
    make = functools.partial(ThroughputWorker, config)
    with WorkerPool(make, workers, ray_address=ray_address, setup=one_thread_per_process) as pool:
        backend = pool.backend
        if workers == 1:
            rows = pool.map([Item(0)])
        elif ray_address is not None:
            barrier = RayBarrier.start(workers)
            rows = pool.map([Item(i, barrier) for i in range(workers)])
        else:
            with multiprocessing.get_context("spawn").Manager() as manager:
                barrier = manager.Barrier(workers)
                rows = pool.map([Item(i, barrier) for i in range(workers)])
    first, last = min(r["start"] for r in rows), max(r["end"] for r in rows)
    steps = sum(r["steps"] for r in rows)
    if len({r["pid"] for r in rows}) != workers:
        raise RuntimeError(f"{workers} workers ran in {len({r['pid'] for r in rows})} processes")
    for r in rows:
        del r["start"], r["end"], r["pid"]
    return {
        "workers": workers,
        "backend": backend,
        "steps": steps,
        "span_s": last - first,
        "steps_per_s": steps / (last - first),
        "per_worker_steps_per_s": statistics.fmean(r["steps_per_s"] for r in rows),
        "per_worker_steps_per_cpu_s": statistics.fmean(r["steps_per_cpu_s"] for r in rows),
        "cpu_share_min": min(r["cpu_share"] for r in rows),
        "run_s": time.perf_counter() - started,
        "per_worker": rows,
    }


def shares(row: dict[str, Any]) -> dict[str, float]:
    """Each part's share of the mean closed-loop step (policy + env.step) over a run's workers."""
    total = {p: statistics.fmean(w["parts_ms_per_step"][p] for w in row["per_worker"]) for p in PARTS}
    loop = sum(total.values())
    return {p: v / loop for p, v in total.items()}


def table(results: dict[str, Any]) -> str:
    """The printed summary: rate per run and ratio to one worker, then the one-worker step's split."""
    runs = results["runs"]
    head = ("workers", "backend", "steps/s", "x one", "x local", "per worker", "per worker, CPU", "CPU share min")
    rows = [
        (
            str(r["workers"]),
            r["backend"],
            f"{r['steps_per_s']:.1f}",
            f"{r['ratio_to_one']:.2f}" if r["ratio_to_one"] is not None else "-",
            f"{r['ratio_to_local']:.2f}" if r.get("ratio_to_local") is not None else "-",
            f"{r['per_worker_steps_per_s']:.1f}",
            f"{r['per_worker_steps_per_cpu_s']:.1f}",
            f"{r['cpu_share_min']:.2f}",
        )
        for r in runs
    ]
    widths = [max(len(row[i]) for row in (head, *rows)) for i in range(len(head))]

    def fmt(cells: tuple[str, ...]) -> str:
        return "  ".join(c.rjust(w) for c, w in zip(cells, widths))

    lines = [fmt(head), "  ".join("-" * w for w in widths), *map(fmt, rows)]
    base = runs[0]
    ms = {p: statistics.fmean(w["parts_ms_per_step"][p] for w in base["per_worker"]) for p in PARTS}
    split = ", ".join(f"{p} {ms[p]:.2f} ms ({100 * s:.0f}%)" for p, s in base["shares"].items())
    lines.append(f"step with {base['workers']} worker(s), {sum(ms.values()):.2f} ms: {split}")
    c, m = results["config"], results["machine"]
    lines.append(
        f"{c['observation']} observation, {c['policy']} policy, anatomy {c['anatomy']}, {c['steps']} steps per "
        f"worker; {m['cpu_model']}, {m['logical_cpus']} CPUs, load average before {m['loadavg'][0]:.2f}"
    )
    if results["shared_cores"]:
        lines.append(
            "warning: the cores were shared with other processes (a worker ran less than "
            f"{100 * SHARED_CORE_WARNING:.0f}% of its wall time): the rates and ratios are pessimistic"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.steps < 1:
        raise InputError(f"--steps must be at least 1, got {args.steps}")
    if args.anatomy < 0:
        raise InputError(f"--anatomy must be a non-negative seed, got {args.anatomy}")
    from bronchosim.outputs import check_output_file, provenance, write_json

    check_output_file(args.json, "--json")
    cpus = os.cpu_count() or 1
    busy = core_busy(sorted(os.sched_getaffinity(0)))
    loadavg = os.getloadavg()
    one_thread_per_process()  # before MuJoCo is imported: the inline worker renders on one thread too
    config = Config(args.observation, args.anatomy, args.steps)
    started = time.perf_counter()
    runs = []
    addresses = (None,) if args.ray_address is None else (None, args.ray_address)  # local, then Ray
    for workers in args.workers:
        for address in addresses:
            row = run_workers(config, workers, address)
            row["shares"] = shares(row)
            runs.append(row)
            print(f"{workers} worker(s), {row['backend']}: {row['steps_per_s']:.1f} steps/s", flush=True)
    local = {r["workers"]: r["steps_per_s"] for r in runs if r["backend"] != "ray"}
    ray_one = next((r["steps_per_s"] for r in runs if r["workers"] == 1 and r["backend"] == "ray"), None)
    for r in runs:
        one = ray_one if r["backend"] == "ray" else local.get(1)  # the same backend's one worker
        r["ratio_to_one"] = r["steps_per_s"] / one if one else None
        r["ratio_to_local"] = r["steps_per_s"] / local[r["workers"]] if r["backend"] == "ray" else None
    machine = machine_info(-1, busy)
    del machine["pinned_core"], machine["process_threads"]
    machine["loadavg"] = loadavg
    machine["loadavg_after"] = os.getloadavg()
    machine["physical_cores"] = _physical_cores() or cpus
    results = {
        "provenance": provenance(),
        "benchmark": "throughput",
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "config": {
            "observation": args.observation,
            "policy": POLICY[args.observation],
            "anatomy": args.anatomy,
            "steps": args.steps,
            "workers": args.workers,
            "ray_address": args.ray_address,
            "warmup_steps": WARMUP_STEPS,
            "episode_steps": EPISODE_STEPS,
        },
        "machine": machine,
        "one_worker_steps_per_s": local.get(1),
        "shared_cores": any(r["cpu_share_min"] < SHARED_CORE_WARNING for r in runs),
        "runs": runs,
        "wall_time_s": time.perf_counter() - started,
    }
    print(table(results))
    write_json(args.json, results)
    print(f"wrote {args.json}")
    return 0


def _physical_cores() -> int | None:
    """Distinct (physical id, core id) pairs of /proc/cpuinfo; None where it does not say."""
    pairs: set[tuple[str, str]] = set()
    phys = None
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "physical id":
            phys = value.strip()
        elif key == "core id":
            pairs.add((phys or "0", value.strip()))
    return len(pairs) or None


if __name__ == "__main__":
    entry(main, "python -m benchmarks.throughput")
