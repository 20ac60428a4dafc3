"""The pre-training loop (Algorithm 1): windows -> Eq. 5 updates -> metrics, validation, logs.

One *pre-training step* is ``pretrain.minibatches_per_step`` gradient updates (Table 2: 5), each
on its own batch of N*H+1-step windows. Every ``log_every`` steps a ``train`` line (the mean of
the updates since the last line) goes to ``metrics.jsonl`` and MCAP; every ``val_every`` steps a
fixed set of validation windows gives the validation losses, the open-loop prediction error of
the skill dynamics after 1..N skills, MCAP messages of real vs imagined states (and, for Maze,
3D line strips and a PNG of the paths); every ``checkpoint_every`` steps and at the end a
checkpoint is written, and also whenever ``checkpoint_minutes`` of wall-clock time have passed
since the last one (the first metrics line is written after the first step).

Reproducibility: the training windows come from a NumPy generator and every random number of the
loss from a torch generator, both seeded from the run's seed and saved in each checkpoint with
the model, the optimisers and the metrics accumulator; validation uses its own fixed windows and
a generator re-seeded each time. A resumed run therefore writes the same ``metrics.jsonl`` as an
uninterrupted one (timing fields, under ``time/``, excepted).

The loop never prints: it reports through :class:`PretrainHooks`.
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from skimo_cli.data.formats import Dataset
from skimo_cli.engine.checkpoint import load_for_resume, save_checkpoint
from skimo_cli.engine.device import restore_generator
from skimo_cli.engine.learner import MetricSums, PretrainLearner
from skimo_cli.engine.loops.hooks import PretrainHooks
from skimo_cli.engine.losses import pretrain_loss
from skimo_cli.engine.replay import WindowSampler, rng_from_state, rng_state, split_indices
from skimo_cli.engine.world_model import SkiMoModel, build_model
from skimo_cli.errors import CheckpointError, DataError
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
VAL_SEED = 20220901  # fixed validation windows / loss noise, independent of the run's seed
LOG_NS_PER_STEP = 1_000_000  # MCAP log time = step x 1 ms (deterministic, monotonic)


def check_dataset(preset: Preset, ds: Dataset) -> None:
    """The dataset must be the preset's (environment and dimensions) and hold full windows."""
    want_env = preset.env.dataset
    got_env = ds.manifest.get("env")
    if got_env is not None and got_env != want_env:
        raise DataError(
            f"dataset is '{got_env}' data but preset '{preset.name}' needs '{want_env}' "
            f"(run `skimo data fetch {want_env}`)"
        )
    if (ds.obs_dim, ds.action_dim) != (preset.env.obs_dim, preset.env.action_dim):
        raise DataError(
            f"dataset has obs/action dims {ds.obs_dim}/{ds.action_dim} but preset "
            f"'{preset.name}' needs {preset.env.obs_dim}/{preset.env.action_dim}"
        )


def _nest(flat: dict[str, float], step: int) -> dict[str, Any]:
    """{"loss/total": x} -> {"step": s, "loss": {"total": x}} (Foxglove plot paths)."""
    out: dict[str, Any] = {"step": step}
    for key, value in flat.items():
        node = out
        parts = key.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


@torch.no_grad()
def open_loop_prediction(
    model: SkiMoModel, obs: torch.Tensor, actions: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Roll the skill dynamics open loop from s_0 over the N skills of each window.

    obs [B, N*H+1, obs_dim], actions [B, N*H, A]. Skills are the posterior modes
    z_t = tanh(mu_q(a_{tH:tH+H}, E^L(s_{tH:tH+H}))); predictions h^_0 = E(s_0),
    h^_{t+1} = D(h^_t, z_t) are decoded by O (mean) and un-normalised.
    Returns ``real`` and ``imagined`` [B, N+1, obs_dim] at the skill boundaries s_{tH}, and
    ``latent_error`` [B, N+1]: mean over dims of (h^_t - E^-(s_tH))^2, the latent-space error.
    """
    big_h = model.skill_horizon
    b, w, _ = obs.shape
    n = (w - 1) // big_h
    e = model.encode_ll(obs[:, : n * big_h]).reshape(b, n, big_h, -1)
    z = model.skill_posterior(actions.reshape(b, n, big_h, -1), e).mode  # [B, N, Z]
    h = model.encode(obs[:, 0])
    latents = [h]
    for t in range(n):
        h = model.world.next(h, z[:, t])
        latents.append(h)
    latent = torch.stack(latents, dim=1)  # [B, N+1, d_h]
    mean, _std = model.decode(latent)  # preprocessed space
    norm = model.normalizer
    imagined = (mean - norm.shift) / norm.scale if norm.enabled else mean
    target = model.encode_target(obs[:, ::big_h])  # E^-(s_tH), what consistency trains D towards
    latent_error = (latent - target).square().mean(-1)
    return {"real": obs[:, ::big_h], "imagined": imagined, "latent_error": latent_error}


def prediction_errors(real: torch.Tensor, imagined: torch.Tensor, maze: bool) -> dict[str, float]:
    """RMSE over all dims (and Maze position distance) after 1 skill and after N skills."""
    rmse = (imagined - real).square().mean(-1).sqrt()  # [B, N+1]
    out = {"pred/rmse_1": float(rmse[:, 1].mean()), "pred/rmse_final": float(rmse[:, -1].mean())}
    if maze:
        dist = (imagined[..., :2] - real[..., :2]).norm(dim=-1)  # [B, N+1]
        out["pred/pos_error_1"] = float(dist[:, 1].mean())
        out["pred/pos_error_final"] = float(dist[:, -1].mean())
        # reference: predicting "the agent stays where it started"
        static = (real[:, -1, :2] - real[:, 0, :2]).norm(dim=-1)
        out["pred/pos_error_static_final"] = float(static.mean())
    return out


class PretrainRun:
    """State of one pre-training run (fresh or resumed) in ``run`` (a run directory)."""

    def __init__(
        self,
        preset: Preset,
        dataset: Dataset,
        run: Path,
        *,
        device: torch.device,
        seed: int,
        resume: bool = False,
    ) -> None:
        check_dataset(preset, dataset)
        self.preset, self.dataset, self.run, self.device, self.seed = (
            preset,
            dataset,
            Path(run),
            device,
            seed,
        )
        cfg = preset.pretrain
        self.cfg = cfg
        train_idx, val_idx = split_indices(dataset.num_trajectories, cfg.val_fraction)
        window = preset.window_length
        self.train = WindowSampler(dataset, train_idx, window, name="train")
        self.val = (
            WindowSampler(dataset, val_idx, window, name="validation") if len(val_idx) else None
        )
        val_source = self.val or self.train
        self.val_batch = {
            k: torch.from_numpy(v).to(device)
            for k, v in val_source.fixed(min(cfg.batch_size, 512), VAL_SEED).items()
        }
        torch.manual_seed(seed)  # nothing should use it; belt and braces for library code
        self.model = build_model(preset, seed=seed)
        self.learner = PretrainLearner(self.model, preset, device)
        self.rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
        self.gen = torch.Generator(device=device).manual_seed(seed + 1)  # on the run's device
        self.step = 0
        self.mcap: McapLog | None = None  # the open log while run_until runs
        self.log_position: dict[str, Any] | None = None  # the restored checkpoint's log position
        self.accum = MetricSums()  # per-step means since the last metrics line, on the device
        self._timed_checkpoint: Path | None = None  # the newest checkpoint due by time only
        self.clock = time.monotonic  # wall clock of checkpoint_minutes (a test may replace it)
        self.data_sha256 = str(dataset.manifest.get("data_sha256", ""))
        self.walls = None
        if preset.env.kind == "maze":
            from skimo_cli.data.maze_coverage import maze_walls

            self.walls = maze_walls()
        if resume:
            self._restore()

    # -- checkpoints -------------------------------------------------------------------------
    def checkpoint(self, *, timed: bool = False) -> Path:
        """Write a checkpoint. ``timed``: one due by wall-clock time only, replaced by the next
        checkpoint of any kind (the step-interval and final checkpoints are kept)."""
        payload = {
            "kind": "pretrain",
            "step": self.step,
            "seed": self.seed,
            "preset": preset_to_dict(self.preset),
            "dataset_sha256": self.data_sha256,
            "state": self.learner.state_dict(),
            "rng": {"numpy": rng_state(self.rng), "torch": self.gen.get_state()},
            "accum": {"sums": self.accum.floats(mean=False), "count": self.accum_count},
        }
        if self.mcap is not None:  # where the log stands, so a resumed run continues it there
            payload["log"] = self.log_position = log_position(self.mcap)
        path = save_checkpoint(self.run, payload, replaces=self._timed_checkpoint)
        self._timed_checkpoint = path if timed else None
        return path

    def _restore(self) -> None:
        ckpt = load_for_resume(self.run, "pretrain", self.preset, self.learner)
        self._restore_payload(ckpt)

    def restore_from_skill_file(self, payload: dict[str, Any]) -> None:
        """Continue the pre-training a skill file with optimiser state holds (``pretrain
        --resume FILE``): model, optimisers, random generators, step and metrics accumulator,
        so this run's losses are the ones a resume of the original run would have written."""
        from skimo_cli.presets import preset_from_dict
        from skimo_cli.runlog.resume import same_but_resumable

        theirs = preset_from_dict(payload["preset"], source=payload["path"])
        if not same_but_resumable(theirs, self.preset, "pretrain"):
            raise CheckpointError(
                f"{payload['path']}: the skill file's preset differs from the run's"
            )
        try:
            self.learner.load_state_dict(payload["state"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise CheckpointError(f"{payload['path']}: does not match this model ({e})") from None
        self._restore_payload(payload)

    def _restore_payload(self, ckpt: dict[str, Any]) -> None:
        if (
            ckpt["dataset_sha256"]
            and self.data_sha256
            and ckpt["dataset_sha256"] != self.data_sha256
        ):
            raise CheckpointError(
                f"{ckpt['path']}: trained on dataset sha256 {ckpt['dataset_sha256'][:12]}…, but the "
                f"dataset now has {self.data_sha256[:12]}… (was it regenerated?)"
            )
        self.rng = rng_from_state(ckpt["rng"]["numpy"])
        restore_generator(self.gen, ckpt["rng"]["torch"], str(ckpt.get("path", self.run)))
        self.step = int(ckpt["step"])
        self.accum = MetricSums.from_floats(
            dict(ckpt["accum"]["sums"]), int(ckpt["accum"]["count"]), self.device
        )
        self.log_position = ckpt.get("log")

    # -- one step ------------------------------------------------------------------------------
    def train_step(self) -> dict[str, torch.Tensor]:
        """``minibatches_per_step`` updates; returns their mean metrics as 0-dim tensors on the
        device (added to the logging accumulator; nothing is read back to the host here)."""
        sums = MetricSums()
        for _ in range(self.cfg.minibatches_per_step):
            batch = self.train.sample_torch(self.cfg.batch_size, self.rng, self.device)
            sums.add(self.learner.update_tensors(batch, self.gen))
        self.step += 1
        mean = sums.mean()
        self.accum.add(mean)
        return mean

    @property
    def accum_count(self) -> int:
        return self.accum.count

    def flush_train_metrics(self) -> dict[str, float]:
        """The mean of the steps since the last flush, read back once; the accumulator resets."""
        out = self.accum.floats()
        self.accum = MetricSums()
        return out

    @torch.no_grad()
    def validate(self) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
        self.model.eval()
        try:
            g = torch.Generator(device=self.device).manual_seed(VAL_SEED)
            _losses, metrics = pretrain_loss(self.model, self.val_batch, self.cfg, g)
            out = {k: float(v) for k, v in metrics.items()}
            pred = open_loop_prediction(
                self.model, self.val_batch["obs"], self.val_batch["actions"]
            )
            out.update(
                prediction_errors(pred["real"], pred["imagined"], self.preset.env.kind == "maze")
            )
            out["pred/latent_mse_final"] = float(pred["latent_error"][:, -1].mean())
        finally:
            self.model.train()
        return out, pred

    # -- the loop --------------------------------------------------------------------------------
    def run_until(self, total_steps: int, hooks: PretrainHooks | None = None) -> dict[str, Any]:
        hooks = hooks or PretrainHooks()
        cfg = self.cfg
        if self.step > 0:
            MetricsWriter.truncate_after(self.run, self.step)
        logs = self.run / "logs"
        if self.step > 0:  # resumed: the logs end where the checkpoint is (no repeated steps)
            cut_logs(logs, "pretrain", self.log_position)
        manifest = read_manifest(self.run)
        mcap = McapLog(
            next_log_path(logs, "pretrain"),
            manifest=manifest,
            config_yaml=(self.run / CONFIG).read_text(encoding="utf-8"),
        )
        self.mcap = mcap
        metrics = MetricsWriter(self.run)
        last_val: dict[str, float] = {}
        last_train: dict[str, float] = {}
        stopped = False
        t0, s0 = time.perf_counter(), self.step
        # wall-clock checkpoints beside the step interval: a lost machine loses at most
        # checkpoint_minutes of work (they write the same file a step checkpoint would)
        every_s = cfg.checkpoint_minutes * 60.0 if cfg.checkpoint_minutes > 0 else None
        last_ckpt = self.clock()
        try:
            while self.step < total_steps:
                self.train_step()
                # the first step gets a line too: the first metrics come seconds after the start
                # (log_every is minutes), at the same step in a fresh and a resumed run. Metrics
                # are read back from the device only here, once per line.
                logged = self.step % cfg.log_every == 0 or self.step == total_steps
                if logged or self.step == 1:
                    last_train = self.flush_train_metrics()
                    elapsed = time.perf_counter() - t0
                    timing = {
                        "time/updates_per_s": (self.step - s0)
                        * cfg.minibatches_per_step
                        / max(elapsed, 1e-9)
                    }
                    metrics.write({"step": self.step, "phase": "train", **last_train, **timing})
                    mcap.log(
                        "/pretrain/train",
                        _nest(last_train, self.step),
                        log_time_ns=self.step * LOG_NS_PER_STEP,
                    )
                if hooks.on_step:  # the progress display: the last metrics line's values
                    hooks.on_step(self.step, total_steps, last_train)
                if self.step % cfg.val_every == 0 or self.step == total_steps:
                    last_val, pred = self.validate()
                    metrics.write({"step": self.step, "phase": "val", **last_val})
                    self._log_validation(mcap, last_val, pred)
                    self._plot_curves()
                    if hooks.on_validation:
                        hooks.on_validation(self.step, last_val)
                if self.step % cfg.checkpoint_every == 0:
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
        summary = {
            "kind": "pretrain",
            "finished": not stopped and self.step >= total_steps,
            "stopped_early": stopped,
            "step": self.step,
            "total_steps": total_steps,
            "updates": self.learner.num_updates,
            "checkpoint": str(ckpt),
            "train": last_train,
            "val": last_val,
            "seconds": time.perf_counter() - t0,
            "ended_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write_json(self.run / SUMMARY_FILE, summary)
        return summary

    def _plot_curves(self) -> None:
        from skimo_cli.runlog.metrics import read_metrics
        from skimo_cli.runlog.plots import PRETRAIN_PANELS, metric_curves_png

        title = f"pre-training {self.preset.name} (seed {self.seed})"
        metric_curves_png(
            self.run / "plots" / "losses.png", read_metrics(self.run), PRETRAIN_PANELS, title=title
        )

    def _log_validation(
        self, mcap: McapLog, val: dict[str, float], pred: dict[str, torch.Tensor]
    ) -> None:
        t_ns = self.step * LOG_NS_PER_STEP
        mcap.log("/pretrain/val", _nest(val, self.step), log_time_ns=t_ns)
        k = min(self.cfg.log_windows, pred["real"].shape[0])
        if k == 0:
            return
        real = pred["real"][:k].cpu().numpy()
        imag = pred["imagined"][:k].cpu().numpy()
        full = self.val_batch["obs"][:k].cpu().numpy()
        for i in range(k):
            err = np.sqrt(((imag[i] - real[i]) ** 2).mean(-1))
            mcap.log(
                "/pretrain/open_loop",
                {"step": self.step, "window": i, "real": real[i], "imagined": imag[i], "rmse": err},
                log_time_ns=t_ns,
            )
        if self.walls is not None:
            strips = []
            for i in range(k):
                strips.append(
                    (f"real-{i}", [tuple(p) for p in full[i][:, :2]], (0.1, 0.3, 0.9, 1.0))
                )
                strips.append(
                    (f"imagined-{i}", [tuple(p) for p in imag[i][:, :2]], (1.0, 0.5, 0.0, 1.0))
                )
            mcap.scene("/pretrain/paths", line_strip_scene(strips, t_ns), log_time_ns=t_ns)
            from skimo_cli.runlog.plots import maze_real_vs_imagined_png

            pos = val.get("pred/pos_error_final", float("nan"))
            title = (
                f"step {self.step}: real (solid) vs open-loop skill dynamics (dashed)\n"
                f"{real.shape[1] - 1} skills, mean position error after the last: {pos:.2f}"
            )
            maze_real_vs_imagined_png(
                self.run / "plots" / "real_vs_imagined.png",
                [full[i][:, :2] for i in range(k)],
                [imag[i][:, :2] for i in range(k)],
                self.walls,
                title,
            )


def read_summary(run: Path) -> dict[str, Any] | None:
    path = Path(run) / SUMMARY_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        return None
