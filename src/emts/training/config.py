"""Configuration of a training run (EMTS and the MuZero-family baselines).

Defaults follow the paper where it gives a value (K=20 samples, 100 simulations, T=10,
N=3 experts, M=3 components) and the authors' public code elsewhere (REFERENCE §2: discount
0.9 per skill, td_steps 2, unroll 2, Adam 3e-4, batch 64, policy entropy weight 5e-3).
Each algorithm brings its preset and, on the driving scenarios, EMTS its working recipe
(:mod:`emts.training.algorithms`); the toy task its own (:mod:`emts.training.scenarios`).
"""

from __future__ import annotations

from dataclasses import dataclass

from emts.config import param, section
from emts.envs.config import EnvConfig
from emts.errors import UserError
from emts.networks.muzero import NetworkConfig
from emts.training.names import ALGOS, TRAIN_SCENARIOS
from emts.training.primitives import TARGET_THROTTLES
from emts.training.schedules import Schedule


@dataclass(frozen=True)
class PriorBoostSchedule(Schedule):
    """gamma of ``P_adj = gamma max_n pi_n + (1 - gamma) f`` at the root (paper: decays in training)."""

    kind: str = param("linear", "shape of the schedule", choices=("constant", "linear", "exponential", "step"))
    start: float = param(0.5, "gamma at env step 0", low=0.0, high=1.0)
    end: float = param(0.0, "gamma after decay_steps", low=0.0, high=1.0)
    decay_steps: int = param(500_000, "env steps to reach `end` (half of the paper's 1 M budget)", low=1)


@dataclass(frozen=True)
class ExpertMixSchedule(Schedule):
    """alpha of the root sampling mixture ``alpha mean_n pi_n + (1 - alpha) f``."""

    kind: str = param("linear", "shape of the schedule", choices=("constant", "linear", "exponential", "step"))
    start: float = param(0.5, "alpha at env step 0", low=0.0, high=1.0)
    end: float = param(0.1, "alpha after decay_steps (experts stay a fraction of the root samples)", low=0.0, high=1.0)
    decay_steps: int = param(500_000, "env steps to reach `end`", low=1)


@dataclass(frozen=True)
class TemperatureSchedule(Schedule):
    """Visit-count temperature of self-play acting (MuZero: 1 -> 0.5 -> 0.25)."""

    kind: str = param("exponential", "shape of the schedule", choices=("constant", "linear", "exponential", "step"))
    start: float = param(1.0, "temperature at env step 0", low=0.0, high=10.0)
    end: float = param(0.25, "temperature it decays to", low=0.0, high=10.0)
    half_life_steps: int = param(200_000, "env steps per halving of (temperature - end)", low=1)


@dataclass(frozen=True)
class SearchConfig:
    num_simulations: int = param(100, "simulations per decision (paper: 100)", low=1, high=10000)
    num_samples: int = param(20, "children K sampled per node (paper: 20; MuZero full expansion uses all 49)", low=1, high=4096)
    pb_c_init: float = param(1.25, "pUCT c1", low=0.0)
    pb_c_base: float = param(19652.0, "pUCT c2", low=1.0)
    dirichlet_alpha: float = param(0.3, "root Dirichlet noise concentration", low=1e-3, high=100.0)
    exploration_fraction: float = param(0.25, "root noise weight in self-play (0 = off; evaluation never adds noise)", low=0.0, high=1.0)
    normalization: str = param("tree", "Q normalisation in pUCT", choices=("tree", "node", "none"))
    unvisited_value: str = param("zero", "normalised Q of unvisited children", choices=("zero", "parent"))
    root_selection: str = param("puct", "root: puct (MuZero) or gumbel (Gumbel MuZero: sequential halving over the "
                                "max_considered best children by Gumbel + logits; the search picks the action, "
                                "self-play's Gumbel noise replaces temperature and Dirichlet noise)",
                                choices=("puct", "gumbel"))
    max_considered: int = param(16, "m: root children a Gumbel root considers (mctx: 16)", low=1, high=4096)
    simulations_start: int = param(0, "simulations per decision at env step 0, rising linearly to num_simulations "
                                   "over simulations_ramp_steps (self-play and evaluation; 0 = num_simulations "
                                   "throughout): a young model's look-ahead is trusted less", low=0, high=10000)
    simulations_ramp_steps: int = param(0, "env steps over which the simulations rise from simulations_start to "
                                        "num_simulations", low=0)
    value_scale: float = param(0.1, "Gumbel root: c_scale of sigma(q) = (50 + max N) * c_scale * rescaled Q, the "
                               "weight of the model's Q against the prior logits (mctx: 0.1)", low=0.0, high=10.0)
    value_scale_start: float = param(0.1, "Gumbel root: value_scale at env step 0, moving linearly to value_scale over "
                                     "value_scale_ramp_steps (self-play and evaluation): a young model's Q, which "
                                     "does not foresee crashes yet, is trusted less than the experts' prior",
                                     low=0.0, high=10.0)
    value_scale_ramp_steps: int = param(0, "env steps over which value_scale moves from value_scale_start to "
                                        "value_scale (0 = value_scale throughout)", low=0)

    def value_scale_at(self, env_steps: int) -> float:
        """The Gumbel root's value_scale at ``env_steps`` (the ramp from value_scale_start)."""
        if self.value_scale_ramp_steps <= 0:
            return float(self.value_scale)
        frac = min(max(int(env_steps), 0) / self.value_scale_ramp_steps, 1.0)
        return float(self.value_scale_start + (self.value_scale - self.value_scale_start) * frac)

    def simulations_at(self, env_steps: int) -> int:
        """Simulations per decision at ``env_steps`` (the ramp of ``simulations_start``)."""
        if self.simulations_start <= 0 or self.simulations_ramp_steps <= 0:
            return int(self.num_simulations)
        frac = min(max(int(env_steps), 0) / self.simulations_ramp_steps, 1.0)
        return max(1, int(round(self.simulations_start + (self.num_simulations - self.simulations_start) * frac)))


@dataclass(frozen=True)
class ExpertConfig:
    """Expert guidance (EMTS only): root sampling mixture, prior boost, posterior target."""

    source: str = param("auto", "auto: the shipped ExpertEnsemble if installed, else the stand-in; "
                        "default | stand-in | toy (the toy task's built-in experts)",
                        choices=("auto", "default", "stand-in", "toy"))
    encoders: tuple[str, ...] = param(None, "expert encoder checkpoints (.safetensors) for source auto/default "
                                      "(empty = the three shipped ones)", default_factory=tuple)
    alpha: ExpertMixSchedule = section(ExpertMixSchedule, "root sampling mixture weight alpha")
    gamma: PriorBoostSchedule = section(PriorBoostSchedule, "root prior boost gamma")
    prior_correction: str = param(
        "none",
        "root prior over the K samples: none = P_adj as is (paper eq. 4); sampled_muzero = P_adj * (1/K) / beta with "
        "beta the sampling mixture (Sampled MuZero's beta_hat/beta correction; it cancels most of the expert boost)",
        choices=("sampled_muzero", "none"))
    density_space: str = param(
        "pre_squash",
        "space of the densities in P_adj, beta and p_ME: pre_squash = of atanh(z) (peaks at the expert's latent); "
        "latent = on the box (a wide squashed density peaks at the box edges)",
        choices=("pre_squash", "latent"))
    expert_children: bool = param(False, "the first N root children are the N experts' latents themselves (the "
                                  "authors' code), the other K - N are drawn from beta: the draws around an expert's "
                                  "latent miss the skill its encoder drives alone")
    primitive_children: int = param(0, "the last M root children are straight speed profiles at the current speed "
                                    "(hard brake, hold, brake, accelerate, in that order; M <= 4): in the shipped "
                                    "skill space the experts and f never propose braking",
                                    low=0, high=4)
    primitive_throttles: tuple[float, ...] = param(None, "target mean throttle of each primitive child, in the order "
                                                   "they fill the last slots", default_factory=lambda: TARGET_THROTTLES)
    primitive_prior_share: float = param(0.0, "root prior mass the primitive children share equally (the others keep "
                                         "their P_adj, scaled to the rest); 0 = P_adj for them too, which is ~0: f and "
                                         "the experts put no density on braking, so pUCT never visits them", low=0.0, high=0.9)
    primitive_stop_speed: float = param(0.0, "below this ego speed [m/s] the braking primitive children (target "
                                        "throttle < 0) are left out: a stopped car cannot brake, so they are copies of "
                                        "'hold', and a search that keeps the best of several noisy Q estimates favours "
                                        "the skill with the most copies; 0 = keep them",
                                        low=0.0, high=30.0)
    normalize_prior_terms: bool = param(False, "normalise max_n pi_n and f over the K children before mixing with gamma "
                                        "(the paper mixes raw densities)")
    weights: tuple[float, ...] = param(None, "expert weights m_n of p_ME, and of the max over experts in P_adj (there "
                                       "scaled so the largest is 1); empty = uniform", default_factory=tuple)
    equal_peaks: bool = param(False, "in the max over experts of P_adj, divide each expert's density by its own peak "
                              "(its value at the expert's latent), so each intention gets the same boost times its "
                              "weight; else the expert with the narrowest spread leads the prior wherever it peaks "
                              "(pair with normalize_prior_terms: the divided terms are at most 1)")
    aux_loss_weight: float = param(0.0, "weight of MSE(tanh(component mean m), expert latent m) (authors' fork: 5.0; paper: none)", low=0.0)


@dataclass(frozen=True)
class SkillConfig:
    decoder: str = param("auto", "auto: the shipped skill decoder if installed, else the stand-in; default | stand-in",
                         choices=("auto", "default", "stand-in"))


@dataclass(frozen=True)
class TargetConfig:
    discount: float = param(0.9, "discount per decision (authors: 0.9 per 10-step skill); also the search's discount", low=0.0, high=1.0)
    td_steps: int = param(2, "n of the n-step bootstrapped value target, in decisions (authors: 2)", low=1, high=1000)
    unroll_steps: int = param(2, "J, dynamics unroll steps in the loss (authors: 2; MuZero: 5)", low=1, high=50)
    policy_target: str = param("posterior", "posterior: pi ∝ p_ME^(1/lambda) * w (paper eq. 7; needs experts); "
                               "visits: MuZero's N / sum N", choices=("posterior", "visits"))
    posterior_lambda: float = param(1.0, "temperature lambda of the posterior target", low=1e-3, high=1e3)
    posterior_visits: str = param("exp", "w(z|s) of the posterior: exp = exp(N) / sum exp(N) (paper eq. 8, literal); "
                                  "exp_normalized = softmax(N / sum N); linear = N / sum N",
                                  choices=("exp", "exp_normalized", "linear"))
    timeout_is_terminal: bool = param(True, "a timeout ends the episode in the value target (the time limit is part "
                                      "of the task and carries a penalty); false bootstraps through it")
    reanalyse_fraction: float = param(
        0.0, "share of each learner batch's first decisions searched again with the current network just before the "
        "update (MuZero Reanalyse): the fresh root children, visits, expert terms and root value replace the stored "
        "ones, so this and later batches train on them; 0 = off", low=0.0, high=1.0)


@dataclass(frozen=True)
class LearnerConfig:
    batch_size: int = param(64, "unrolls per update (authors: 64)", low=1, high=8192)
    lr: float = param(3e-4, "Adam learning rate (authors: 3e-4)", low=1e-7, high=1.0)
    weight_decay: float = param(1e-4, "L2 coefficient c of the loss (coupled, as Adam weight_decay)", low=0.0, high=1.0)
    grad_clip: float = param(10.0, "max global gradient norm (0 = no clipping)", low=0.0)
    value_weight: float = param(0.25, "value loss weight (MuZero Reanalyse / LightZero: 0.25)", low=0.0)
    reward_weight: float = param(1.0, "reward loss weight", low=0.0)
    policy_weight: float = param(1.0, "policy loss weight", low=0.0)
    entropy_weight: float = param(5e-3, "policy entropy bonus weight (authors: 5e-3)", low=0.0)
    entropy_samples: int = param(8, "samples per component for the mixture entropy estimate", low=1, high=256)
    consistency_weight: float = param(
        0.0, "weight of EfficientZero's self-supervised consistency loss: the dynamics' state after each unroll action "
        "against the representation of the observation then seen (negative cosine, no projection heads; "
        "EfficientZero: 2.0); 0 = off", low=0.0, high=100.0)
    dynamics_grad_scale: float = param(0.5, "gradient scale at each unroll step's hidden state (MuZero: 0.5)", low=0.0, high=1.0)
    replay_ratio: float = param(8.0, "unroll samples trained on per collected decision (updates = ratio * decisions / batch)", low=0.0, high=10000.0)
    min_replay_decisions: int = param(256, "decisions in replay before learning starts", low=1)
    max_updates_per_round: int = param(64, "most learner updates between two self-play rounds (keeps envs busy)", low=1)


@dataclass(frozen=True)
class ReplayConfig:
    capacity_decisions: int = param(100_000, "decisions kept (FIFO by whole trajectories); ~36 KB each on MetaDrive", low=16)


@dataclass(frozen=True)
class SelfPlayConfig:
    workers: int = param(4, "environment worker processes for self-play (MetaDrive: one engine each)", low=1, high=256)
    groups: int = param(2, "env groups pipelined: the search of one group overlaps the env steps of the others", low=1, high=8)
    worker_timeout_s: float = param(120.0, "a worker silent this long is killed and restarted", low=1.0)
    random_child_fraction: float = param(
        0.0, "probability that a self-play decision executes a uniformly drawn root child instead of one from the "
        "visit counts, so the model sees the consequences of the candidates the search does not pick (the stored "
        "visits and policy target stay the search's)", low=0.0, high=1.0)
    actors: int = param(1, "--backend process: self-play actor processes, each with its own `workers` envs, "
                        "network copy and search", low=1, high=64)
    weights_every_updates: int = param(10, "--backend process / ray: learner updates between two weight refreshes of "
                                       "the actors", low=1, high=100000)
    rounds_ahead: int = param(2, "--backend process / ray: rounds (one decision per env) an actor may be asked for "
                              "before the learner has taken the earlier ones; bounds how far actors run ahead", low=1,
                              high=64)


@dataclass(frozen=True)
class RayConfig:
    """``--backend ray``: self-play actors on a Ray cluster (docs/training.md)."""

    address: str = param("", "Ray cluster to join, HOST:PORT of `ray start --head` (empty = start a local Ray)")
    actors: int = param(2, "self-play Ray actors, each with `selfplay.workers` envs", low=1, high=4096)
    actor_cpus: float = param(1.0, "CPUs Ray reserves for each actor", low=0.0, high=256.0)


@dataclass(frozen=True)
class EvalConfig:
    every_env_steps: int = param(20_000, "evaluate every this many env steps (and at the start and the end)", low=1)
    episodes: int = param(10, "greedy episodes on held-out seeds per evaluation (the same seeds each time)", low=1)
    workers: int = param(2, "environment worker processes for evaluation", low=1, high=64)
    groups: int = param(1, "env groups pipelined in evaluation: the search of one group overlaps the env steps of "
                        "the others (1 = plan all, then step all)", low=1, high=8)
    at_start: bool = param(True, "evaluate the untrained agent too (the curve's first point)")


@dataclass(frozen=True)
class CheckpointConfig:
    every_env_steps: int = param(20_000, "checkpoint every this many env steps (also after each evaluation and at the end)", low=1)
    every_minutes: float = param(10.0, "and at least this often in wall-clock minutes", low=0.01)
    keep: int = param(2, "checkpoints kept on disk (the newest ones)", low=1, high=100)


@dataclass(frozen=True)
class ToyConfig:
    """The toy lane task (emts.training.toy): a point car must reach x = goal_m on a straight road."""

    goal_m: float = param(40.0, "route length in metres", low=5.0, high=1000.0)
    half_width_m: float = param(3.0, "road half width (|y| beyond it is out of road)", low=0.5, high=20.0)
    time_limit: int = param(100, "steps of 0.1 s before a timeout", low=10, high=100000)
    expert_noise: float = param(0.25, "latent noise added to the stand-in experts' good policy (per expert, scaled; "
                                "at 0.25 the untrained expert-guided search succeeds in about a third of the episodes)",
                                low=0.0, high=2.0)


@dataclass(frozen=True)
class ImitationConfig:
    """EfficientImitate (``--algo efficient-imitate``): expert demonstrations and its extra losses."""

    data: tuple[str, ...] = param(None, "expert dataset dirs of `emts experts collect` (e.g. runs/experts/data/EXPERT/"
                                  "SCENARIO); empty = all under runs/experts/data/*/<scenario>/; the toy task "
                                  "generates its own", default_factory=tuple)
    expert_fraction: float = param(0.5, "fraction of each batch drawn from the demonstrations", low=0.0, high=1.0)
    bc_weight: float = param(0.1, "behaviour-cloning loss weight (bc head, expert half)", low=0.0)
    gp_weight: float = param(10.0, "discriminator gradient penalty weight (expert inputs)", low=0.0)
    disc_weight: float = param(1.0, "discriminator BCE loss weight", low=0.0)
    bc_children: float = param(0.5, "fraction of the K children sampled from the bc head", low=0.0, high=1.0)
    toy_episodes: int = param(24, "demonstration episodes generated in memory on the toy task", low=1, high=10000)


@dataclass(frozen=True)
class LogConfig:
    tensorboard: bool = param(True, "write TensorBoard events to OUT/tb")
    progress: bool = param(True, "tqdm progress bar on stderr")
    every_decisions: int = param(200, "write a train.csv row every this many collected decisions", low=1)
    export_curve: str = param("", "after each evaluation also copy eval.csv and curve.png to PATH.csv / PATH.png "
                              "(e.g. docs/curves/emts_highway; empty = off)")


@dataclass(frozen=True)
class TrainConfig:
    algo: str = param("emts", "algorithm (action adapter)", choices=ALGOS)
    scenario: str = param("highway", "highway, roundabout, intersection, or toy (the built-in fast task)", choices=TRAIN_SCENARIOS)
    env_steps: int = param(1_000_000, "environment steps to train for (paper: 1 M)", low=1)
    seed: int = param(0, "run seed (network init, sampling, training seeds)", low=0)
    threads: int = param(1, "torch threads in the main process", low=1, high=64)
    conv_bf16: str = param("auto", "bfloat16 autocast for the representation's convolutions (learner and planner): auto "
                           "(on where the CPU runs bf16 natively: AMX or AVX-512 BF16, about 2x faster learner "
                           "updates), on, off (float32)", choices=("auto", "on", "off"))
    backend: str = param("process", "self-play beside the learner: process (actor processes on this machine), "
                         "ray (Ray actors, --ray.*), serial (one process, self-play and learning in turn)",
                         choices=("process", "ray", "serial"))
    env: EnvConfig = section(EnvConfig, "MetaDrive scenario (env.scenario is set from `scenario`)")
    toy: ToyConfig = section(ToyConfig, "the toy task")
    network: NetworkConfig = section(NetworkConfig, "MuZero network (action fields are set by the algorithm)")
    search: SearchConfig = section(SearchConfig, "tree search")
    experts: ExpertConfig = section(ExpertConfig, "expert guidance (EMTS)")
    skills: SkillConfig = section(SkillConfig, "skill decoder (EMTS)")
    temperature: TemperatureSchedule = section(TemperatureSchedule, "self-play action temperature")
    targets: TargetConfig = section(TargetConfig, "value / policy targets")
    learner: LearnerConfig = section(LearnerConfig, "optimisation")
    replay: ReplayConfig = section(ReplayConfig, "replay buffer")
    selfplay: SelfPlayConfig = section(SelfPlayConfig, "self-play workers")
    ray: RayConfig = section(RayConfig, "Ray cluster (--backend ray)")
    eval: EvalConfig = section(EvalConfig, "periodic evaluation")
    checkpoint: CheckpointConfig = section(CheckpointConfig, "checkpoints")
    log: LogConfig = section(LogConfig, "logging")
    imitation: ImitationConfig = section(ImitationConfig, "expert demonstrations (EfficientImitate)")

    def validate(self) -> None:
        if self.network.frame_stack != 1:
            raise UserError("config key 'network.frame_stack': training stacks no frames (the bird's-eye view already "
                            "holds the history channels); use 1")
        if self.experts.weights and any(w < 0 for w in self.experts.weights):
            raise UserError("config key 'experts.weights': weights must be non-negative")
        t = self.experts.primitive_throttles
        if not 1 <= len(t) <= 4 or any(not -1.0 <= x <= 1.0 for x in t):
            raise UserError(f"config key 'experts.primitive_throttles': {list(t)} must be 1-4 mean throttles in [-1, 1]")


# Options that lost and were removed, with the only value a run may have used them at: a run
# directory written before their removal still resumes and evaluates when it kept that value.
RETIRED_OPTIONS: dict[tuple[str, str], object] = {
    ("targets", "bootstrap"): "search",
    ("targets", "refresh_every_decisions"): None,  # any value: it only mattered with bootstrap=network
}


def without_retired_options(data: dict) -> dict:
    """A stored run config (``config.json``, a checkpoint's state) with the retired options dropped;
    UserError if the run used one of them at another value."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for (section, key), kept in RETIRED_OPTIONS.items():
        sec = out.get(section)
        if isinstance(sec, dict) and key in sec:
            value = sec.pop(key)
            if kept is not None and value != kept:
                raise UserError(f"this run was trained with {section}.{key} = {value!r}, an option that has been "
                                f"removed; continue it with the emts version that wrote it")
    return out

