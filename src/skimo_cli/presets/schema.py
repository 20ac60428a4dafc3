"""The preset schema: every hyperparameter of the paper's Table 2, with range checks.

Presets are validated once, at the edge (``skimo_cli.presets.loader``), and are immutable
afterwards (``frozen=True``); unknown keys are errors (``extra="forbid"``). Every field has a
description: it is the documentation (``docs/presets.md`` is generated from it).

Where the official code (clvrai/skimo + youngwoon/robot-learning@skimo) disagrees with Table 2
or Algorithms 1-3 of the appendix, the difference is a named field whose description names both
(algorithm.md §8). Defaults: a value Table 2 states stays Table 2's; a behaviour the appendix
states (an algorithm line) stays the appendix's; where the appendix leaves the meaning open or
the equation was never available (how the std schedule bounds sigma, the reward/value terms of
Eq. 6) the default is the official code's. The overlay ``presets/official.yaml`` switches every
difference to the official behaviour; ``presets/paper_literal.yaml`` restores our earlier
readings of the open places.
"""

from __future__ import annotations

from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

# "control": a small dense-reward Gymnasium control task (Pendulum-v1) for the flat methods' learning
# checks (issue 27); it has no offline data and no skills.
EnvKind = Literal["maze", "kitchen", "misaligned_kitchen", "calvin", "control"]


def _numeric(annotation: Any) -> bool:
    """True for int / float fields (also ``int | None``...), whose values must not be booleans."""
    if annotation in (int, float):
        return True
    args = get_args(annotation)
    return bool(args) and bool not in args and all(a in (int, float, type(None)) for a in args)


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic's lax mode reads `hidden_dim: true` as 1: a boolean is never a number here.
        name = info.field_name
        if (
            isinstance(value, bool)
            and name is not None
            and _numeric(cls.model_fields[name].annotation)
        ):
            raise ValueError(f"expected a number, not the boolean {value}")
        return value


class EnvConfig(_Frozen):
    """The environment of appendix C.3."""

    kind: EnvKind = Field(
        description="Which of the paper's four environments (appendix C.3), or 'control': a small "
        "dense-reward Gymnasium task (Pendulum-v1) on which the flat methods (TD-MPC) are checked."
    )
    gym_id: str = Field(description="Gymnasium id registered by `import skimo_cli.envs`.")
    dataset: str = Field(
        description="Name of the task-agnostic offline dataset under the data root "
        "(`skimo data fetch NAME`). Mis-aligned Kitchen shares Kitchen's data."
    )
    obs_dim: int = Field(
        gt=0, description="Observation dimension (C.3: Maze 4, Kitchen 30, CALVIN 21)."
    )
    action_dim: int = Field(
        gt=0, description="Primitive action dimension (Maze 2, Kitchen 9, CALVIN 7)."
    )
    episode_length: int = Field(
        gt=0,
        description="Maximum episode length in env steps (Maze 2000, Kitchen 280, CALVIN 360).",
    )
    tasks: tuple[str, ...] = Field(
        min_length=1,
        description="The downstream task: the goal for Maze, the ordered subtasks for Kitchen and CALVIN.",
    )
    reward: str = Field(description="How the downstream reward is given (C.3), in words.")
    state_normalization: bool = Field(
        description="Table 2 'State normalization': Maze normalises position/40 - 0.5 and "
        "velocity/10 before every encoder and as the reconstruction target (algorithm.md §6.4)."
    )
    goal: tuple[float, float] | None = Field(
        default=None,
        description="Maze only: the goal (x, y) in the original D4RL frame; the task is to come "
        "within 2.0 of it (appendix C.3: (18, 8), 34 cells from the start centre by the "
        "shortest 4-connected path). Must lie in a free cell. Overlays: `maze_near` (16, 24), "
        "12 cells; `maze_mid` (18, 18), 20 cells. One pre-training serves every goal. Null "
        "(other environments) = no goal position.",
    )
    start: tuple[float, float] | None = Field(
        default=None,
        description="Maze only: centre (x, y) of the start region (appendix C.3: (10, 24)); "
        "must lie in a free cell.",
    )
    start_range: float | None = Field(
        default=None,
        ge=0,
        description="Maze only: starts are drawn uniformly from start + U(-r, r)^2 (appendix "
        "C.3: r = 2), resampled while the ball centre is in a wall.",
    )
    reward_scale: float = Field(
        default=1.0,
        gt=0,
        description="Multiplier on the summed skill reward stored in the replay buffer "
        "(algorithm.md §5). 1 for every preset: our CALVIN adapter already gives 1 per subtask "
        "(the official env gives 100 and scales by 0.01).",
    )

    @field_validator("goal", "start")
    @classmethod
    def _free_cell(cls, pos: tuple[float, float] | None, info: ValidationInfo) -> Any:
        if pos is not None and info.data.get("kind") == "maze":
            from skimo_cli.envs.maze import in_wall

            if in_wall(pos):
                raise ValueError(
                    f"{list(pos)} lies in a wall cell of the maze (or outside it); pick a free "
                    "cell (docs/maze.md shows the layout)"
                )
        return pos

    @model_validator(mode="after")
    def _check(self) -> EnvConfig:
        maze_fields = ("goal", "start", "start_range")
        if self.kind != "maze":
            for key in maze_fields:
                if getattr(self, key) is not None:
                    raise ValueError(
                        f"env.{key}: only the Maze has a goal and start region "
                        f"(this is {self.kind}); remove it"
                    )
        elif self.goal is not None and self.start is not None:
            from skimo_cli.envs.maze import path_steps

            if path_steps(self.start, self.goal) is None:
                raise ValueError(
                    f"env.goal: {list(self.goal)} cannot be reached from env.start "
                    f"{list(self.start)} through free cells; pick another goal"
                )
        return self


class ModelConfig(_Frozen):
    """Network architecture (Table 2, 'Model architecture'; algorithm.md §1)."""

    num_layers: int = Field(
        default=5,
        ge=2,
        le=16,
        description="Table 2 '# Layers of O, p, pi_L, E, D, pi, R, Q': Linear layers per MLP.",
    )
    activation: Literal["elu", "relu", "silu", "tanh"] = Field(
        default="elu", description="Table 2 'Activation function'."
    )
    hidden_dim: int = Field(
        gt=0, description="Table 2 'Hidden dimension' (Maze/Kitchen 128, CALVIN 256)."
    )
    state_embed_dim: int = Field(
        gt=0, description="Table 2 'State embedding dimension' d_h (Maze 128, Kitchen/CALVIN 256)."
    )
    skill_dim: int = Field(default=10, gt=0, description="Table 2 'Skill dimension' of z.")
    skill_horizon: int = Field(
        default=10, ge=1, le=100, description="Table 2 'Skill horizon (H)': env steps per skill."
    )
    low_level: Literal["skills", "primitive"] = Field(
        default="skills",
        description="What the high-level action z is. 'skills' (SkiMo, SPiRL, the hybrids): a "
        "latent skill decoded for H env steps by the pre-trained low-level policy. 'primitive' "
        "(the flat methods of Fig. 4, TD-MPC; algorithm.md §10: 'no skills, no prior, no offline "
        "data; primitive actions (equivalent to H = 1, no pre-training)'): z is the env action "
        "itself, in [-1, 1] (needs skill_horizon 1 and skill_dim = env.action_dim); there is "
        "nothing to pre-train and downstream RL starts from freshly initialised networks.",
    )
    skill_decoder: Literal["closed_loop", "open_loop"] = Field(
        default="closed_loop",
        description="How a skill becomes actions. 'closed_loop' (SkiMo; SkiLD's 'improved SPiRL', "
        "which the SkiMo authors ran as SPiRL, docs/analysis/spirl_reference.md): pi^L(a | E^L(s), "
        "z) at every step, with a skill encoder that sees the states. 'open_loop' (SPiRL's original, "
        "Pertsch et al. 2020): an LSTM decodes the H actions from z alone and the skill encoder "
        "reads the actions only (its state inputs are zeros).",
    )
    dynamics: Literal["skill", "single_step"] = Field(
        default="skill",
        description="What one call of the dynamics network D predicts. 'skill' (SkiMo): the "
        "latent state one whole skill (H env steps) ahead, h_{t+1} = D(h_t, z_t). 'single_step' "
        "(Table 1 'SkiMo w/ single-step dynamics', the in-codebase stand-in for DADS/LSP, "
        "algorithm.md §10): one primitive step ahead, h_{k+1} = D(h_k, z); a skill step is H "
        "calls with the same z, pre-training applies the consistency loss against "
        "E^-(s_{k+1}) at every primitive step (weight rho^t / H for each of the H steps of skill "
        "t), and planning and value rollouts make H*N calls of D. R and Q stay skill-level. "
        "Official code (`single_step=true`): consistency weighted rho^k over primitive steps, "
        "every primitive state reconstructed, the skill reward as a sum of H per-step "
        "predictions.",
    )
    skill_encoder: Literal["mlp", "lstm"] = Field(
        description="Table 2 'Skill encoder (q)': a 5-layer MLP over the H flattened actions and "
        "the first state's embedding (Maze) or an LSTM over (action, embedding) pairs (Kitchen, CALVIN)."
    )
    skill_encoder_hidden_dim: int = Field(
        default=128,
        gt=0,
        description="Table 2 'Skill encoder hidden dimension' (LSTM units / MLP width).",
    )
    state_encoder_layers: int = Field(
        default=5,
        ge=1,
        le=16,
        description="Linear layers of the state encoders E and E^L. Paper (Table 2): 5. "
        "Official code: 2 (ob->hidden, ELU, hidden->embedding).",
    )
    obs_decoder_layers: int = Field(
        default=5,
        ge=1,
        le=16,
        description="Linear layers of the observation decoder O. Paper (Table 2): 5. Official code: 3.",
    )
    low_level_encoder: Literal["separate", "shared"] = Field(
        default="separate",
        description="State encoder of the low-level policy and skill encoder. 'separate': its own "
        "E^L (official code, algorithm.md §1.2). 'shared': E_psi, as Algorithm 3 line 11 writes "
        "pi_L(E_psi(s), z). Default 'separate', the architecture the pre-training gradient routing "
        "of the paper's Eq. 5 is specified for.",
    )
    mean_bound: float = Field(
        default=5.0,
        gt=0,
        description="Pre-tanh Gaussian means are bounded as b*tanh(m/b) (algorithm.md §1.1).",
    )
    log_std_min: float = Field(
        default=-10.0, description="Lower clamp of the Gaussian heads' log-std."
    )
    log_std_max: float = Field(
        default=2.0, description="Upper clamp of the Gaussian heads' log-std."
    )
    kl_samples: int = Field(
        default=100,
        ge=1,
        le=10000,
        description="Reparameterised samples of the Monte-Carlo KL between TanhNormals (algorithm.md §1.1).",
    )
    max_divergence: float = Field(
        default=100.0, gt=0, description="Each Monte-Carlo KL is clipped to +-this value."
    )

    @model_validator(mode="after")
    def _check(self) -> ModelConfig:
        if self.log_std_min >= self.log_std_max:
            raise ValueError(
                f"log_std_min ({self.log_std_min}) must be below log_std_max ({self.log_std_max})"
            )
        return self


class PretrainConfig(_Frozen):
    """Skill and skill-dynamics pre-training (Table 2 'Pre-training'; Algorithm 1; Eq. 5)."""

    batch_size: int = Field(default=512, gt=0, description="Table 2 'Pre-training batch size'.")
    minibatches_per_step: int = Field(
        default=5,
        gt=0,
        description="Table 2 '# Training mini-batches per update': gradient updates per pre-training step.",
    )
    steps: int = Field(
        default=200_000,
        gt=0,
        description="Pre-training steps (each of `minibatches_per_step` updates). Official: 200,000 "
        "(1M gradient updates); not in Table 2.",
    )
    num_skills: int = Field(
        gt=0,
        description="N skills per training window: windows of N*H+1 steps (algorithm.md §2.1). "
        "Defaults to the planning horizon of Table 2 (Maze 10, Kitchen 3, CALVIN 1). Official "
        "code: equals its planning horizon, 10 for Kitchen.",
    )
    lr: float = Field(
        default=1e-3,
        gt=0,
        description="Table 2 'Model-Actor joint learning rate' lambda_[theta,psi].",
    )
    separate_lr: float = Field(
        default=1e-3,
        gt=0,
        description="Learning rate of each of the three optimisers when joint_training is false (algorithm.md §2.4).",
    )
    encoder_kl_coef: float = Field(
        default=1e-4, ge=0, description="Table 2 'Encoder KL regularization (beta)'."
    )
    recon_coef: float = Field(
        default=1.0, ge=0, description="Table 2 'Reconstruction loss coefficient (lambda_O)'."
    )
    consistency_coef: float = Field(
        default=2.0, ge=0, description="Table 2 'Consistency loss coefficient (lambda_L)'."
    )
    bc_coef: float = Field(
        default=2.0, ge=0, description="Table 2 'Low-level actor loss coefficient (lambda_BC)'."
    )
    rho: float = Field(default=0.5, gt=0, le=1, description="Table 2 'Planning discount (rho)'.")
    prior_coef: float = Field(
        default=1.0, ge=0, description="Table 2 'Skill prior loss coefficient (lambda_SP)'."
    )
    joint_training: bool = Field(
        default=True,
        description="Jointly train skills and skill dynamics with one optimiser, the consistency "
        "loss shaping the skills (SkiMo). false: 'SkiMo w/o joint training' (Table 1): skills "
        "enter the dynamics detached, three optimisers (algorithm.md §2.4).",
    )
    grad_clip: float = Field(
        default=100.0, gt=0, description="Global grad-norm clip (official code; not in Table 2)."
    )
    adam_eps: float = Field(
        default=1e-7, gt=0, description="Adam epsilon (official code; not in Table 2)."
    )
    target_update_freq: int = Field(
        default=2, gt=0, description="Target network update every this many updates."
    )
    target_tau: float = Field(
        default=0.01,
        gt=0,
        le=1,
        description="Target update tau: target <- (1-tau) target + tau online.",
    )
    val_fraction: float = Field(
        default=0.01,
        ge=0,
        lt=0.5,
        description="Last fraction of trajectories (file order, not shuffled) held out for validation (algorithm.md §6.2).",
    )
    log_every: int = Field(
        default=100, gt=0, description="Pre-training steps between metrics.jsonl lines."
    )
    val_every: int = Field(
        default=500, gt=0, description="Pre-training steps between validation passes."
    )
    checkpoint_every: int = Field(
        default=5000, gt=0, description="Pre-training steps between checkpoints."
    )
    checkpoint_minutes: float = Field(
        default=10.0,
        ge=0,
        description="Also write a checkpoint whenever this many minutes of wall-clock time have "
        "passed since the last one (0: by steps only). A machine lost (kill -9, a reclaimed VM) "
        "loses at most this much work; learning is unchanged (skimo's choice, not in the paper "
        "or the official code, which saves by steps only).",
    )
    log_windows: int = Field(
        default=4,
        ge=0,
        description="Validation windows whose real vs imagined states are logged to MCAP.",
    )


class RLConfig(_Frozen):
    """Downstream RL (Table 2 'Downstream RL'; Algorithm 3; Eqs. 6-7)."""

    model_lr: float = Field(default=1e-3, gt=0, description="Table 2 'Model learning rate'.")
    actor_lr: float = Field(default=1e-3, gt=0, description="Table 2 'Actor learning rate'.")
    planning_horizon: int = Field(
        gt=0,
        le=100,
        description="Table 2 'Planning horizon (N)' in skills (Maze 10, Kitchen 3, CALVIN 1). Official Kitchen: 10.",
    )
    batch_size: int = Field(
        gt=0, description="Table 2 'Batch size' (Maze 128, Kitchen/CALVIN 256)."
    )
    minibatches_per_update: int = Field(
        default=10, gt=0, description="Table 2 '# Training mini-batches per update'."
    )
    alpha: float = Field(
        ge=0,
        description="Table 2 'Prior divergence coefficient (alpha)': initial (Maze) or fixed value.",
    )
    alpha_lr: float = Field(
        ge=0, description="Table 2 'Alpha learning rate'; 0 keeps alpha fixed (Kitchen, CALVIN)."
    )
    target_divergence: float | None = Field(
        default=None,
        gt=0,
        description="Table 2 'Target divergence' for alpha auto-tuning (Maze 3; N/A elsewhere).",
    )
    warmup_steps: int = Field(
        ge=0, description="Table 2 '# Warm up step': env steps with prior skills before updates."
    )
    env_steps_per_update: int = Field(
        default=500, gt=0, description="Table 2 '# Environment step per update'."
    )
    buffer_size: int = Field(
        default=1_000_000,
        gt=0,
        description="Table 2 'Replay buffer size' in high-level transitions. Official: counted in episodes.",
    )
    target_update_freq: int = Field(
        default=2, gt=0, description="Table 2 'Target update frequency'."
    )
    target_tau: float = Field(default=0.01, gt=0, le=1, description="Table 2 'Target update tau'.")
    gamma: float = Field(default=0.99, gt=0, le=1, description="Table 2 'Discount factor (gamma)'.")
    rho: float = Field(
        default=0.5,
        gt=0,
        le=1,
        description="Table 2 'Planning discount (rho)' in the model/actor losses.",
    )
    consistency_coef: float = Field(
        default=2.0, ge=0, description="Consistency coefficient lambda_L of Eq. 6."
    )
    reward_coef: float = Field(
        default=0.5, ge=0, description="Table 2 'Reward loss coefficient (lambda_R)'."
    )
    value_coef: float = Field(
        default=0.1, ge=0, description="Table 2 'Value loss coefficient (lambda_Q)'."
    )
    reward_value_terms: Literal["paper", "official"] = Field(
        default="official",
        description="Eq. 6 reward/value terms. The typeset Eq. 6 was never available to us "
        "(algorithm.md §0), so the default follows the official code: 'official' adds an "
        "unweighted term on each encoded ground-truth state to the rho-weighted rollout terms "
        "and multiplies the reward weight by a hard-coded 0.5 (effective 0.25) (algorithm.md "
        "§3.2, §8 #7-8). 'paper' (overlay `paper_literal`): our reconstruction from Table 2's "
        "names, the rho-weighted rollout terms only with lambda_R, lambda_Q; with windows "
        "clipped at the episode end a terminal success then sits at position N-1 and is "
        "weighted rho^(N-1) only.",
    )
    actor_objective: Literal["imagined", "h0", "latent_rollout"] = Field(
        default="imagined",
        description="Eq. 7 actor objective. 'imagined': Q on imagined latent rollouts "
        "h_{t+1} = D(h_t, pi(h_t)) (paper). 'h0': the official code's quirk, N one-step terms at the "
        "first encoded state (algorithm.md §3.3, §8 #14). 'latent_rollout': TD-MPC's actor "
        "(rolf tdmpc_agent.py; the flat TD-MPC and SPiRL+TD-MPC): Q on the detached latents of "
        "the model's rollout under the stored actions, N+1 terms, no gradient through D.",
    )
    prior_reg_critic: bool = Field(
        default=False,
        description="Subtract alpha*KL(pi||prior) from the TD bootstrap. Off in SkiMo; on for SkiMo+SAC (algorithm.md §3.2).",
    )
    grad_clip: float | None = Field(
        default=None,
        gt=0,
        description="Grad-norm clip of the RL optimisers; null: pretrain.grad_clip (SkiMo's code "
        "uses one value for both). TD-MPC and SPiRL+TD-MPC: 10 (their configs' grad_clip).",
    )
    algorithm: Literal["skimo", "dreamer"] = Field(
        default="skimo",
        description="The downstream learner. 'skimo': the TD-MPC-style latent model, critic and "
        "actor of Eqs. 6-7 (SkiMo, its ablations, SPiRL, TD-MPC, SPiRL+TD-MPC). 'dreamer': an "
        "RSSM world model with a lambda-return actor-critic on imagined rollouts (Dreamer, "
        "SPiRL+Dreamer; algorithm.md §10; settings in the `dreamer` section).",
    )
    world_model_init: Literal["pretrained", "scratch"] = Field(
        default="pretrained",
        description="Where downstream RL's E_psi, D, R, Q (and their target) start. 'pretrained' "
        "(SkiMo, algorithm.md §3.1). 'scratch': freshly initialised, learned online only (the "
        "hybrid SPiRL+TD-MPC, algorithm.md §10: 'a TD-MPC model trained from scratch during RL "
        "in the skill space'; and the flat TD-MPC).",
    )
    policy_init: Literal["prior", "scratch"] = Field(
        default="prior",
        description="Where pi_phi starts: 'prior' = a copy of the pre-trained skill prior "
        "(SkiMo, SPiRL, algorithm.md §3.1); 'scratch' = freshly initialised (SPiRL+TD-MPC: 'the "
        "policy is not initialised from the prior', algorithm.md §10; TD-MPC).",
    )
    use_prior: bool = Field(
        default=True,
        description="Regularise pi_phi towards the frozen skill prior (the alpha KL term of Eq. 7). "
        "False for methods without a prior (TD-MPC): the actor loss is the Q term only and no "
        "KL is computed (needs prior_reg_critic false and no alpha tuning).",
    )
    policy_std: float | None = Field(
        default=None,
        gt=0,
        description="Null: pi_phi's own learned std (SkiMo's Gaussian head). A number: pi_phi = "
        "TanhNormal(mean, this fixed std), TD-MPC's actor as the official code builds it "
        "(rolf ActionDecoder called with min_std 0.05; also SPiRL+TD-MPC's).",
    )
    td_done_mask: bool = Field(
        default=True,
        description="Mask the TD bootstrap with (1 - done) (SkiMo, algorithm.md §3.2). The official "
        "TD-MPC and SPiRL+TD-MPC agents bootstrap through every transition (no done mask, "
        "algorithm.md §10): false for those methods.",
    )
    warmup_policy: Literal["policy", "prior", "uniform"] = Field(
        default="policy",
        description="Actions during warm-up: 'policy' = samples of pi_phi (= the prior at the "
        "start: SkiMo's warm-up skills are prior samples, algorithm.md §5); 'prior' = samples of "
        "the frozen pre-trained prior p(z | s) (SPiRL+TD-MPC, whose pi_phi starts from scratch: "
        "the official prior_act); 'uniform' = uniform random in [-1, 1] (the official TD-MPC "
        "rollout samples the action space in warm-up).",
    )
    freeze_model: bool = Field(
        default=False, description="Freeze E and D during downstream RL (appendix A.3 ablation)."
    )
    use_cem: bool = Field(
        default=True, description="Plan with CEM (false: 'SkiMo w/o CEM', act with the policy)."
    )
    sac: bool = Field(
        default=False,
        description="Table 1 'SkiMo + SAC' (algorithm.md §10; the official README runs it with "
        "`use_cem=false n_skill=1 prior_reg_critic=true sac=true`): model-free RL in skill space "
        "from the same pre-training. Acts with the policy (needs use_cem: false); the twin Q "
        "takes the (normalised) observation and the skill instead of E_psi's latent and is "
        "trained from a fresh initialisation; the actor reads E_psi(s) and the actor optimiser "
        "also trains E_psi; no consistency or reward loss (D and R are unused and frozen). "
        "Learns from one-skill transitions: needs planning_horizon: 1. SkiMo+SAC also sets "
        "prior_reg_critic: true (-alpha KL(pi || prior) in the TD target).",
    )
    sac_critic_hidden_dim: int | None = Field(
        default=None,
        gt=0,
        description="Width of the observation critic of rl.sac (SkiMo+SAC, SPiRL); null: "
        "model.hidden_dim (SkiMo+SAC, as the official code builds it). SPiRL's own critic: 256 "
        "(SkiMo's spirl_agent.py, Maze and Kitchen).",
    )
    sac_critic_layers: int | None = Field(
        default=None,
        ge=2,
        description="Layers of the observation critic of rl.sac; null: model.num_layers. SPiRL's: "
        "2 (Maze), 5 (Kitchen) (SkiMo's spirl_agent.py maze_configs / kitchen_configs).",
    )
    warmup_update_burst: bool = Field(
        default=True,
        description="At the first update after warm-up, do warmup_steps*minibatches/env_steps_per_update "
        "extra mini-batches (Maze: 1,000), the updates the warm-up skipped. The appendix does not "
        "say: Algorithm 3 updates after every skill and has no warm-up, Table 2 gives the warm-up "
        "and the update rate only. Official code (and TD-MPC): yes (algorithm.md §5, §8 #22), "
        "so the default since issue 17; paper_literal: false (no make-up updates, our earlier "
        "reading).",
    )
    refit_obs_decoder: bool = Field(
        default=True,
        description="Logs only: keep the observation decoder O fitted to the fine-tuned encoder, one "
        "Adam step per update on the Gaussian NLL of O(sg(E_psi(s))) for the batch's states (its own "
        "optimiser; nothing else sees O, so learning and acting are unchanged bit for bit). Without "
        "it O stays the pre-trained one while E_psi moves, and the imagined states decoded for "
        "the MCAP logs drift off (Maze: 63 cells off at 10k steps after warm-up). Neither the paper "
        "nor the official code refits O (official: false).",
    )
    total_steps: int = Field(
        default=2_000_000, gt=0, description="Downstream env steps (appendix C.1: 2M)."
    )
    eval_every: int = Field(
        default=5000, gt=0, description="Env steps between evaluation episodes."
    )
    eval_episodes: int = Field(
        default=1,
        gt=0,
        description="Episodes per periodic evaluation (official: 1). Each evaluation resets with "
        "new seeds (run seed + 10,000 + k * eval_episodes + i for the k-th, from 0), as the "
        "official eval env resets on without a seed; `skimo eval` lists each episode's reset_seed.",
    )
    checkpoint_every: int = Field(
        default=50_000,
        gt=0,
        description="Env steps between checkpoints (written at the next episode end, with the replay buffer).",
    )
    checkpoint_minutes: float = Field(
        default=10.0,
        ge=0,
        description="Also write a checkpoint at the first episode end after this many minutes of "
        "wall-clock time since the last one (0: by env steps only); only the newest of these is "
        "kept. Learning is unchanged (skimo's choice, not in the paper or the official code).",
    )
    plan_log_every: int = Field(
        default=10_000,
        gt=0,
        description="Env steps between MCAP records of the planner's view (elite skill sequences, their predicted returns, decoded imagined states).",
    )
    log_env_steps: bool = Field(
        default=True,
        description="Log every real env step (state, action, reward, skill, done) to MCAP.",
    )
    log_rotate_steps: int = Field(
        default=250_000,
        gt=0,
        description="Env steps per MCAP file before the next file is started.",
    )

    @model_validator(mode="after")
    def _check(self) -> RLConfig:
        if self.alpha_lr > 0 and self.target_divergence is None:
            raise ValueError("alpha_lr > 0 needs target_divergence (auto-tuning targets it)")
        # SkiMo + SAC (algorithm.md §10): acts with the policy, one-skill TD transitions.
        if self.sac and self.use_cem:
            raise ValueError(
                "sac=true needs use_cem=false (SkiMo+SAC acts with its policy, algorithm.md §10): "
                "set rl.use_cem=false"
            )
        if self.sac and self.planning_horizon != 1:
            raise ValueError(
                f"sac=true needs planning_horizon=1 (got {self.planning_horizon}): SkiMo+SAC "
                "learns from one-skill transitions (README: n_skill=1); set rl.planning_horizon=1"
            )
        return self


class CEMConfig(_Frozen):
    """CEM planning in skill space (Table 2 'CEM'; Algorithm 2; algorithm.md §4)."""

    iterations: int = Field(default=6, gt=0, description="Table 2 'CEM iteration (N_CEM)'.")
    num_samples: int = Field(
        default=512,
        ge=0,
        description="Table 2 '# Sampled trajectories (N_sampled)'. 0 (an experiment, no source "
        "states it): plan over the N_pi policy trajectories only, which keeps every candidate "
        "inside the task policy's support (one refit, the elites drawn from those).",
    )
    num_policy_trajs: int = Field(
        default=25, ge=0, description="Table 2 '# Policy trajectories (N_pi)'."
    )
    num_elites: int = Field(default=64, gt=0, description="Table 2 '# Elites (k)'.")
    momentum: float = Field(
        default=0.1, ge=0, lt=1, description="Table 2 'CEM momentum': weight on the old mean."
    )
    temperature: float = Field(default=0.5, gt=0, description="Table 2 'CEM temperature'.")
    max_std: float = Field(
        default=0.5, gt=0, description="Table 2 'Maximum std' (start of the std schedule)."
    )
    min_std: float = Field(
        default=0.01, gt=0, description="Table 2 'Minimum std' (end of the std schedule)."
    )
    std_decay_steps: int = Field(
        gt=0,
        description="Table 2 'Std decay step' (Maze 100,000, Kitchen/CALVIN 25,000). Official Maze: 1,000,000.",
    )
    horizon_decay_steps: int = Field(
        gt=0,
        description="Table 2 'Horizon decay step': planning length grows 1 -> N over this many env "
        "steps (Maze 100,000, Kitchen/CALVIN 25,000). Official Maze: 1,000,000.",
    )
    std_schedule: Literal["upper_bound", "lower_bound"] = Field(
        default="lower_bound",
        description="How the std schedule (max_std -> min_std over std_decay_steps) bounds "
        "sigma. The appendix names the values ('Maximum std', 'Minimum std') but not how they "
        "bound sigma, so the default follows the official code (and TD-MPC, where the "
        "schedule comes from): 'lower_bound', sigma in [schedule, std_clamp_max] (algorithm.md "
        "§8 #11). 'upper_bound' (overlay `paper_literal`, our earlier reading of 'Maximum "
        "std'): sigma in [min_std, schedule], which is min_std (0.01) for good once the "
        "schedule has decayed, so CEM stops exploring.",
    )
    std_clamp_max: float = Field(
        default=2.0,
        gt=0,
        description="Upper clamp of sigma with std_schedule 'lower_bound' (official: 2).",
    )
    init_std: float = Field(
        default=1.0,
        gt=0,
        description="Initial sigma^0. Paper (Algorithm 2 line 1): 1. Official code: 2.",
    )
    warm_start: bool = Field(
        default=False,
        description="Start mu from the previous plan shifted by one skill. Paper (Algorithm 2 "
        "line 1): no, mu^0 = 0. Official code: yes.",
    )
    action_selection: Literal["gaussian", "elite"] = Field(
        default="gaussian",
        description="Final skill. 'gaussian' (Algorithm 2 line 8): z ~ N(mu, sigma^2). 'elite' "
        "(official code): first skill of one elite drawn by its softmax weight, plus sigma noise in training.",
    )
    eval_selection: Literal["elite", "mean"] = Field(
        default="elite",
        description="Final skill in evaluation (no exploration noise). The appendix is silent: "
        "Algorithm 2 is the training-time planner. 'elite' (official code, the default): the "
        "first skill of one elite drawn by its softmax weight, without noise. 'mean': the plan "
        "mean mu_0 (our earlier reading, which no source states; paper_literal).",
    )
    clamp: float = Field(
        default=0.999,
        gt=0,
        le=1,
        description="Sampled skills are clamped to +-this (skills live in (-1, 1)).",
    )

    @model_validator(mode="after")
    def _check(self) -> CEMConfig:
        total = self.num_samples + self.num_policy_trajs
        if total == 0:
            raise ValueError("num_samples + num_policy_trajs must be > 0 (nothing to plan over)")
        if self.num_elites > total:
            raise ValueError(
                f"num_elites ({self.num_elites}) must be <= num_samples + num_policy_trajs ({total})"
            )
        if self.min_std > self.max_std:
            raise ValueError(f"min_std ({self.min_std}) must be <= max_std ({self.max_std})")
        if self.std_schedule == "lower_bound" and self.std_clamp_max < self.max_std:
            raise ValueError(
                f"std_clamp_max ({self.std_clamp_max}) must be >= max_std ({self.max_std})"
            )
        return self


class DreamerConfig(_Frozen):
    """Dreamer's world model and actor-critic (``rl.algorithm: dreamer``; algorithm.md §10, the
    rolf Dreamer agent the SkiMo authors ran: SkiMo's config/algo/spirl_dreamer.yaml, rolf's
    config/algo/dreamer.yaml). Read only by the Dreamer methods."""

    deter_dim: int = Field(default=200, gt=0, description="RSSM deterministic state (§10: 200).")
    stoch_dim: int = Field(default=30, gt=0, description="RSSM stochastic state (§10: 30).")
    units: int = Field(
        default=400, gt=0, description="Width of the reward, actor and critic MLPs (num_units 400)."
    )
    embed_dim: int = Field(
        default=256, gt=0, description="Observation embedding (encoder embed_dim 256)."
    )
    encoder_hidden: int = Field(
        default=256,
        gt=0,
        description="Width of the encoder and decoder MLPs (hidden_dims [256, 256]).",
    )
    free_nats: float = Field(
        default=3.0, ge=0, description="KL floor of the model loss (free_nats 3)."
    )
    kl_scale: float = Field(default=1.0, ge=0, description="Weight of the KL term (kl_scale 1).")
    lambda_: float = Field(
        default=0.95,
        ge=0,
        le=1,
        description="lambda of the lambda-returns (§10: 0.95; gae_lambda).",
    )
    imagine_horizon: int = Field(
        default=15,
        gt=1,
        description="Imagined steps per start state (Dreamer 15; SPiRL+Dreamer 5 skills, §10).",
    )
    sequence_length: int = Field(
        default=50,
        ge=2,
        description="Observations per training window (batch_length 50; SPiRL+Dreamer meta_batch_length 15).",
    )
    model_lr: float = Field(default=6e-4, gt=0, description="World-model learning rate (6e-4).")
    actor_lr: float = Field(default=8e-5, gt=0, description="Actor learning rate (8e-5).")
    critic_lr: float = Field(default=8e-5, gt=0, description="Critic learning rate (8e-5).")
    expl_noise: float = Field(
        default=0.3,
        ge=0,
        description="Std of the Gaussian noise added to training actions (additive_gaussian 0.3).",
    )


class EvalConfig(_Frozen):
    """`skimo eval` defaults."""

    episodes: int = Field(default=10, gt=0, description="Evaluation episodes.")
    render_size: int = Field(
        default=256, ge=16, le=2048, description="Offscreen frame width and height in pixels."
    )
    video_fps: int = Field(
        default=30, gt=0, le=240, description="Frames per second of evaluation videos."
    )


class Preset(_Frozen):
    """A fully resolved preset: one column of Table 2 plus the environment facts of C.3."""

    name: str = Field(description="Preset name (the base preset file).")
    description: str = Field(default="", description="One line on what the preset is for.")
    overlays: tuple[str, ...] = Field(
        default=(), description="Overlays applied on top of the base, in order."
    )
    seed: int = Field(
        default=0, ge=0, description="Random seed (every command's --seed overrides it)."
    )
    env: EnvConfig
    model: ModelConfig
    pretrain: PretrainConfig
    rl: RLConfig
    cem: CEMConfig
    eval: EvalConfig = Field(default_factory=EvalConfig)
    dreamer: DreamerConfig = Field(default_factory=DreamerConfig)

    @model_validator(mode="after")
    def _check(self) -> Preset:
        if self.rl.env_steps_per_update < self.model.skill_horizon:
            raise ValueError(
                f"rl.env_steps_per_update ({self.rl.env_steps_per_update}) must be >= "
                f"model.skill_horizon ({self.model.skill_horizon})"
            )
        if self.env.kind == "maze" and not (self.env.obs_dim == 4 and self.env.action_dim == 2):
            raise ValueError("env: Maze observations are 4-D and actions 2-D")
        m, rl = self.model, self.rl
        if m.low_level == "primitive":
            problems = []
            if m.skill_horizon != 1:
                problems.append(f"model.skill_horizon must be 1 (got {m.skill_horizon})")
            if m.skill_dim != self.env.action_dim:
                problems.append(
                    f"model.skill_dim must equal env.action_dim {self.env.action_dim} (got {m.skill_dim})"
                )
            if rl.world_model_init != "scratch" or rl.policy_init != "scratch":
                problems.append("rl.world_model_init and rl.policy_init must be 'scratch'")
            if rl.use_prior:
                problems.append("rl.use_prior must be false (there is no skill prior)")
            if rl.warmup_policy == "prior":
                problems.append("rl.warmup_policy 'prior' needs a skill prior")
            if rl.sac:
                problems.append("rl.sac needs skills (SkiMo+SAC / SPiRL)")
            if problems:
                raise ValueError(
                    "model.low_level 'primitive' (a flat method, no skills): " + "; ".join(problems)
                )
        elif self.env.kind == "control":
            raise ValueError(
                "env.kind 'control' has no offline data or skills: use a flat method "
                "(model.low_level: primitive, e.g. --preset tdmpc)"
            )
        if rl.algorithm == "dreamer" and (rl.use_cem or rl.sac):
            raise ValueError(
                "rl.algorithm 'dreamer' acts with its actor: set rl.use_cem: false, rl.sac: false"
            )
        if not rl.use_prior:
            if rl.prior_reg_critic:
                raise ValueError("rl.prior_reg_critic needs rl.use_prior (it is the prior's KL)")
            if rl.alpha_lr > 0 and rl.target_divergence is not None:
                raise ValueError(
                    "rl.use_prior false: alpha tuning reads the prior KL; set rl.alpha_lr: 0 or "
                    "rl.target_divergence: null"
                )
        return self

    @property
    def window_length(self) -> int:
        """Steps in one pre-training window: N*H + 1 (algorithm.md §2.1)."""
        return self.pretrain.num_skills * self.model.skill_horizon + 1
