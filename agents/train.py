"""Train a PPO navigation policy: ``python -m agents.train --demos 420 --clones 5 --timesteps 0``.

PPO from stable-baselines3 on the environment's observation (``topological`` by default: the localizer's
estimate only), with ``--envs`` environments, each visiting its share of the training anatomies in turn,
one episode each, and drawing a random target at every episode. The policy goes to ``--out``
(``runs/ppo.zip`` by default: the shipped ``agents/weights/bc.zip`` and ``ppo_state.zip`` are replaced only
when ``--out`` names them), with its configuration beside it (``--out`` with ``.json``: every option, the
anatomies and targets they name, the steps done and the provenance, command line and commit). TensorBoard
logs go to ``--logdir``.

**Checkpoints and resuming.** The run's folder ``<out stem>_checkpoints`` beside ``--out`` holds its
``config.json`` (written before any work) and a checkpoint right after the PPO update that passes every
``--checkpoint-every`` steps, and at the end (``ppo_<steps>_steps.zip``: weights, optimizer state and step
count; ``ppo_bc_<round>_steps.zip`` after cloning). ``--resume RUN_DIR_OR_CHECKPOINT`` continues an
interrupted run from that folder's newest checkpoint (or the one named) to its ``--timesteps``, with the
run's settings for every option not given; an option that would change the training (:data:`TRAINING_SETTINGS`)
is refused if it differs. ``--resume`` alone continues the run beside ``--out``. The environments start new
episodes on resuming, so a resumed run follows the uninterrupted one up to the checkpoint, not after it.

**Workers.** The ``--envs`` environments live in ``--workers`` processes (default one each; one worker: the
training process), or in Ray actors with ``--ray-address`` (``local`` starts a Ray instance on this
machine), each building its environments and anatomies once (:class:`agents.vec_env.WorkerVecEnv`); the
demonstrations are collected by as many workers (:class:`bronchosim.pool.WorkerPool`). The results are the
same whichever holds them: only ``--envs`` belongs to the algorithm.

**Training anatomies only.** The validation anatomies (:data:`VALIDATION_ANATOMIES`, 51-60, used to choose
between variants) and the evaluation anatomies (:data:`EVALUATION_ANATOMIES`, 101-120, where
:mod:`agents.evaluate` measures the policy) are refused in ``--anatomies`` unless ``--allow-held-out``
says so, as are the other anatomies of the test split of ``assets/datasets/splits.yaml``
(:mod:`bronchosim.splits`: 11-14, 201-224, the CT patients): a policy trained on them has no unseen anatomies
left to be measured on.

**Warm start** (``--demos N``): PPO from scratch needs millions of rendered steps to find the lumen at all
(a rendered, localized step costs about 10 ms on one core). With ``--demos N`` the policy is first fitted
to N episodes of the scripted policy (:mod:`agents.scripted`, which reads the same observation) by
behaviour cloning, a regression of the Gaussian policy's mean onto the scripted actions, and PPO then
fine-tunes it from a narrow action distribution (``--log-std``) so that its exploration stays near the
demonstrated behaviour. ``--timesteps 0`` stops after the cloning.

**Ensemble** (``--clones K``): K clones fitted to the same demonstrations from different seeds, packed into
one policy whose action is their average (:func:`pack_ensemble`; an ordinary stable-baselines3 policy with
K-times wider layers, 1.7 MB for K = 5). Single clones vary a lot from seed to seed: what a clone gets
wrong are rare decisions (when to stop settling, when to back off, which side to search), each clone gets
a different few wrong, and the average of five gets fewer and drives more smoothly (lower wall forces).
The shipped behaviour clone ``agents/weights/bc.zip`` (``--policy bc``: no reinforcement learning) is
``python -m agents.train --demos 420 --clones 5 --timesteps 0 --out agents/weights/bc.zip`` (one scripted
episode to each of the 14 targets in each of the 30 training anatomies 21-50); what it reaches is in
``benchmarks/results/navigation_ppo*.json`` and the README's results. A clone is measured again, and made
again if it loses, whenever the localizer changes.

**Privileged observation** (``--observation state``): the goal-conditioned state of
:class:`envs.observations.StateObservation` (target, route ahead along the centerline, scope pose; no frame
rendered, so a step costs about 1 ms) for reinforcement learning from scratch, with no demonstrations and no
policy memory (that is the topological observation's): ``python -m agents.train --observation state
--targets RMB,LMB --timesteps 24000 --envs 6 --log-std -0.5 --learning-rate 3e-4`` and its learning curve
are in ``benchmarks/results/learning_state_ppo.json``; ``agents.evaluate --policy ppo --ppo FILE`` runs such
a policy in a state-observation environment. The shipped ``agents/weights/ppo_state.zip`` (``--policy ppo``,
privileged: it reads simulator state, not the localizer) is the all-targets run of
``benchmarks/results/learning_state_ppo_all.json`` at 159,984 steps, its checkpoint of highest SPL on the
validation anatomies 51-55; ``ppo_state.json`` beside it holds its training command.

**Curriculum** (``--curriculum``): PPO's episodes draw their targets by depth in the airway tree (edges from
TRA: LMB and RMB are depth 1, RB9+10 depth 5), starting with the shallowest of ``--targets``; when the success
rate over the last ``--curriculum-window`` finished episodes of the stage reaches ``--curriculum-threshold``,
the next depth's targets join the drawn ones (:mod:`agents.curriculum`, whose docstring says how the defaults
are set). Every environment gets the new stage at once, in whichever processes or Ray actors hold it; the
stage (0: the shallowest depth alone), the deepest unlocked depth and the rolling success rate go to
TensorBoard (``curriculum/``), each
checkpoint keeps the curriculum's state beside it (``ppo_<steps>_steps.curriculum.json``) for ``--resume``,
and the run's ``.json`` holds the final state. The demonstrations of ``--demos`` cover every target.

**Demonstrations** (``--demos N``, job ``i`` on anatomy ``i mod A`` of the A training anatomies, target
``i div A mod 14``, with seeds from ``--seed``) are collected by ``--workers`` processes or Ray actors, each keeping its
environment while its jobs stay on one anatomy (building one and its first reset cost about 3 s, as much
as an episode; the episode is the same either way). ``--demo-cache DIR`` keeps every episode as a file as
it finishes, so an interrupted collection resumes and a second cloning of the same demonstrations costs no
rendering. ``--dagger R`` (rounds driven by the clone and labelled by the scripted policy) and
``--demo-noise`` (DART: noise on the executed actions, the clean scripted action as the label) collect
other demonstrations for experiments; the shipped policy uses neither. ``--init FILE`` starts PPO from a
saved policy, with ``--critic-warmup`` steps in which only the value function learns (the first
advantages of a cloned policy come from a value function fitted to other returns, and PPO updates on them
undo the cloned behaviour), and ``--bc-penalty W``, which adds to PPO's loss W times the squared distance
between the policy's mean action and the starting policy's on the visited states (:mod:`agents.finetune`);
``--n-epochs``, ``--clip-range`` and ``--batch-size`` are PPO's own.

**Memory and label relations.** The scripted policy steers with an integral (tendon force sets
curvature), settles into the target for a while and backs off when the estimate has not moved for long,
so its action depends on its past; the observation holds only the localizer's estimate of one frame. The
PPO policy therefore also sees its own previous action and the frames its estimate has stayed at one
node, and what each lumen label means for the path in the tree (:class:`WithPolicyMemory`,
:class:`agents.features.PolicyMemory`): worked out from its own observations and the tree model, not
simulator state. :class:`agents.policies.PPOPolicy` works them out the same way at run time.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.curriculum import DEFAULT_THRESHOLD, DEFAULT_WINDOW, DepthCurriculum, curriculum_file
from bronchosim.cli import EXIT_CODES_HELP, ArgumentParser, InputError, entry
from bronchosim.outputs import atomic_write, check_output_file, check_output_folder
from bronchosim.pool import add_ray_argument
from bronchosim.splits import split_of

DEFAULT_ANATOMIES = tuple(range(21, 51))  # the training anatomies; 61-90 are training anatomies too
VALIDATION_ANATOMIES = tuple(range(51, 61))  # held out: for choosing between variants
EVALUATION_ANATOMIES = tuple(range(101, 121))  # held out: agents.evaluate's default 101-110, and 111-120
DEFAULT_OUT = Path("runs/ppo.zip")
TRAIN_EPISODE_STEPS = 1200


class RandomTarget(gym.Wrapper):
    """Draws the target of every episode from ``targets`` with the episode's own RNG (unless ``options`` names one).

    Under a curriculum (``stage`` not None, :mod:`agents.curriculum`) :meth:`set_curriculum` changes the
    targets drawn from the next episode on, and every step's info carries ``curriculum_stage``: the stage
    the episode's target was drawn in, so that only the current stage's episodes are counted for it."""

    def __init__(self, env: gym.Env, targets: list[str], stage: int | None = None) -> None:
        super().__init__(env)
        self.targets = targets
        self.stage = stage
        self._episode_stage = stage
        self._rng = np.random.default_rng(0)

    def set_curriculum(self, targets: list[str], stage: int) -> None:
        """Draw from ``targets`` (the unlocked ones of curriculum stage ``stage``) from the next episode on."""
        self.targets = list(targets)
        self.stage = stage

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        target = self.targets[int(self._rng.integers(len(self.targets)))]
        self._episode_stage = self.stage
        return self.env.reset(seed=seed, options={"target": target, **(options or {})})

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self._episode_stage is not None:
            info["curriculum_stage"] = self._episode_stage
        return obs, reward, terminated, truncated, info


class WithPolicyMemory(gym.Wrapper):
    """Adds the learned policy's memory and the tree's reading of the labels (:class:`agents.features.PolicyMemory`)
    to a topological observation."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        assert isinstance(env.observation_space, gym.spaces.Dict), "WithPolicyMemory needs a Dict observation"
        from agents.features import PolicyMemory

        self.memory = PolicyMemory(env.unwrapped.tree, env.action_space, env.observation_space["labels"].shape[0])
        self.observation_space = gym.spaces.Dict({**env.observation_space.spaces, **self.memory.spaces})

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self.memory.reset()
        return self.memory.augment(obs), info

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        self.memory.record(action)
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.memory.augment(obs), reward, terminated, truncated, info


class AnatomyRotation(gym.Wrapper):
    """Moves a training environment on to the next of its ``anatomies`` at every reset after the first.

    With one environment per process and one anatomy each, PPO would only ever see as many anatomies as
    there are processes; rebuilding costs about 3 s against the 10-20 s of an episode. The environment of
    each new anatomy is seeded from this wrapper's RNG (itself seeded by the first seeded reset), so a run
    stays reproducible.
    """

    def __init__(self, build: Callable[[int | str], gym.Env], anatomies: list[int | str]) -> None:
        super().__init__(build(anatomies[0]))
        self._build = build
        self._anatomies = anatomies
        self._index = 0
        self._started = False
        self._rng = np.random.default_rng(0)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self._started:
            self.env.close()
            self._index = (self._index + 1) % len(self._anatomies)
            self.env = self._build(self._anatomies[self._index])
            seed = int(self._rng.integers(2**31)) if seed is None else seed
        self._started = True
        return self.env.reset(seed=seed, options=options)


def make_env(
    anatomy: int | str | list[int | str],
    targets: list[str],
    observation: str,
    image_size: int,
    stage: int | None = None,
) -> Callable[[], gym.Env]:
    """A factory for one training environment (what vectorized environments want); given a list of
    anatomies, the environment visits them in turn, one episode each (:class:`AnatomyRotation`). ``stage``:
    the curriculum stage that ``targets`` are the unlocked targets of (:class:`RandomTarget`), if any. The
    episode step limit is :data:`TRAIN_EPISODE_STEPS` as it is when the factory is made (it travels with the
    factory to worker processes)."""
    episode_steps = TRAIN_EPISODE_STEPS

    def build(one: int | str) -> gym.Env:
        import envs  # noqa: F401  (registers the env and selects the GL backend in the worker)
        from envs.bronchoscopy_env import BronchoscopyEnv

        env = BronchoscopyEnv(targets[0], anatomy=one, observation=observation, image_size=image_size)
        env = gym.wrappers.TimeLimit(env, episode_steps)
        if observation == "topological":  # the state observation is a Dict too, and needs no memory
            env = WithPolicyMemory(env)
        return gym.wrappers.RecordEpisodeStatistics(env)

    anatomies = anatomy if isinstance(anatomy, list) else [anatomy]

    def thunk() -> gym.Env:
        env = AnatomyRotation(build, anatomies) if len(anatomies) > 1 else build(anatomies[0])
        return RandomTarget(env, targets, stage)

    return thunk


Demonstration = tuple[list[dict], np.ndarray, np.ndarray]
DemoJob = tuple[int | str, str, int, str, int, str | None, float]
NOISE_CORRELATION = 0.9  # per frame: injected noise lasts about 10 frames (a third of a second), like a clone's drift
_worker_env: dict[str, Any] = {}  # what a collection worker keeps between jobs: its environment and its DAgger driver


def _episode_env(anatomy: int | str, target: str, observation: str, image_size: int) -> gym.Env:
    """The worker's environment for ``anatomy``, built once per run of jobs on it: building one and its
    first reset cost about 3 s, as much as a whole episode; a seeded reset gives the same episode either way."""
    key = (anatomy, observation, image_size)
    if _worker_env.get("key") != key or "env" not in _worker_env:
        if "env" in _worker_env:
            _worker_env["env"].close()
        _worker_env.update(key=key, env=make_env(anatomy, [target], observation, image_size)())
    return _worker_env["env"]


def _episode_driver(path: str) -> Any:
    """The worker's DAgger driver loaded from ``path`` once per collection (a pool lives for one), reset for
    a new episode: loading the policy file cost about 0.2 s of a 3 s episode."""
    if _worker_env.get("driver_path") != path:
        from agents.policies import PPOPolicy

        _worker_env.update(driver_path=path, driver=PPOPolicy(Path(path)))
    driver = _worker_env["driver"]
    driver.reset()
    return driver


def _demonstration(job: DemoJob) -> Demonstration:
    """One episode labelled by the scripted policy: observations (with the policy memory), the scripted
    actions, and rewards. The scripted policy drives, or, given a policy file (DAgger), the learner does
    while the scripted policy says what it would have done from the state the learner left.

    With ``noise`` > 0 and no driver (DART, Laskey et al. 2017; DAgger rounds are never noisy) the scripted
    policy drives, but each executed action has correlated Gaussian noise added (AR(1) with correlation
    :data:`NOISE_CORRELATION` per frame and standard deviation ``noise`` on insertion and both bends; roll,
    which the scripted policy never uses, is left alone) while the label stays the scripted action: the
    clone sees how the teacher recovers from the off-centre views and stray speeds its own errors lead to.
    Unlike DAgger, the teacher stays in the loop, so its counters and integral keep describing the episode
    it is in. The noise comes from the episode's seed, so the episode is reproducible."""
    anatomy, target, seed, observation, image_size, driver_path, noise = job
    from agents.features import PolicyMemory
    from agents.scripted import ScriptedPolicy

    env = _episode_env(anatomy, target, observation, image_size)
    expert = ScriptedPolicy(env.unwrapped.tree)
    driver = _episode_driver(driver_path) if driver_path else None
    obs, _ = env.reset(seed=seed, options={"target": target})
    observations, actions, rewards = [], [], []
    rng = np.random.default_rng([seed, 1])
    perturbation = np.zeros(env.action_space.shape, dtype=np.float32)
    steered = np.array([1.0, 1.0, 1.0, 0.0], dtype=np.float32)  # insertion, bend x, bend y; not roll
    done = False
    while not done:
        action = expert.act(obs)
        observations.append(obs)
        actions.append(action)
        if driver is not None:
            executed = driver.act({k: v for k, v in obs.items() if k not in PolicyMemory.KEYS})
            expert.follow(executed, action)
            action = executed
        elif noise > 0:
            shock = rng.standard_normal(perturbation.shape).astype(np.float32)
            innovation = np.sqrt(1 - NOISE_CORRELATION**2) * noise * steered * shock
            perturbation = NOISE_CORRELATION * perturbation + innovation
            action = np.clip(action + perturbation, -1.0, 1.0)
        obs, reward, terminated, truncated, _ = env.step(action)
        rewards.append(reward)
        done = terminated or truncated
    return observations, np.asarray(actions, dtype=np.float32), np.asarray(rewards, dtype=np.float32)


def _cache_file(cache: Path, job: DemoJob, driven_by: str) -> Path:
    """Where the episode of ``job`` is kept: named by everything that decides it (``driven_by``: ``scripted``, or
    the digest of the driver's policy file) and the injected noise, if any."""
    anatomy, target, seed, observation, image_size, _, noise = job
    noisy = f"-noise{noise:g}" if noise > 0 else ""
    return cache / f"{anatomy}_{target}_{seed}_{observation}{image_size}_{driven_by}{noisy}.pkl"


def _cached_demonstration(job_and_file: tuple[DemoJob, Path | None]) -> Demonstration:
    """:func:`_demonstration`, written atomically to its cache file when there is one."""
    import pickle

    job, file = job_and_file
    demo = _demonstration(job)
    if file is not None:
        atomic_write(file, lambda tmp: tmp.write_bytes(pickle.dumps(demo)))
    return demo


def _one_thread() -> None:
    """Worker setup (processes and Ray actors): one torch thread, since the workers share the cores."""
    import torch

    torch.set_num_threads(1)


class DemoWorker:
    """A demonstration worker (:class:`bronchosim.pool.WorkerPool`): runs a run of jobs on one anatomy in the
    environment it keeps (:func:`_episode_env`) and returns their episodes."""

    def __call__(self, jobs: list[tuple[DemoJob, Path | None]]) -> list[Demonstration]:
        return [_cached_demonstration(job) for job in jobs]

    def close(self) -> None:
        if "env" in _worker_env:
            _worker_env.pop("env").close()
        _worker_env.clear()


def collect_demonstrations(
    episodes: int,
    anatomies: list[int | str],
    targets: list[str],
    *,
    observation: str,
    image_size: int,
    workers: int,
    seed: int,
    progress: Callable[[int], None] | None = None,
    driver: Path | None = None,
    cache: Path | None = None,
    noise: float = 0.0,
    ray_address: str | None = None,
) -> list[Demonstration]:
    """``episodes`` episodes labelled by the scripted policy over the training anatomies and targets, in
    ``workers`` processes (Ray actors with ``ray_address``, :class:`bronchosim.pool.WorkerPool`; one worker is
    the caller's process), returned in a fixed order whichever ran them (so that training is reproducible;
    each episode depends on its job alone), each worker keeping its environment for a run of jobs on one
    anatomy; ``driver`` and
    ``noise`` as in :func:`_demonstration` (the jobs, anatomies, targets and seeds, do not depend on them).
    With ``cache``, each episode is kept there as it finishes and episodes already there are read instead
    of run (an interrupted collection resumes; delete the folder when the simulator, the localizer, the
    scripted policy or the policy's input keys change, since the file names cannot tell)."""
    import pickle

    from bronchosim.pool import WorkerPool

    rng = np.random.default_rng(seed)
    jobs = [
        (
            anatomies[i % len(anatomies)],
            targets[(i // len(anatomies)) % len(targets)],
            int(rng.integers(2**31)),
            observation,
            image_size,
            str(driver) if driver else None,
            float(noise),
        )
        for i in range(episodes)
    ]
    files: list[Path | None] = [None] * len(jobs)
    if cache:
        import hashlib

        driven_by = hashlib.sha256(driver.read_bytes()).hexdigest()[:12] if driver else "scripted"
        files = [_cache_file(cache, job, driven_by) for job in jobs]
        cache.mkdir(parents=True, exist_ok=True)
    out: list[Demonstration | None] = [None] * len(jobs)
    for i, file in enumerate(files):
        if file is not None and file.is_file():
            with open(file, "rb") as f:
                out[i] = pickle.load(f)
    # run the missing episodes grouped by anatomy, so that a worker keeps its environment from one to the next
    todo = sorted((i for i in range(len(jobs)) if out[i] is None), key=lambda i: (str(jobs[i][0]), i))
    done = len(jobs) - len(todo)
    if progress and done:
        progress(done)
    if todo:
        size = -(-len(todo) // len({jobs[i][0] for i in todo}))
        runs = [todo[k : k + size] for k in range(0, len(todo), size)]  # mostly one anatomy each
        with WorkerPool(DemoWorker, max(1, workers), ray_address=ray_address, setup=_one_thread) as pool:
            for r, demos in pool.imap_unordered([[(jobs[i], files[i]) for i in run] for run in runs]):
                for i, demo in zip(runs[r], demos):
                    out[i] = demo
                done += len(demos)
                if progress:
                    progress(done)
    return out  # type: ignore[return-value]


def behaviour_clone(
    model: Any,
    demos: list[Demonstration],
    *,
    epochs: int = 30,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    seed: int = 0,
) -> float:
    """Fit the policy's action mean to the demonstrated actions and its value to their discounted returns.

    Returns the final mean squared action error. The value fit lets PPO's first advantages mean something.
    """
    import torch

    obs = [o for d in demos for o in d[0]]
    actions = np.concatenate([d[1] for d in demos])
    returns = []
    for _, _, rewards in demos:
        g, out = 0.0, np.empty_like(rewards)
        for i in range(len(rewards) - 1, -1, -1):
            g = rewards[i] + model.gamma * g
            out[i] = g
        returns.append(out)
    value_target = torch.as_tensor(np.concatenate(returns))
    stacked = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    policy = model.policy
    optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    gen = np.random.default_rng(seed)
    target_actions = torch.as_tensor(actions)
    loss_value = float("nan")
    policy.set_training_mode(True)
    for _ in range(epochs):
        order = gen.permutation(len(actions))
        total = 0.0
        for start in range(0, len(order), batch_size):
            idx = order[start : start + batch_size]
            obs_t, _ = policy.obs_to_tensor({k: v[idx] for k, v in stacked.items()})
            dist = policy.get_distribution(obs_t)
            mean = dist.distribution.mean
            values = policy.predict_values(obs_t).flatten()
            action_loss = torch.nn.functional.mse_loss(mean, target_actions[idx])
            loss = action_loss + 1e-3 * torch.nn.functional.mse_loss(values, value_target[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += action_loss.item() * len(idx)
        loss_value = total / len(order)
    policy.set_training_mode(False)
    return loss_value


def pack_ensemble(model: Any, members: list[Any]) -> None:
    """Make ``model``'s policy the average of the ``members``' policies, exactly, as one network.

    ``model`` has the members' architecture with every hidden layer ``len(members)`` times as wide: its
    first layers stack the members' first layers, deeper hidden layers hold the members' weights on the
    block diagonal (zeros between members), and the output layers average the members' outputs. Tanh acts
    element by element, so each block computes its member exactly, and the action mean (and the value) is
    the mean of the members'. One ordinary stable-baselines3 policy comes out: it loads, runs and can be
    fine-tuned by PPO like any other.
    """
    import torch

    def linears(policy: Any, net: str) -> list[Any]:
        return [m for m in getattr(policy.mlp_extractor, net) if isinstance(m, torch.nn.Linear)]

    k = len(members)
    with torch.no_grad():
        for net in ("policy_net", "value_net"):
            for depth, layer in enumerate(linears(model.policy, net)):
                layer.weight.zero_()
                for i, member in enumerate(members):
                    src = linears(member.policy, net)[depth]
                    out, inp = src.weight.shape
                    cols = slice(None) if depth == 0 else slice(i * inp, (i + 1) * inp)
                    layer.weight[i * out : (i + 1) * out, cols] = src.weight
                    layer.bias[i * out : (i + 1) * out] = src.bias
        for head in ("action_net", "value_net"):
            weights = torch.cat([getattr(m.policy, head).weight for m in members], dim=1)
            getattr(model.policy, head).weight.copy_(weights / k)
            getattr(model.policy, head).bias.copy_(torch.stack([getattr(m.policy, head).bias for m in members]).mean(0))
        model.policy.log_std.copy_(torch.stack([m.policy.log_std for m in members]).mean(0))


def latest_checkpoint(folder: Path) -> Path | None:
    """The checkpoint with the highest step count in ``folder``, if any."""
    found = sorted(folder.glob("ppo_*_steps.zip"), key=lambda p: int(p.stem.split("_")[-2]))
    return found[-1] if found else None


def train(
    timesteps: int,
    out: Path,
    *,
    anatomies: list[int | str],
    targets: list[str],
    n_envs: int = 2,
    observation: str = "topological",
    image_size: int = 256,
    logdir: Path | None = None,
    checkpoint_every: int = 20000,
    resume: bool | Path = False,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    demos: int = 0,
    dagger: int = 0,
    log_std: float = -1.6,
    learning_rate: float = 1e-4,
    demo_cache: Path | None = None,
    clones: int = 1,
    demo_noise: tuple[float, ...] = (0.0,),
    init: Path | None = None,
    critic_warmup: int = 0,
    n_steps: int = 256,
    bc_penalty: float = 0.0,
    n_epochs: int = 10,
    clip_range: float = 0.2,
    batch_size: int | None = None,
    report: Callable[[str], None] = print,
    workers: int | None = None,
    ray_address: str | None = None,
    config: dict[str, Any] | None = None,
    curriculum: bool = False,
    curriculum_window: int = DEFAULT_WINDOW,
    curriculum_threshold: float = DEFAULT_THRESHOLD,
) -> Path:
    """Train (or resume) PPO, warm-started from ``demos`` scripted episodes at each noise level of
    ``demo_noise`` (the same jobs at every level) or from the policy file ``init``, and save the policy to
    ``out`` atomically; returns ``out``. For the first ``critic_warmup`` steps only the value function learns;
    ``bc_penalty`` > 0 holds the mean action near the starting policy's (:class:`agents.finetune.AnchoredPPO`).
    ``n_epochs``, ``clip_range`` and ``batch_size`` (default ``min(128, n_steps * n_envs)``) are PPO's.

    ``resume``: True continues from the newest checkpoint in ``out``'s checkpoint folder, a path from that
    checkpoint (:func:`resume_point`); with none there, training starts over. Checkpoints
    (``<out stem>_checkpoints/ppo_<steps>_steps.zip``: weights, optimizer state, step count) are written
    right after the PPO update that passes each ``checkpoint_every`` steps, and at the end. ``config`` (the
    command's settings) is written as ``config.json`` in the checkpoint folder before any work, and beside
    ``out`` (``out`` with ``.json``) with the steps done at the end, both with their provenance.

    ``workers`` (default ``n_envs``) processes, or Ray actors with ``ray_address`` (Ray started or joined here
    for the run, as :class:`bronchosim.pool.WorkerPool` does), collect the demonstrations and hold the
    ``n_envs`` environments of PPO's rollouts (:class:`agents.vec_env.WorkerVecEnv`); the results do not
    depend on which. A policy file (``init``, or the checkpoint ``resume`` continues from) that is not a PPO
    policy for this observation raises :class:`agents.policies.PolicyFileError` before any training.

    ``curriculum``: PPO's episodes draw their targets by depth (:class:`agents.curriculum.DepthCurriculum`
    with ``curriculum_window`` and ``curriculum_threshold``; the demonstrations still cover every target);
    each checkpoint keeps the curriculum's state beside it (:func:`agents.curriculum.curriculum_file`), a
    resumed run goes on from that state, and ``out``'s ``.json`` holds the final one."""
    from bronchosim.pool import WorkerPool

    workers = n_envs if workers is None else workers
    # Ray started or joined once for the run; this pool is never given an item, so it holds no actor
    session = WorkerPool(_no_worker, workers, ray_address=ray_address) if ray_address is not None else None
    try:
        return _train(
            timesteps,
            out,
            anatomies=anatomies,
            targets=targets,
            n_envs=n_envs,
            observation=observation,
            image_size=image_size,
            logdir=logdir,
            checkpoint_every=checkpoint_every,
            resume=resume,
            seed=seed,
            progress=progress,
            demos=demos,
            dagger=dagger,
            log_std=log_std,
            learning_rate=learning_rate,
            demo_cache=demo_cache,
            clones=clones,
            demo_noise=demo_noise,
            init=init,
            critic_warmup=critic_warmup,
            n_steps=n_steps,
            bc_penalty=bc_penalty,
            n_epochs=n_epochs,
            clip_range=clip_range,
            batch_size=batch_size,
            report=report,
            workers=workers,
            ray_address=ray_address,
            config=config,
            curriculum=curriculum,
            curriculum_window=curriculum_window,
            curriculum_threshold=curriculum_threshold,
        )
    finally:
        if session is not None:
            session.close()


def _no_worker() -> Callable[[Any], Any]:
    """The worker of the pool that only holds the Ray session of a run (it is never given an item)."""
    return lambda item: item


def resume_point(where: bool | Path, ckpt_dir: Path, dagger: int) -> Path | None:
    """The checkpoint a resumed run continues from: ``where`` itself when it is a file, else the newest PPO
    checkpoint in ``where`` (a folder) or, for True, in ``ckpt_dir``; a cloning checkpoint (``ppo_bc_R``)
    counts only after the last DAgger round (an earlier one is where the run would clone again). None: no
    checkpoint to continue from (or ``where`` is False)."""
    if where is False:
        return None
    if isinstance(where, Path) and where.is_file():
        return where
    folder = where if isinstance(where, Path) else ckpt_dir
    found = latest_checkpoint(folder)
    if found is not None and found.stem.startswith("ppo_bc_") and found.stem != f"ppo_bc_{dagger}_steps":
        return None
    return found


def _stage_line(schedule: DepthCurriculum) -> str:
    """The curriculum's stage in words, for the run's messages."""
    rate = schedule.success_rate
    recent = f"success {rate:.2f} over {len(schedule.recent)} episodes" if rate is not None else "no episode yet"
    return (
        f"stage {schedule.stage} (0-{len(schedule.groups) - 1}), depths {schedule.depths[0]}-{schedule.depth} "
        f"({', '.join(schedule.unlocked)}), {recent}"
    )


def _curriculum(targets: list[str], window: int, threshold: float, previous: Path | None) -> DepthCurriculum:
    """The run's curriculum: a fresh one over ``targets``, or, resuming from the PPO checkpoint ``previous``,
    the state saved beside it (:class:`InputError` when it is missing or does not fit)."""
    import json

    from localization.tree import AirwayTree

    fresh = DepthCurriculum.for_targets(targets, AirwayTree.load(), window, threshold)
    if previous is None or previous.stem.startswith("ppo_bc_"):  # PPO has not started yet
        return fresh
    file = curriculum_file(previous)
    try:
        saved = DepthCurriculum.from_state(json.loads(file.read_text(encoding="utf-8")))
        saved.check_fits(fresh)
    except FileNotFoundError:
        raise InputError(
            f"--resume {previous}: no curriculum state beside it ({file.name}): the run trained without "
            "--curriculum; resume it without, or train a new run with another --out"
        ) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"--resume {previous}: {file.name}: {exc}") from None
    return saved


def _config_doc(config: dict[str, Any], **more: Any) -> dict[str, Any]:
    from bronchosim.outputs import provenance

    return {"config": config, **more, "provenance": provenance()}


def _train(
    timesteps: int,
    out: Path,
    *,
    anatomies: list[int | str],
    targets: list[str],
    n_envs: int,
    observation: str,
    image_size: int,
    logdir: Path | None,
    checkpoint_every: int,
    resume: bool | Path,
    seed: int,
    progress: Callable[[int], None] | None,
    demos: int,
    dagger: int,
    log_std: float,
    learning_rate: float,
    demo_cache: Path | None,
    clones: int,
    demo_noise: tuple[float, ...],
    init: Path | None,
    critic_warmup: int,
    n_steps: int,
    bc_penalty: float,
    n_epochs: int,
    clip_range: float,
    batch_size: int | None,
    report: Callable[[str], None],
    workers: int,
    ray_address: str | None,
    config: dict[str, Any] | None,
    curriculum: bool,
    curriculum_window: int,
    curriculum_threshold: float,
) -> Path:
    """:func:`train`, inside the run's Ray session (if any)."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from agents.finetune import AnchoredPPO
    from agents.policies import PolicyFileError, check_observation, load_ppo
    from bronchosim.outputs import write_json

    ckpt_dir = out.parent / f"{out.stem}_checkpoints"
    previous = resume_point(resume, ckpt_dir, dagger)
    if config is not None:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        write_json(ckpt_dir / "config.json", _config_doc(config))
    if previous is not None:
        report(f"resuming from {previous} ({load_ppo(previous).num_timesteps} steps done)")
    schedule = _curriculum(targets, curriculum_window, curriculum_threshold, previous) if curriculum else None
    if schedule is not None:
        report(f"curriculum: {_stage_line(schedule)}")
    from tqdm import tqdm

    def collect(what: str, round_seed: int, driver: Path | None = None, noise: float = 0.0) -> list:
        with tqdm(total=demos, unit="episode", file=sys.stderr, dynamic_ncols=True, desc=what) as bar:
            got = collect_demonstrations(
                demos,
                anatomies,
                targets,
                observation=observation,
                image_size=image_size,
                workers=workers,
                seed=round_seed,
                progress=lambda k: bar.update(k - bar.n),
                driver=driver,
                cache=demo_cache,
                noise=noise,
                ray_address=ray_address,
            )
        reached = sum(bool(d[2][-1] >= 10.0) for d in got)
        report(f"{what}: {len(got)} episodes, {sum(len(d[1]) for d in got)} steps, {reached} reached their target")
        return got

    demonstrations: list[Demonstration] = []
    if demos > 0 and previous is None:
        for level in demo_noise:
            noisy = f" (noise {level:g})" if level > 0 else ""
            demonstrations += collect(f"scripted demonstrations{noisy}", seed, noise=level)
    # process i takes every n_envs-th training anatomy from the i-th (with fewer anatomies than processes, they share)
    drawn, stage = (targets, None) if schedule is None else (schedule.unlocked, schedule.stage)
    factories = [
        make_env(list(anatomies[i % len(anatomies) :: n_envs]), drawn, observation, image_size, stage)
        for i in range(n_envs)
    ]
    if ray_address is not None or 1 < workers < n_envs:
        from agents.vec_env import WorkerVecEnv

        vec = WorkerVecEnv(factories, workers, ray=ray_address is not None)
    else:
        vec = SubprocVecEnv(factories) if workers > 1 else DummyVecEnv(factories)
    try:
        vec.seed(seed)
        policy = (
            "MultiInputPolicy"
            if isinstance(vec.observation_space, gym.spaces.Dict)
            else ("CnnPolicy" if observation == "image" else "MlpPolicy")
        )

        def new_model(member_seed: int, net_arch: dict[str, list[int]] | None = None) -> Any:
            kwargs: dict[str, Any] = {"log_std_init": log_std}
            if net_arch is not None:
                kwargs["net_arch"] = net_arch
            return AnchoredPPO(
                policy,
                vec,
                n_steps=n_steps,
                batch_size=min(128, n_steps * n_envs) if batch_size is None else batch_size,
                n_epochs=n_epochs,
                clip_range=clip_range,
                learning_rate=learning_rate,
                gamma=0.99,
                seed=member_seed,
                verbose=0,
                policy_kwargs=kwargs,
                tensorboard_log=str(logdir) if logdir else None,
            )

        def clone(data: list[Demonstration], round_seed: int, what: str) -> Any:
            members = []
            for k in range(clones):
                member = new_model(round_seed + k)
                error = behaviour_clone(member, data, seed=round_seed + k)
                which = f" (clone {k + 1} of {clones})" if clones > 1 else ""
                report(f"{what}{which}: mean squared action error {error:.4f} on {sum(len(d[1]) for d in data)} steps")
                members.append(member)
            if clones == 1:
                return members[0]
            wider = {net: [clones * width for width in widths] for net, widths in members[0].policy.net_arch.items()}
            packed = new_model(round_seed, wider)
            pack_ensemble(packed, members)
            return packed

        if previous is not None:
            model = load_ppo(previous, env=vec, device="auto", tensorboard_log=str(logdir) if logdir else None)
            model.__class__ = AnchoredPPO  # the same model, with the anchored update (PPO's when bc_penalty is 0)
            if bc_penalty > 0 and (init is not None or demos > 0):  # the anchor: --init, or the last cloning
                start = init if init is not None else ckpt_dir / f"ppo_bc_{dagger}_steps.zip"
                model.set_anchor(load_ppo(start, device=model.device).policy, bc_penalty)
        elif init is not None:
            start = load_ppo(init)
            check_observation(start, init, vec.observation_space)
            given = set(getattr(vec.observation_space, "spaces", {}))
            extra = set(getattr(start.observation_space, "spaces", {})) - given
            if extra:
                raise PolicyFileError(
                    f"PPO policy {init}: made for another observation (it also reads "
                    f"{', '.join(sorted(extra))}, which training does not give)"
                )
            model = new_model(seed, start.policy.net_arch)
            model.policy.load_state_dict(start.policy.state_dict())
            with torch.no_grad():
                model.policy.log_std.fill_(log_std)
            model.set_anchor(model.policy, bc_penalty)
        elif not demonstrations:
            model = new_model(seed)
        else:
            model = clone(demonstrations, seed, "behaviour cloning")
            ckpt_dir.mkdir(parents=True, exist_ok=True)
            atomic_write(ckpt_dir / "ppo_bc_0_steps.zip", model.save, suffix=".zip")
            for r in range(1, dagger + 1):
                # DAgger: the clone drives, the scripted policy labels the states the clone itself reaches
                demonstrations += collect(f"DAgger round {r}", seed + r, driver=ckpt_dir / f"ppo_bc_{r - 1}_steps.zip")
                model = clone(demonstrations, seed + r, f"DAgger round {r}")
                atomic_write(ckpt_dir / f"ppo_bc_{r}_steps.zip", model.save, suffix=".zip")
            model.set_anchor(model.policy, bc_penalty)

        class Progress(BaseCallback):
            def _on_step(self) -> bool:
                if progress:
                    progress(self.model.num_timesteps)
                return True

        class CriticWarmup(BaseCallback):
            """Holds the actor while the value function alone learns, until ``critic_warmup`` steps: the first
            advantages of a policy started from a clone come from a value function fitted to other returns, and
            PPO updates on them undo the cloned behaviour."""

            def _hold(self, held: bool) -> None:
                policy = self.model.policy
                actor = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters(), policy.log_std]
                for param in actor:
                    param.requires_grad_(not held)

            def _on_training_start(self) -> None:
                self._hold(self.model.num_timesteps < critic_warmup)

            def _on_rollout_end(self) -> None:
                self._hold(self.model.num_timesteps < critic_warmup)

            def _on_training_end(self) -> None:
                self._hold(False)

            def _on_step(self) -> bool:
                return True

        class Checkpoints(BaseCallback):
            """Saves the model (weights, optimizer state, step count) as ``ppo_<steps>_steps.zip`` right after
            the PPO update that passes each ``checkpoint_every`` steps (a rollout is then complete and learned
            from, so a resumed run loses nothing), and at the end."""

            def _save(self) -> None:
                self._last = self.model.num_timesteps
                ckpt_dir.mkdir(parents=True, exist_ok=True)
                file = ckpt_dir / f"ppo_{self._last}_steps.zip"
                if schedule is not None:  # first: a checkpoint that is there has its curriculum state
                    write_json(curriculum_file(file), schedule.state_dict())
                atomic_write(file, self.model.save, suffix=".zip")

            def _on_training_start(self) -> None:
                self._last = self.model.num_timesteps

            def _on_rollout_start(self) -> None:
                if self.model.num_timesteps - self._last >= checkpoint_every:
                    self._save()

            def _on_training_end(self) -> None:
                if self.model.num_timesteps > self._last:
                    self._save()

            def _on_step(self) -> bool:
                return True

        class Curriculum(BaseCallback):
            """Counts each finished episode of the current stage for the curriculum and, when it advances,
            gives every environment the new stage's targets (``env_method``, whichever vectorized
            environment holds them); logs the stage and the rolling success rate to TensorBoard."""

            def _on_step(self) -> bool:
                assert schedule is not None
                for done, info in zip(self.locals["dones"], self.locals["infos"]):
                    if not done or info.get("curriculum_stage") != schedule.stage:
                        continue
                    if schedule.record(bool(info.get("success", False)), self.model.num_timesteps):
                        self.training_env.env_method("set_curriculum", schedule.unlocked, schedule.stage)
                        report(f"curriculum at {self.model.num_timesteps} steps: {_stage_line(schedule)}")
                return True

            def _on_rollout_end(self) -> None:
                assert schedule is not None
                self.logger.record("curriculum/stage", schedule.stage)
                self.logger.record("curriculum/depth", schedule.depth)
                self.logger.record("curriculum/targets", len(schedule.unlocked))
                self.logger.record("curriculum/window_episodes", len(schedule.recent))
                if schedule.success_rate is not None:
                    self.logger.record("curriculum/success_rate", schedule.success_rate)

        callbacks = CallbackList(
            [Checkpoints(), Progress(), CriticWarmup(), *([Curriculum()] if schedule is not None else [])]
        )
        remaining = max(timesteps - model.num_timesteps, 0) if previous is not None else timesteps
        if remaining > 0:
            model.learn(remaining, callback=callbacks, reset_num_timesteps=previous is None, tb_log_name="ppo")
        atomic_write(out, model.save, suffix=".zip")
        if config is not None:
            more: dict[str, Any] = {"steps_done": int(model.num_timesteps)}
            if schedule is not None:
                more["curriculum"] = schedule.state_dict()
            write_json(out.with_suffix(".json"), _config_doc(config, **more))
    finally:
        vec.close()
    return out


def _held_out(anatomies: Sequence[int | str]) -> str | None:
    """What is wrong with training on ``anatomies``: the validation and evaluation anatomies among them, and
    the other anatomies of the test split (``assets/datasets/splits.yaml``, :mod:`bronchosim.splits`), or None."""
    parts = []
    for name, held in (("evaluation", EVALUATION_ANATOMIES), ("validation", VALIDATION_ANATOMIES)):
        found = [str(a) for a in anatomies if a in held]
        if found:
            article = "an" if name[0] in "aeiou" else "a"
            kind = f"is {article} {name} anatomy" if len(found) == 1 else f"are {name} anatomies"
            parts.append(f"{', '.join(found)} {kind} ({held[0]}-{held[-1]})")
    held = set(EVALUATION_ANATOMIES) | set(VALIDATION_ANATOMIES)
    test = [str(a) for a in anatomies if a not in held and split_of(a) == "test"]
    if test:
        kind = "is a test anatomy" if len(test) == 1 else "are test anatomies"
        parts.append(f"{', '.join(test)} {kind} (the test split of assets/datasets/splits.yaml)")
    return "; ".join(parts) or None


def _parser() -> ArgumentParser:
    from envs.bronchoscopy_env import image_size_arg

    p = ArgumentParser(prog="python -m agents.train", description=__doc__.split("\n\n")[0], epilog=EXIT_CODES_HELP)
    train_span = f"{DEFAULT_ANATOMIES[0]}-{DEFAULT_ANATOMIES[-1]}"
    p.add_argument("--timesteps", type=int, default=200_000, help="total environment steps, default 200000")
    p.add_argument(
        "--envs", type=int, default=2, help="parallel environments of PPO's rollouts (one process each), default 2"
    )
    p.add_argument(
        "--anatomies",
        default=train_span,
        help=f"training anatomies: seeds, imported names or NAME:SEED variations of them, comma-separated, "
        f"A-B for a span of seeds (NAME:A-B of variations); "
        f"default {train_span}; the validation ({VALIDATION_ANATOMIES[0]}-{VALIDATION_ANATOMIES[-1]}) "
        f"and evaluation ({EVALUATION_ANATOMIES[0]}-{EVALUATION_ANATOMIES[-1]}) anatomies and the test split "
        "of assets/datasets/splits.yaml are refused unless --allow-held-out",
    )
    p.add_argument(
        "--allow-held-out",
        action="store_true",
        help="train on validation, evaluation or test-split anatomies too (the policy can then no longer be "
        "measured on them as unseen anatomies)",
    )
    p.add_argument("--targets", default="all", help="comma-separated targets, or 'all' (the 14 non-root nodes)")
    p.add_argument(
        "--observation",
        default="topological",
        choices=("topological", "state", "image"),
        help="observation mode, default topological",
    )
    p.add_argument("--image-size", type=image_size_arg, default=256, help="camera frame size, default 256")
    p.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        help=f"policy file to write (checkpoints go to the folder <name>_checkpoints beside it), default "
        f"{DEFAULT_OUT}; the shipped agents/weights/bc.zip and ppo_state.zip are replaced only when named here",
    )
    p.add_argument(
        "--logdir", type=Path, default=Path("runs/ppo_tb"), help="TensorBoard log folder, default runs/ppo_tb"
    )
    p.add_argument("--checkpoint-every", type=int, default=20_000, help="steps between checkpoints")
    p.add_argument(
        "--resume",
        nargs="?",
        const=True,
        default=None,
        metavar="RUN_DIR_OR_CHECKPOINT",
        help="continue an interrupted run to its --timesteps: from the newest checkpoint of a run's checkpoint "
        "folder (its config.json), from one checkpoint file in it, or, given alone, from the newest one "
        "beside --out; the run's settings are used for the options not given, and an option that changes "
        "the training (not --timesteps, --checkpoint-every, --workers, --ray-address or the folders) is "
        "refused if it differs",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes (or Ray actors with --ray-address) that hold the --envs environments and collect the "
        "demonstrations, default --envs (a local Ray instance gets that many CPUs); the results are the same for "
        "any number",
    )
    add_ray_argument(p, "collect the demonstrations and run PPO's environments")
    p.add_argument("--demos", type=int, default=0, help="scripted episodes to clone before PPO (warm start), default 0")
    p.add_argument(
        "--clones",
        type=int,
        default=1,
        help="behaviour-clone this many policies (seeds --seed, --seed+1, ...) on the same demonstrations "
        "and ship their average as one policy (see pack_ensemble), default 1",
    )
    p.add_argument(
        "--demo-noise",
        default="0",
        help="comma-separated noise levels (standard deviation in action units, correlated over ~10 "
        "frames) added to the scripted policy's executed actions while its clean actions are the "
        "labels (DART); --demos episodes are collected at each level, e.g. 0,0.05 for clean and noisy "
        "copies of the same jobs; default 0",
    )
    p.add_argument(
        "--dagger",
        type=int,
        default=0,
        help="DAgger rounds after cloning: --demos more episodes each, driven by the clone, labelled by "
        "the scripted policy",
    )
    p.add_argument(
        "--demo-cache",
        type=Path,
        default=None,
        help="folder keeping each demonstration and DAgger episode as it finishes: a rerun reads them "
        "instead of running them again (resumes an interrupted collection; delete it when the "
        "simulator, localizer or scripted policy changes)",
    )
    p.add_argument(
        "--log-std", type=float, default=-1.6, help="initial log standard deviation of the actions, default -1.6"
    )
    p.add_argument("--learning-rate", type=float, default=1e-4, help="PPO learning rate, default 1e-4")
    p.add_argument(
        "--init",
        type=Path,
        default=None,
        help="start PPO from this policy file (agents/weights/bc.zip, say) instead of cloning or a fresh "
        "network; its action spread is reset to --log-std",
    )
    p.add_argument(
        "--critic-warmup",
        type=int,
        default=0,
        help="steps at the start of PPO during which only the value function learns (the actor is held), default 0",
    )
    p.add_argument("--n-steps", type=int, default=256, help="steps per environment in each PPO rollout, default 256")
    p.add_argument(
        "--bc-penalty",
        type=float,
        default=0.0,
        metavar="WEIGHT",
        help="add WEIGHT times the squared distance between the policy's mean action and the starting policy's "
        "(--init, or the clone of --demos; no effect on a fresh network) on each minibatch to PPO's loss, "
        "holding it near the cloned behaviour (agents/finetune.py), default 0 (plain PPO)",
    )
    p.add_argument("--n-epochs", type=int, default=10, help="PPO epochs over each rollout, default 10")
    p.add_argument(
        "--clip-range", type=float, default=0.2, help="PPO's clip range of the probability ratio, default 0.2"
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="PPO minibatch size, default min(128, --n-steps * --envs)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the demonstrations, the networks and the environments, default 0"
    )
    p.add_argument(
        "--curriculum",
        action="store_true",
        help="draw PPO's targets by depth in the airway tree: the shallowest first, the next depth added when "
        "the success rate over the last --curriculum-window episodes of the stage reaches "
        "--curriculum-threshold (agents/curriculum.py); off by default (every target from the start)",
    )
    p.add_argument(
        "--curriculum-window",
        type=int,
        default=DEFAULT_WINDOW,
        metavar="EPISODES",
        help=f"finished training episodes the curriculum's success rate is taken over, default {DEFAULT_WINDOW}",
    )
    p.add_argument(
        "--curriculum-threshold",
        type=float,
        default=DEFAULT_THRESHOLD,
        metavar="RATE",
        help=f"success rate in [0, 1] that unlocks the next depth, default {DEFAULT_THRESHOLD}",
    )
    return p


# the settings that change what a run trains: a resumed run must keep them (--timesteps may grow)
TRAINING_SETTINGS = (
    "observation",
    "image_size",
    "anatomies",
    "targets",
    "envs",
    "seed",
    "demos",
    "clones",
    "demo_noise",
    "dagger",
    "log_std",
    "learning_rate",
    "init",
    "critic_warmup",
    "n_steps",
    "bc_penalty",
    "n_epochs",
    "clip_range",
    "batch_size",
    "curriculum",
    "curriculum_window",
    "curriculum_threshold",
)
PATH_SETTINGS = ("out", "logdir", "demo_cache", "init")


def _given(argv: Sequence[str] | None) -> set[str]:
    """The options given on the command line (not left at their defaults)."""
    import argparse

    quiet = _parser()
    for action in quiet._actions:
        action.default = argparse.SUPPRESS
    return set(vars(quiet.parse_args(argv)))


def _run_config(resume: Path) -> tuple[Path, dict[str, Any]]:
    """The checkpoint folder that ``--resume`` names (a run's folder, or one checkpoint in it) and the
    settings saved in its ``config.json``; :class:`InputError` when it is neither."""
    folder = resume.parent if resume.is_file() else resume
    if resume.is_file() and not (resume.name.startswith("ppo_") and resume.suffix == ".zip"):
        raise InputError(f"--resume {resume}: not a checkpoint (ppo_<steps>_steps.zip) of an agents.train run")
    file = folder / "config.json"
    if not folder.is_dir() or not file.is_file():
        raise InputError(
            f"--resume {resume}: no run there (a run's checkpoint folder, <out>_checkpoints, holds config.json)"
        )
    import json

    try:
        config = json.loads(file.read_text(encoding="utf-8"))["config"]
        assert isinstance(config, dict)
    except (ValueError, KeyError, TypeError, AssertionError, OSError) as exc:
        raise InputError(f"--resume {resume}: unreadable {file} ({type(exc).__name__})") from None
    return folder, config


def main(argv: Sequence[str] | None = None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    given = _given(argv)
    saved: dict[str, Any] | None = None
    resume: bool | Path = False
    if args.resume is not None:
        if args.resume is True:
            run_dir = args.out.parent / f"{args.out.stem}_checkpoints"
            if (run_dir / "config.json").is_file():
                saved = _run_config(run_dir)[1]
            resume = True
        else:
            run_dir, saved = _run_config(Path(args.resume))
            resume = Path(args.resume)
        if saved is not None:  # the run's settings for what the command leaves out (where it runs is this command's)
            for key, value in saved.items():
                if key in vars(args) and key not in given and key not in ("resume", "workers", "ray_address"):
                    setattr(args, key, Path(value) if key in PATH_SETTINGS and value is not None else value)
            if resume is not True and "out" not in given:  # the run's policy file, beside its folder as it is now
                name = run_dir.name.removesuffix("_checkpoints") + (Path(args.out).suffix or ".zip")
                args.out = run_dir.parent / name

    from envs.anatomy.registry import parse_anatomies
    from localization.tree import AirwayTree, UnknownNodeError

    tree = AirwayTree.load()
    try:
        targets = tree.resolve_targets(args.targets)
    except UnknownNodeError as exc:
        raise InputError(f"--targets {args.targets}: {exc}") from None
    try:
        anatomies = parse_anatomies(args.anatomies)
    except ValueError as exc:
        raise InputError(f"--anatomies {args.anatomies}: {exc}") from None
    if (
        args.timesteps < 0
        or args.envs < 1
        or args.demos < 0
        or args.clones < 1
        or not anatomies
        or (args.timesteps == 0 and args.demos == 0)
    ):
        raise InputError(
            "--timesteps and --demos must be >= 0 (not both 0), --envs and --clones >= 1, and --anatomies "
            "must name at least one anatomy"
        )
    held_out = _held_out(anatomies)
    if held_out and not args.allow_held_out:
        raise InputError(
            f"--anatomies {args.anatomies}: {held_out}, held out from training; train on others (default "
            f"{DEFAULT_ANATOMIES[0]}-{DEFAULT_ANATOMIES[-1]}, also 61-90) or pass --allow-held-out"
        )
    try:
        demo_noise = tuple(float(v) for v in args.demo_noise.split(","))
        if not all(0.0 <= v < 1.0 for v in demo_noise):
            raise ValueError
    except ValueError:
        raise InputError(f"--demo-noise must be comma-separated numbers in [0, 1), got {args.demo_noise!r}") from None
    if args.workers is not None and not 1 <= args.workers <= args.envs:
        raise InputError(f"--workers must be between 1 and --envs ({args.envs}), got {args.workers}")
    if args.ray_address is not None:
        if not args.ray_address.strip():
            raise InputError("--ray-address is empty: give 'local' or a cluster's address (auto, HOST:PORT)")
        from bronchosim.pool import import_ray

        import_ray()
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "resume"}
    anatomy_list = [a if isinstance(a, int) else str(a) for a in anatomies]  # as JSON keeps them
    config.update(anatomy_list=anatomy_list, target_list=list(targets), demo_noise_levels=list(demo_noise))
    if saved is not None:
        resolved = {"anatomies": "anatomy_list", "targets": "target_list", "demo_noise": "demo_noise_levels"}
        unused = () if config["curriculum"] else ("curriculum_window", "curriculum_threshold")
        differ = [
            k
            for k in TRAINING_SETTINGS
            if k not in unused
            and saved.get(resolved.get(k, k), config[resolved.get(k, k)]) != config[resolved.get(k, k)]
        ]
        if differ:
            where = "beside --out" if resume is True else str(resume)
            parts = [f"--{k.replace('_', '-')} {config[k]} (the run's: {saved.get(k)})" for k in differ]
            raise InputError(
                f"--resume {where}: {', '.join(parts)} would change the training; leave them out to continue "
                "the run as it was, or train a new run with another --out"
            )
    if args.init is not None:
        if args.demos > 0 or args.timesteps == 0 or (args.resume is not None and "init" in given):
            raise InputError(f"--init needs --timesteps > 0, and neither --demos nor --resume; got --init {args.init}")
        from agents.policies import load_ppo

        try:
            load_ppo(args.init)
        except InputError as exc:
            raise InputError(f"--init: {exc}") from None
    if args.critic_warmup < 0 or args.n_steps < 2:
        raise InputError(
            f"--critic-warmup must be >= 0 and --n-steps >= 2, got {args.critic_warmup} and {args.n_steps}"
        )
    if (
        not args.bc_penalty >= 0
        or args.n_epochs < 1
        or not 0 < args.clip_range < 1
        or (args.batch_size is not None and args.batch_size < 2)
    ):
        raise InputError(
            f"--bc-penalty must be >= 0, --n-epochs >= 1, --clip-range in (0, 1) and --batch-size >= 2; got "
            f"{args.bc_penalty}, {args.n_epochs}, {args.clip_range} and {args.batch_size}"
        )
    if args.curriculum_window < 1 or not 0.0 <= args.curriculum_threshold <= 1.0:
        raise InputError(
            f"--curriculum-window must be >= 1 and --curriculum-threshold in [0, 1]; got {args.curriculum_window} "
            f"and {args.curriculum_threshold}"
        )
    if args.demo_cache is not None and args.demo_cache.exists() and not args.demo_cache.is_dir():
        raise InputError(f"--demo-cache must be a folder (it is created if missing), and {args.demo_cache} is a file")
    check_output_file(args.out, "--out")
    check_output_file(args.out.with_suffix(".json"), "--out (its configuration, .json beside it)")
    check_output_folder(args.out.parent / f"{args.out.stem}_checkpoints", "--out")
    if args.logdir is not None:
        check_output_folder(args.logdir, "--logdir")
    if args.demo_cache is not None:
        check_output_folder(args.demo_cache, "--demo-cache")
    from tqdm import tqdm

    bar = tqdm(
        total=args.timesteps, unit="step", file=sys.stderr, dynamic_ncols=True, desc="PPO", disable=args.timesteps == 0
    )

    def progress(n: int) -> None:
        bar.n = min(n, args.timesteps)
        if n % 256 == 0:
            bar.refresh()

    out = train(
        args.timesteps,
        args.out,
        anatomies=anatomies,
        targets=targets,
        n_envs=args.envs,
        observation=args.observation,
        image_size=args.image_size,
        logdir=args.logdir,
        checkpoint_every=args.checkpoint_every,
        resume=resume,
        seed=args.seed,
        progress=progress,
        demos=args.demos,
        dagger=args.dagger,
        log_std=args.log_std,
        learning_rate=args.learning_rate,
        demo_cache=args.demo_cache,
        clones=args.clones,
        demo_noise=demo_noise,
        init=args.init,
        critic_warmup=args.critic_warmup,
        n_steps=args.n_steps,
        bc_penalty=args.bc_penalty,
        n_epochs=args.n_epochs,
        clip_range=args.clip_range,
        batch_size=args.batch_size,
        report=lambda line: tqdm.write(line, file=sys.stderr),
        workers=args.workers,
        ray_address=args.ray_address,
        config=config,
        curriculum=args.curriculum,
        curriculum_window=args.curriculum_window,
        curriculum_threshold=args.curriculum_threshold,
    )
    bar.close()
    print(f"policy saved to {out}")
    return 0


if __name__ == "__main__":
    entry(main, "python -m agents.train")
