"""Generate task-agnostic Kitchen play data locally (issue 7).

The paper's Kitchen data are 603 human teleoperation trajectories (D4RL ``kitchen-mixed``,
algorithm.md §6.2) from servers this machine cannot reach. This module makes play data of the
same kind in the same environment, with the scripted controller of
:mod:`skimo_cli.data.kitchen_control` as the teleoperator.

Per trajectory
--------------
* **Start**: gymnasium-robotics ``FrankaKitchen-v1`` reset, with D4RL's noise ratio 0.1:
  observation noise ``robot_noise_ratio = object_noise_ratio = 0.1`` (as in the skimo Kitchen
  env, issue 5) and an initial-state perturbation of the robot and object joints of
  ``U(-1, 1) * 0.1 * pos_noise_amp`` (gymnasium-robotics' per-joint amplitudes: 0.01 rad on the
  arm). The kettle (a free body) is not perturbed.
* **Sequence**: 4 distinct subtasks drawn from the fixed transition matrix
  :data:`TRANSITIONS` (first from its ``start`` row, then from the row of the last completed
  subtask, renormalised over the subtasks not yet done). The matrix is non-uniform like the
  human data: microwave -> kettle is common (0.55), microwave -> light switch rare (0.02), so
  the Kitchen task's sequence (microwave, kettle, bottom burner, light switch) is frequent and
  the Mis-aligned one (microwave, light switch, slide cabinet, hinge cabinet) is rare. All
  seven subtasks appear across the set. One restriction of the scripted controller: the
  hinge cabinet is only drawn as the 4th subtask (:data:`LAST_ONLY`), since its open door
  blocks the arm's way to other objects (both target tasks have it last or not at all).
* **Execution**: each subtask's script runs with freshly drawn
  :class:`~skimo_cli.data.kitchen_control.ScriptParams` (pre-grasp distance, overshoot,
  pre-grasp jitter, speeds) and Gaussian action noise ``N(0, ACTION_NOISE^2)`` added to every
  action (clipped to [-1, 1]); the executed, noisy action is the one recorded.
* **Failed attempts**: an attempt fails when its subtask is not done at the end of its script
  or within :data:`SUBTASK_STEP_BUDGET` steps, when it undid an earlier subtask, or when it
  completed another subtask by accident (e.g. brushed the light switch on; so the subtasks the
  states show are exactly the ones recorded in the manifest). The
  simulator is then restored to the state before the attempt (its steps are dropped from the
  recording, like a teleoperator's retake) and the subtask retried with new parameters, at
  most :data:`MAX_ATTEMPTS` times in all. When every attempt fails the trajectory ends after
  its last completed subtask ("aborted"); one without any completed subtask is discarded and
  redrawn. Attempts, successes and outcomes are counted in the manifest.
* **End**: after the 4th subtask's retreat, or at :data:`MAX_STEPS` (the step cap; a subtask
  cut by the cap counts as failed). ``dones`` is 1 on the last step only.
* **Recording**: ``obs[k]`` is the 30-D state (``obs59[0:9] ++ obs59[18:39]``: robot and object
  joint positions, noisy as observed) at which ``actions[k]`` (9-D) was taken.

Determinism
-----------
Trajectory ``k`` draws everything (its sequence, script parameters, noise, the environment's
observation-noise seed, redraws) from ``default_rng(SeedSequence(seed, spawn_key=(k,)))``, and
starts from a freshly reset simulation, so the dataset depends only on (seed, episodes), never
on ``jobs``. Workers (multiprocessing ``spawn``) each build their own environment and compute
chunks of indices; the parent reassembles them in index order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from skimo_cli.data.formats import Dataset, from_trajectories
from skimo_cli.data.parallel import generate_indexed
from skimo_cli.errors import DataError

GENERATOR_NAME = "skimo_cli.data.generate_kitchen"
GENERATOR_VERSION = 1
DEFAULT_EPISODES = 603  # the size of SkiMo's Kitchen data (algorithm.md §6.2)
SUBTASKS_PER_TRAJECTORY = 4
MAX_STEPS = 800  # step cap of one trajectory
SUBTASK_STEP_BUDGET = 200  # steps one attempt may take
MAX_ATTEMPTS = 3  # attempts per subtask (the first + 2 retakes)
MAX_DRAWS = 20  # redraws of a trajectory without any completed subtask
ACTION_NOISE = 0.05  # std of the Gaussian noise on every action in [-1, 1]
INIT_NOISE = 0.1  # D4RL noise ratio for the initial-state perturbation

START = "start"
# subtasks drawn only as the last of a trajectory: the open hinge door (z 2.4-2.8, sticking
# out toward the robot) blocks the scripted approach to the top burner and slide cabinet and
# is easily knocked shut by later transits
LAST_ONLY = ("hinge cabinet",)

# Transition probabilities between subtasks (rows: from; columns: to, in SUBTASKS order:
# microwave, kettle, bottom burner, top burner, light switch, slide cabinet, hinge cabinet).
# Each row sums to 1; sampling renormalises over the subtasks not yet done.
TRANSITIONS: dict[str, tuple[float, ...]] = {
    START: (0.40, 0.25, 0.15, 0.05, 0.05, 0.05, 0.05),
    "microwave": (0.00, 0.55, 0.15, 0.10, 0.02, 0.10, 0.08),
    "kettle": (0.10, 0.00, 0.40, 0.20, 0.15, 0.10, 0.05),
    "bottom burner": (0.05, 0.10, 0.00, 0.30, 0.35, 0.15, 0.05),
    "top burner": (0.05, 0.10, 0.20, 0.00, 0.40, 0.20, 0.05),
    "light switch": (0.05, 0.05, 0.05, 0.05, 0.00, 0.50, 0.30),
    "slide cabinet": (0.05, 0.10, 0.05, 0.05, 0.15, 0.00, 0.60),
    "hinge cabinet": (0.10, 0.20, 0.20, 0.20, 0.15, 0.15, 0.00),
}


def next_subtask(
    prev: str, done: list[str], rng: np.random.Generator, exclude: tuple[str, ...] = ()
) -> str | None:
    """Draw the next subtask from row ``prev`` of :data:`TRANSITIONS`, renormalised over the
    subtasks neither done nor excluded; None when no probability mass is left.

    The hinge cabinet is only drawn for the last slot (:data:`LAST_ONLY`): once its door is
    open, the scripted arm cannot reach several other objects without hitting it.
    """
    from skimo_cli.data.kitchen_control import SUBTASKS

    p = np.array(TRANSITIONS[prev], dtype=np.float64)
    last = len(done) == SUBTASKS_PER_TRAJECTORY - 1
    for i, t in enumerate(SUBTASKS):
        if t in done or t in exclude or (t in LAST_ONLY and not last):
            p[i] = 0.0
    total = float(p.sum())
    if total <= 0.0:
        return None
    return SUBTASKS[int(rng.choice(len(SUBTASKS), p=p / total))]


@dataclass
class TrajectoryResult:
    """One kept trajectory and what it took to get it."""

    obs: np.ndarray  # float32 [T, 30]
    actions: np.ndarray  # float32 [T, 9]
    dones: np.ndarray  # uint8 [T], 1 at the last step only
    sequence: list[str]  # the completed subtasks, in order
    attempts: dict[str, int] = field(default_factory=dict)
    successes: dict[str, int] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)  # reason -> count
    outcome: str = "complete"  # complete | aborted | step_cap
    draws: int = 1


class TrajectoryWorker:
    """Per-process state: one KitchenEnv and its scripted runner, reused across trajectories."""

    def __init__(self) -> None:
        from skimo_cli.data import kitchen_control as kc

        self.kc = kc
        self.env = kc.make_kitchen_env()
        self.runner = kc.KitchenRunner(self.env, action_noise=ACTION_NOISE)

    def close(self) -> None:
        self.env.close()


def _attempt(
    worker: TrajectoryWorker, task: str, done: list[str], rng: np.random.Generator, budget: int
) -> tuple[bool, str]:
    """Run one attempt of ``task``; (success, failure reason or "")."""
    kc, r = worker.kc, worker.runner
    ok, steps = r.run_script(task, kc.ScriptParams.sample(rng), rng, max_steps=budget)
    if not ok:
        return False, "step_budget" if steps >= budget else "not_done"
    now = set(r.done_tasks())
    if any(t not in now for t in done):
        return False, "undid_earlier"
    if now - {task, *done}:
        return False, "side_effect"  # completed another subtask by accident
    return True, ""


def generate_trajectory(worker: TrajectoryWorker, seed: int, index: int) -> TrajectoryResult:
    """Trajectory ``index`` of the dataset with ``seed`` (redrawn until it completes a subtask)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
    r = worker.runner
    attempts: dict[str, int] = {}
    successes: dict[str, int] = {}
    failures: dict[str, int] = {}
    for draw in range(1, MAX_DRAWS + 1):
        r.reset(int(rng.integers(2**31 - 1)), rng, init_noise=INIT_NOISE)
        done: list[str] = []
        prev, outcome = START, "complete"
        while len(done) < SUBTASKS_PER_TRAJECTORY:
            task = next_subtask(prev, done, rng)
            if task is None:
                outcome = "aborted"
                break
            snap = r.snapshot()
            ok = False
            for _ in range(MAX_ATTEMPTS):
                left = MAX_STEPS - len(r.actions)
                if left <= 0:
                    break
                attempts[task] = attempts.get(task, 0) + 1
                ok, why = _attempt(worker, task, done, rng, min(SUBTASK_STEP_BUDGET, left))
                if ok:
                    successes[task] = successes.get(task, 0) + 1
                    break
                failures[why] = failures.get(why, 0) + 1
                r.restore(snap)
            if not ok:
                outcome = "step_cap" if MAX_STEPS - len(r.actions) <= 0 else "aborted"
                break
            done.append(task)
            prev = task
        if done:
            n = len(r.actions)
            dones = np.zeros(n, dtype=np.uint8)
            dones[-1] = 1
            return TrajectoryResult(
                obs=np.stack(r.states).astype(np.float32),
                actions=np.stack(r.actions).astype(np.float32),
                dones=dones,
                sequence=done,
                attempts=attempts,
                successes=successes,
                failures=failures,
                outcome=outcome,
                draws=draw,
            )
    raise DataError(
        f"trajectory {index}: no subtask completed in {MAX_DRAWS} draws "
        f"(attempts {attempts}, failures {failures})"
    )


# --------------------------------------------------------------------------- the dataset


def transition_counts(sequences: list[list[str]]) -> dict[str, Any]:
    """Counts of (from, to) subtask transitions, ``start`` row first, as nested lists."""
    from skimo_cli.data.kitchen_control import SUBTASKS

    rows = [START, *SUBTASKS]
    counts = np.zeros((len(rows), len(SUBTASKS)), dtype=np.int64)
    for seq in sequences:
        prev = START
        for t in seq:
            counts[rows.index(prev), SUBTASKS.index(t)] += 1
            prev = t
    return {"rows": rows, "columns": list(SUBTASKS), "counts": counts.tolist()}


def _summary(results: list[TrajectoryResult]) -> dict[str, Any]:
    from skimo_cli.data.kitchen_control import SUBTASKS

    attempts = {t: 0 for t in SUBTASKS}
    successes = {t: 0 for t in SUBTASKS}
    failures: dict[str, int] = {
        "not_done": 0,
        "step_budget": 0,
        "undid_earlier": 0,
        "side_effect": 0,
    }
    outcomes = {"complete": 0, "aborted": 0, "step_cap": 0}
    per_traj = {str(k): 0 for k in range(1, SUBTASKS_PER_TRAJECTORY + 1)}
    for r in results:
        for t, n in r.attempts.items():
            attempts[t] += n
        for t, n in r.successes.items():
            successes[t] += n
        for why, n in r.failures.items():
            failures[why] = failures.get(why, 0) + n
        outcomes[r.outcome] += 1
        per_traj[str(len(r.sequence))] += 1
    rates = {t: (successes[t] / attempts[t] if attempts[t] else None) for t in SUBTASKS}
    return {
        "subtask_attempts": attempts,
        "subtask_successes": successes,
        "subtask_success_rate": rates,
        "failed_attempts": failures,
        "outcomes": outcomes,
        "subtasks_per_trajectory": per_traj,
        "discarded_draws": int(sum(r.draws - 1 for r in results)),
        "transitions": transition_counts([r.sequence for r in results]),
        "transition_probabilities": {k: list(v) for k, v in TRANSITIONS.items()},
    }


def generate_kitchen_dataset(
    episodes: int = DEFAULT_EPISODES,
    seed: int = 0,
    jobs: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> Dataset:
    """Generate ``episodes`` Kitchen play trajectories as a :class:`Dataset`.

    ``jobs`` > 1 runs chunks in a ``spawn`` process pool; the result is identical for any
    ``jobs``. ``progress(done, total)`` is called in this process as trajectories complete.
    The manifest's ``source`` records the generator and its parameters; its ``generator`` dict
    the per-subtask attempts / successes, outcomes and the subtask transition counts.
    """
    results = generate_indexed(
        episodes, seed, jobs, make_worker=TrajectoryWorker, one=generate_trajectory,
        chunk_max=8, chunks_per_job=4, close=TrajectoryWorker.close, progress=progress,
    )  # fmt: skip
    final = [r for r in results if r is not None]
    from skimo_cli.data import kitchen_control as kc

    manifest: dict[str, Any] = {
        "env": "kitchen",
        "source": {
            "kind": "generate",
            "generator": GENERATOR_NAME,
            "generator_version": GENERATOR_VERSION,
            "seed": int(seed),
            "episodes_requested": int(episodes),
            "controller": "scripted DLS task-space controller (skimo_cli.data.kitchen_control)",
            "subtasks_per_trajectory": SUBTASKS_PER_TRAJECTORY,
            "max_steps": MAX_STEPS,
            "subtask_step_budget": SUBTASK_STEP_BUDGET,
            "max_attempts": MAX_ATTEMPTS,
            "action_noise": ACTION_NOISE,
            "init_noise": INIT_NOISE,
            "robot_noise_ratio": kc.ROBOT_NOISE_RATIO,
            "object_noise_ratio": kc.OBJECT_NOISE_RATIO,
            "state": "obs[0:9] ++ obs[18:39] of FrankaKitchen-v1's 59-D observation",
        },
        "generator": _summary(final),
    }
    return from_trajectories(
        ({"obs": r.obs, "actions": r.actions, "dones": r.dones} for r in final), manifest
    )


# --------------------------------------------------------------------------- data summary


def subtask_order(states: np.ndarray) -> list[str]:
    """Subtasks in the order they first reach their goal in ``states`` [T, >=30] (the
    environment's test: distance < 0.3; subtasks already there at step 0 are skipped)."""
    from skimo_cli.data.kitchen_control import SUBTASKS, subtask_definitions

    idx, goals, thresh = subtask_definitions()
    arr = np.asarray(states, dtype=np.float64)
    firsts: list[tuple[int, str]] = []
    for t in SUBTASKS:
        done = np.linalg.norm(arr[:, idx[t]] - goals[t], axis=1) < thresh
        if done.any() and not done[0]:
            firsts.append((int(np.argmax(done)), t))
    return [t for _, t in sorted(firsts)]


def kitchen_subtask_summary(ds: Dataset) -> dict[str, Any]:
    """What ``skimo data info`` shows for a 30-D Kitchen dataset.

    From the states of any Kitchen dataset (generated or imported): the subtasks each
    trajectory completes, in order, and the transition counts between them (``start`` row
    first). For a generated set, also the generator's per-subtask attempts, successes and
    success rates from its manifest.
    """
    from skimo_cli.data.kitchen_control import SUBTASKS

    sequences = [
        subtask_order(ds.observations[a:b])
        for a, b in zip(ds.offsets[:-1], ds.offsets[1:], strict=True)
    ]
    completed = {t: sum(t in s for s in sequences) for t in SUBTASKS}
    out: dict[str, Any] = {
        "trajectories_completing": completed,
        "mean_subtasks_per_trajectory": float(np.mean([len(s) for s in sequences])),
        "transitions": transition_counts(sequences),
        "task_sequences": task_sequence_counts(ds, sequences),
    }
    gen = ds.manifest.get("generator")
    if isinstance(gen, dict) and "subtask_attempts" in gen:
        out["attempts"] = gen.get("subtask_attempts")
        out["successes"] = gen.get("subtask_successes")
        out["success_rate"] = gen.get("subtask_success_rate")
        out["outcomes"] = gen.get("outcomes")
    return out


def _is_subsequence(part: list[str], seq: list[str]) -> bool:
    it = iter(seq)
    return all(any(x == y for y in it) for x in part)


def task_sequence_counts(ds: Dataset, sequences: list[list[str]] | None = None) -> dict[str, Any]:
    """How often the paper's two task orders occur in a Kitchen dataset, in full (k = 4) and as
    prefixes k = 1..3 -- the first thing to ask of kitchen data (issue 25; the paper's Kitchen
    task is well aligned with D4RL's data, the Mis-aligned one is not).

    Per task (``kitchen``: microwave, kettle, bottom burner, light switch; ``misaligned``:
    microwave, light switch, slide cabinet, hinge cabinet) and k, the number of trajectories
    whose

    * ``from_start``: first k completed subtasks are the task's first k (what a trajectory shows
      when it does just the task);
    * ``in_order``: completed subtasks contain the task's first k in that order, others possibly
      between them;
    * ``credited``: states earn at least k under the environment's in-order reward
      (:func:`skimo_cli.envs.kitchen.ordered_progress`: the reward the trajectory would get as
      an episode of that task).
    """
    from skimo_cli.envs.kitchen import KITCHEN_TASKS, MISALIGNED_TASKS, ordered_progress

    bounds = list(zip(ds.offsets[:-1], ds.offsets[1:], strict=True))
    if sequences is None:
        sequences = [subtask_order(ds.observations[a:b]) for a, b in bounds]
    out: dict[str, Any] = {"trajectories": len(sequences)}
    for name, tasks in (("kitchen", KITCHEN_TASKS), ("misaligned", MISALIGNED_TASKS)):
        credited = [int(ordered_progress(tasks, ds.observations[a:b])[-1]) for a, b in bounds]
        row: dict[str, Any] = {"tasks": list(tasks)}
        row["from_start"] = {
            str(k): sum(seq[:k] == list(tasks[:k]) for seq in sequences) for k in range(1, 5)
        }
        row["in_order"] = {
            str(k): sum(_is_subsequence(list(tasks[:k]), seq) for seq in sequences)
            for k in range(1, 5)
        }
        row["credited"] = {str(k): sum(c >= k for c in credited) for k in range(1, 5)}
        out[name] = row
    return out
