"""The downstream RL loop (Algorithm 3; algorithm.md §5): act, store, update, evaluate, log.

One episode: reset, then repeatedly choose a skill (:class:`~skimo_cli.engine.agent.SkiMoAgent`:
prior samples during warm-up, CEM afterwards) and run the frozen low-level policy for up to H
env steps, summing the reward into one high-level transition (state, skill, summed reward,
done). Whenever at least ``rl.env_steps_per_update`` env steps have passed since the last
round, and only at a skill boundary (as the official runner), past warm-up: a round of
``rl.minibatches_per_update`` updates on N+1-state windows from the replay of complete
episodes (with ``rl.warmup_update_burst`` the first round adds
``warmup_steps * minibatches / env_steps_per_update`` updates). The planning schedules read the
env step of the last round, as in the official code.

Checkpoints (every ``rl.checkpoint_every`` env steps and after ``rl.checkpoint_minutes`` of wall
clock, written at the next episode end, and at the end; of the wall-clock ones only the newest
is kept) hold the learner, the replay buffer, every random state (replay sampling, update noise,
acting noise, the env's own generator) and the loop counters, so ``--resume`` continues exactly.
The loop never prints; it reports through :class:`TrainHooks`.
"""

from __future__ import annotations

import datetime as _dt
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from skimo_cli.engine.checkpoint import load_for_resume, save_checkpoint
from skimo_cli.engine.device import restore_generator
from skimo_cli.engine.learner import MetricSums
from skimo_cli.engine.loops.evaluate import Reached, subtask_flags
from skimo_cli.engine.loops.hooks import TrainHooks
from skimo_cli.engine.methods import build_agent, build_learner
from skimo_cli.engine.replay import EpisodeReplay, rng_from_state, rng_state
from skimo_cli.envs.factory import env_spec, make_env
from skimo_cli.fsutil import atomic_write_json
from skimo_cli.presets import Preset, preset_to_dict
from skimo_cli.runlog.mcap_log import (
    McapLog,
    cut_logs,
    line_strip_scene,
    log_position,
    next_log_path,
)
from skimo_cli.runlog.metrics import MetricsWriter
from skimo_cli.runlog.rundir import CONFIG, read_manifest

SUMMARY_FILE = "summary.json"


def episode_score(preset: Preset, ret: float, info: dict[str, Any]) -> float:
    """The paper's metric: Maze success (return / 100), else completed subtasks (= return)."""
    return env_spec(preset).score_scale * ret


def plan_value_check(
    predicted: list[tuple[int, Any]], rewards: list[float], gamma: float
) -> dict[str, float]:
    """Does planning value what it gets? ``plan/predicted``: the mean over the episode's plans of
    the elites' mean return G (sum_j gamma^j R + gamma^n Q, the model's estimate of the value of
    the state under the plan); ``plan/realized``: the mean over the same high-level steps of the
    discounted return-to-go that followed, sum_k gamma^(k-t) r_k (the episode's end is terminal,
    as in the TD target); ``plan/overestimate`` their difference. Empty without plans (warm-up,
    no CEM)."""
    if not predicted:
        return {}
    to_go, g = np.zeros(len(rewards)), 0.0
    for k in range(len(rewards) - 1, -1, -1):
        g = rewards[k] + gamma * g
        to_go[k] = g
    steps = [t for t, _ in predicted]
    pred = float(torch.stack([v for _, v in predicted]).float().mean())
    real = float(to_go[steps].mean())
    return {"plan/predicted": pred, "plan/realized": real, "plan/overestimate": pred - real}


class TrainRun:
    """State of one downstream run (fresh or resumed) in the run directory ``run``."""

    def __init__(
        self,
        preset: Preset,
        pretrained: dict[str, Any],
        run: Path,
        *,
        device: torch.device,
        seed: int,
        resume: bool = False,
    ) -> None:
        self.preset, self.run, self.device, self.seed = preset, Path(run), device, seed
        self.rl = preset.rl
        self.spec = env_spec(preset)
        self.env = make_env(preset)
        self.learner = build_learner(pretrained, preset, device)  # rl.algorithm's learner
        self.agent = build_agent(self.learner, preset, device)
        self.replay = EpisodeReplay(preset.env.obs_dim, preset.model.skill_dim, self.rl.buffer_size)
        self.rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2,)))
        # generators on the run's device: no CPU generator feeds a device tensor (issue 28)
        self.update_gen = torch.Generator(device=device).manual_seed(seed + 11)
        self.act_gen = torch.Generator(device=device).manual_seed(seed + 12)
        self.pretrained_path = str(pretrained.get("path", ""))
        self.env_step = 0
        self.episodes = 0
        self.updates = 0
        self.schedule_step = 0
        self.since_update = 0
        self.burst_done = False
        self.next_eval = self.rl.eval_every
        self.next_checkpoint = self.rl.checkpoint_every
        self.next_plan_log = 0
        self.env_seeded = False
        self.mcap: McapLog | None = None  # the open log while run_until runs
        self.log_position: dict[str, Any] | None = None  # the restored checkpoint's log position
        self.recent_scores: list[float] = []
        self._timed_checkpoint: Path | None = None  # the newest checkpoint due by time only
        self.clock = time.monotonic  # wall clock of checkpoint_minutes (a test may replace it)
        if resume:
            self._restore()

    # -- checkpoints -------------------------------------------------------------------------
    def checkpoint(self, *, timed: bool = False) -> Path:
        """Write a checkpoint (model, optimisers, replay, generators, loop counters). ``timed``:
        one due by wall-clock time only, replaced by the next checkpoint of any kind."""
        env_rng = self.env.unwrapped.np_random.bit_generator.state if self.env_seeded else None
        payload = {
            "kind": "train",
            "step": self.env_step,
            "seed": self.seed,
            "preset": preset_to_dict(self.preset),
            "pretrained": self.pretrained_path,
            "state": self.learner.state_dict(),
            "replay": self.replay.state_dict(),
            "rng": {
                "replay": rng_state(self.rng),
                "update": self.update_gen.get_state(),
                "act": self.act_gen.get_state(),
                "env": env_rng,
            },
            "loop": {
                "episodes": self.episodes,
                "updates": self.updates,
                "schedule_step": self.schedule_step,
                "since_update": self.since_update,
                "burst_done": self.burst_done,
                "next_eval": self.next_eval,
                "next_checkpoint": self.next_checkpoint,
                "next_plan_log": self.next_plan_log,
                "recent_scores": list(self.recent_scores),
            },
        }
        if self.mcap is not None:  # where the log stands, so a resumed run continues it there
            payload["log"] = self.log_position = log_position(self.mcap)
        path = save_checkpoint(self.run, payload, replaces=self._timed_checkpoint)
        self._timed_checkpoint = path if timed else None
        return path

    def _restore(self) -> None:
        ckpt = load_for_resume(self.run, "train", self.preset, self.learner)
        self.replay.load_state_dict(ckpt["replay"])
        self.rng = rng_from_state(ckpt["rng"]["replay"])
        restore_generator(self.update_gen, ckpt["rng"]["update"], str(self.run))
        restore_generator(self.act_gen, ckpt["rng"]["act"], str(self.run))
        if ckpt["rng"]["env"] is not None:
            self.env.reset(seed=self.seed)  # creates the generator; its state is replaced next
            self.env.unwrapped.np_random.bit_generator.state = ckpt["rng"]["env"]
            self.env_seeded = True
        loop = ckpt["loop"]
        self.env_step = int(ckpt["step"])
        for key in (
            "episodes",
            "updates",
            "schedule_step",
            "since_update",
            "next_eval",
            "next_checkpoint",
            "next_plan_log",
        ):
            setattr(self, key, int(loop[key]))
        self.burst_done = bool(loop["burst_done"])
        self.recent_scores = [float(x) for x in loop["recent_scores"]]
        self.log_position = ckpt.get("log")

    # -- updates -------------------------------------------------------------------------------
    def _update_round(self) -> dict[str, float]:
        n, k = self.learner.window, self.rl.minibatches_per_update
        if not self.burst_done and self.rl.warmup_update_burst:
            k += (
                self.rl.warmup_steps
                * self.rl.minibatches_per_update
                // self.rl.env_steps_per_update
            )
        self.burst_done = True
        sums = MetricSums()  # on the device: the round's metrics are read back once, at its end
        for _ in range(k):
            batch = self.replay.sample_torch(self.rl.batch_size, n, self.rng, self.device)
            sums.add(self.learner.update_tensors(batch, self.update_gen))
        self.updates += k
        self.schedule_step = self.env_step
        return sums.floats()

    # -- episodes ------------------------------------------------------------------------------
    def _reset(self, env: Any, seed: int | None) -> np.ndarray:
        obs, info = env.reset(seed=seed)
        self._reach = Reached(info)  # Kitchen: the subtasks brought to their goal in any order
        return obs

    def run_episode(
        self,
        mcap: McapLog | None,
        metrics: MetricsWriter | None,
        hooks: TrainHooks,
    ) -> dict[str, Any]:
        """One training episode, with update rounds at skill boundaries.

        An episode always runs to its end, even past ``total_steps``: only complete episodes
        are stored and sampleable (§6.1), and checkpoints fall on episode boundaries.
        """
        env, rl, big_h = self.env, self.rl, self.preset.model.skill_horizon
        obs = self._reset(env, None if self.env_seeded else self.seed)
        self.env_seeded = True
        hl_obs = [obs.astype(np.float32)]
        hl_skills: list[np.ndarray] = []
        hl_rewards: list[float] = []
        hl_dones: list[float] = []
        predicted: list[tuple[int, Any]] = []  # (HL step, the plan's elite return mean), CEM only
        path = [obs[:2].copy()]
        prev_mean = None
        recurrent = getattr(self.agent, "recurrent", False)  # Dreamer carries its RSSM state
        done = False
        ret, t, info = 0.0, 0, {}
        while not done:
            plan_logged = self.env_step >= self.next_plan_log and self.env_step >= rl.warmup_steps
            z, prev_mean, stats = self.agent.choose_skill(
                obs, env_step=self.env_step, schedule_step=self.schedule_step,
                prev_mean=prev_mean if (self.preset.cem.warm_start or recurrent) else None,
                explore=True, generator=self.act_gen,
            )  # fmt: skip
            if "elite_return_mean" in stats:  # read at the episode's end (no sync here)
                predicted.append((len(hl_skills), stats["elite_return_mean"]))
            if plan_logged and mcap is not None and stats:
                self._log_plan(mcap, obs, stats)
                self.next_plan_log = self.env_step + rl.plan_log_every
            elif plan_logged and mcap is not None and recurrent:  # Dreamer: its imagined rollout
                self._log_dream(mcap, obs, prev_mean)
                self.next_plan_log = self.env_step + rl.plan_log_every
            skill_reward = 0.0
            z_np = z.cpu().numpy()
            for j in range(big_h):
                action = self.agent.act(obs, z, j)
                obs, reward, terminated, truncated, info = env.step(action)
                done = bool(terminated or truncated)
                skill_reward += float(reward)
                self._reach.see(info)
                if mcap is not None and rl.log_env_steps:
                    mcap.log(
                        "/train/step",
                        {"step": self.env_step, "episode": self.episodes, "t": t, "state": obs, "action": action,
                         "reward": float(reward), "skill": z_np, "done": done},
                        log_time_ns=self.env_step * self.spec.log_ns_per_step,
                    )  # fmt: skip
                self.env_step += 1
                self.since_update += 1
                t += 1
                if self.preset.env.kind == "maze":
                    path.append(obs[:2].copy())
                if done:
                    break
            ret += skill_reward
            hl_obs.append(obs.astype(np.float32))
            hl_skills.append(z_np)
            hl_rewards.append(skill_reward * self.preset.env.reward_scale)
            hl_dones.append(1.0 if done else 0.0)  # a timeout counts as terminal (§3.2)
            if self.since_update >= rl.env_steps_per_update:
                self.since_update = 0
                if self.env_step >= rl.warmup_steps and self.replay.can_sample(self.learner.window):
                    m = self._update_round()
                    if metrics is not None:
                        metrics.write(
                            {"step": self.env_step, "phase": "update", "updates": self.updates, **m}
                        )
                    if hooks.on_update:
                        hooks.on_update(self.env_step, m)
        self.replay.add_episode(
            np.stack(hl_obs),
            np.stack(hl_skills),
            np.asarray(hl_rewards, np.float32),
            np.asarray(hl_dones, np.float32),
        )
        self.episodes += 1
        score = episode_score(self.preset, ret, info)
        self.recent_scores = (self.recent_scores + [score])[-20:]
        record = {"step": self.env_step, "phase": "episode", "episode": self.episodes, "return": ret,
                  "score": score, "length": t, "success": bool(info.get("success", False)),
                  **subtask_flags(info), **self._reach.record(),
                  **plan_value_check(predicted, hl_rewards, rl.gamma)}  # fmt: skip
        if metrics is not None:
            metrics.write(record)
        if mcap is not None and self.preset.env.kind == "maze":
            ts = self.env_step * self.spec.log_ns_per_step
            mcap.scene(
                "/train/paths",
                line_strip_scene([(f"episode-{self.episodes}", path, (0.1, 0.3, 0.9, 1.0))], ts),
                log_time_ns=ts,
            )
        if hooks.on_episode:
            hooks.on_episode(record)
        return record

    @torch.no_grad()
    def evaluate(self, episodes: int) -> dict[str, Any]:
        """Evaluation episodes without exploration noise (periodic evaluation, §5).

        The k-th periodic evaluation (k = 1, 2, ...: ``next_eval`` = k * eval_every when it
        falls due) resets its episodes with the seeds after those of evaluation k - 1, so each
        evaluation sees new starts, as the official trainer's eval env does (seeded once, then
        reset on without a seed); a fixed seed showed every evaluation of a run the same start.
        Still a function of the run's seed alone, so a resumed run evaluates as an unbroken one.
        """
        from skimo_cli.engine.loops.evaluate import run_episodes, summarize

        gen = torch.Generator(device=self.device).manual_seed(self.seed + 1000 + self.env_step)
        k = max(1, self.next_eval // max(1, self.rl.eval_every))
        results = run_episodes(
            self.agent, self._eval_env(), self.preset, episodes,
            seed=self.seed + 10_000 + (k - 1) * episodes,
            generator=gen, schedule_step=self.schedule_step,
        )  # fmt: skip
        return {"episodes": results, **summarize(results, self.spec.score_name)}

    def _eval_env(self) -> Any:
        if not hasattr(self, "_eval_env_cache"):
            self._eval_env_cache = make_env(self.preset)
        return self._eval_env_cache

    def _log_plan(self, mcap: McapLog, obs: np.ndarray, stats: dict[str, Any]) -> None:
        ts = self.env_step * self.spec.log_ns_per_step
        elites = stats.get("elite_actions")
        returns = stats.get("elite_returns")
        if elites is None or returns is None:
            return
        elites = elites.cpu()
        returns = returns.cpu()
        top = torch.argsort(returns, descending=True)[: min(8, len(returns))]
        imagined = [self.agent.imagine(obs, elites[i].to(self.device)) for i in top]
        mcap.log(
            "/train/plan",
            {"step": self.env_step, "state": obs, "horizon": int(stats.get("horizon", elites.shape[1])),
             "elite_returns": returns[top].numpy(), "elite_skills": elites[top].numpy(),
             "imagined_states": np.stack(imagined)},
            log_time_ns=ts,
        )  # fmt: skip
        if self.preset.env.kind == "maze":
            strips = [
                (f"imagined-{j}", [tuple(p) for p in im[:, :2]], (1.0, 0.5, 0.0, 0.8))
                for j, im in enumerate(imagined)
            ]
            mcap.scene("/train/plan_paths", line_strip_scene(strips, ts), log_time_ns=ts)

    def _log_dream(self, mcap: McapLog, obs: np.ndarray, carry: Any) -> None:
        """Dreamer's imagined trajectory from the current state (the actor's modes through the
        RSSM, decoded): ``/train/plan`` with one imagined path and no elites."""
        ts = self.env_step * self.spec.log_ns_per_step
        steps = self.preset.dreamer.imagine_horizon
        g = torch.Generator(device=self.device).manual_seed(self.env_step)
        imagined = self.agent.dream(carry, steps, g)
        mcap.log(
            "/train/plan",
            {"step": self.env_step, "state": obs, "horizon": steps,
             "elite_returns": np.zeros(0, np.float32),
             "elite_skills": np.zeros((0, steps, self.preset.model.skill_dim), np.float32),
             "imagined_states": imagined[None]},
            log_time_ns=ts,
        )  # fmt: skip
        if self.preset.env.kind == "maze":
            strip = [("imagined-0", [tuple(p) for p in imagined[:, :2]], (1.0, 0.5, 0.0, 0.8))]
            mcap.scene("/train/plan_paths", line_strip_scene(strip, ts), log_time_ns=ts)

    # -- the loop ------------------------------------------------------------------------------
    def _open_log(self) -> McapLog:
        self.mcap = McapLog(
            next_log_path(self.run / "logs", "train"),
            manifest=read_manifest(self.run),
            config_yaml=(self.run / CONFIG).read_text(encoding="utf-8"),
        )
        return self.mcap

    def run_until(self, total_steps: int, hooks: TrainHooks | None = None) -> dict[str, Any]:
        hooks = hooks or TrainHooks()
        if self.env_step > 0:
            MetricsWriter.truncate_after(self.run, self.env_step)
            # resumed: the logs end where the checkpoint is (no repeated steps)
            cut_logs(self.run / "logs", "train", self.log_position)
        metrics = MetricsWriter(self.run)
        mcap = self._open_log()
        file_start = self.env_step
        stopped = False
        last_eval: dict[str, Any] = {}
        t0, s0 = time.perf_counter(), self.env_step
        # wall-clock checkpoints beside rl.checkpoint_every (at an episode end, like those)
        every_s = self.rl.checkpoint_minutes * 60.0 if self.rl.checkpoint_minutes > 0 else None
        last_ckpt = self.clock()
        try:
            while self.env_step < total_steps:
                if self.env_step - file_start >= self.rl.log_rotate_steps:
                    mcap.close()  # a new file only when an episode follows: none stays empty
                    mcap = self._open_log()
                    file_start = self.env_step
                self.run_episode(mcap, metrics, hooks)
                if self.env_step >= self.next_eval:
                    ev = self.evaluate(self.rl.eval_episodes)
                    last_eval = {"score": ev["score_mean"], "return": ev["return_mean"]}
                    metrics.write(
                        {
                            "step": self.env_step,
                            "phase": "eval",
                            "eval/score": ev["score_mean"],
                            "eval/return": ev["return_mean"],
                        }
                    )
                    if hooks.on_eval:
                        hooks.on_eval(self.env_step, last_eval)
                    while self.next_eval <= self.env_step:
                        self.next_eval += self.rl.eval_every
                if self.env_step >= self.next_checkpoint:
                    while self.next_checkpoint <= self.env_step:
                        self.next_checkpoint += self.rl.checkpoint_every
                    self.checkpoint()
                    last_ckpt = self.clock()
                elif every_s is not None and self.clock() - last_ckpt >= every_s:
                    self.checkpoint(timed=True)
                    last_ckpt = self.clock()
                if hooks.should_stop():
                    stopped = True
                    break
            ckpt = self.checkpoint()
        finally:
            metrics.close()
            self.mcap = None
            mcap.close()
        elapsed = time.perf_counter() - t0
        summary = {
            "kind": "train",
            "finished": not stopped and self.env_step >= total_steps,
            "stopped_early": stopped,
            "step": self.env_step,
            "total_steps": total_steps,
            "episodes": self.episodes,
            "updates": self.updates,
            "score_recent_mean": float(np.mean(self.recent_scores)) if self.recent_scores else None,
            "eval": last_eval,
            "checkpoint": str(ckpt),
            "pretrained": self.pretrained_path,
            "seconds": elapsed,
            "env_steps_per_s": (self.env_step - s0) / max(elapsed, 1e-9),
            "ended_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write_json(self.run / SUMMARY_FILE, summary)
        return summary
