"""Train DQN / Double DQN (or TD3) on a pushing task, with or without the RTG dataset (paper §4.3, Table 2).

    python recipes/train.py --task gathering --algo ddqn --method rtg --seed 0

``--method rtg``: every batch is exactly half online, half RTG data (each side prioritized), and
half the episode resets start from RTG states; ``vanilla``: online data only; ``iher``: online
data learning from the implicit-HER reward (success still measured with the true reward);
``random``: like ``rtg`` with as many random-policy transitions in place of the RTG data;
``scripted``: like ``rtg`` with ``--dataset-transitions`` push-home demonstrations from p(s0) (30 %
random actions) in place of the RTG data, an ablation that asks what data reaching the start states buys;
``rtg_dr``: ``rtg`` with domain-randomised initial states (train and evaluation, paper App. D);
``rcg`` and ``backplay``: start-state curricula (Brownian starts from the goal; an RTG chain);
``bc`` and ``cql``: offline on the RTG data, with the gradient steps an online run of
``--interactions`` would take and no env interaction. The RTG dataset is loaded from
``--dataset`` (default ``data/<task>``) or generated there first.
``--algo td3`` trains on the continuous push (x, y, Δx, Δy) with ``rtg``, ``vanilla``, ``iher`` or
``random``; its RTG dataset (default ``data/<task>-continuous``) expands each node into sampled
pushes (paper §5.3; ``recipes/generate.py --action-mode continuous``).
``--simulator box2d`` interacts with, and evaluates in, the pybox2d twin of the task while the RTG data
(offline side, reset pool) stays this simulator's: the paper's sim-to-sim experiment (§5.3, Fig. 6);
``--simulator box2d-viscous``, the twin with this simulator's viscous table friction, asks how much of
the gap is that model.
Evaluation every ``--eval-interval`` interactions runs the greedy policy from a fixed seeded set
of ``--eval-episodes`` initial states. Logs go to ``<--out>/<task>/<method>-<algo>/seed<k>/``
(``<method>`` alone for ``bc`` and ``cql``; ``-<simulator>`` appended for a Box2D twin, and
``-<tag>`` for ``--tag``, which keeps variants such as datasets of other search settings apart):
``run.json`` (the options, written first: a folder of another run is refused before anything in
it is touched; and each start's budget, time, machine and code commit), ``metrics.csv`` and ``metrics.jsonl`` (the source of truth, one row per evaluation),
a checkpoint after every evaluation (the run resumes from it when started again with the same
options; killed at any moment, a resumed run gives the uninterrupted run's metrics) and, with
``--wandb``, an offline W&B run. ``--precision auto`` trains in bfloat16 only where the CPU has
native bf16 units (:func:`rtg.machine.choose_precision`); the log says which and why.
``--preset`` picks the learner of DQN / Double DQN and TD3: ``best`` (the default), the learner the
results support (log Q with the object network of width 32, ``results/README.md``; for TD3 log-Q
critics with the object actor and critic of width 64 at TD3's learning rate 3e-4), or ``paper``,
Table 2's (the MLP [512, 512, 128], the TD loss, learning rate 5e-5); ``--value-transform``,
``--network``, ``--hidden`` and ``--lr`` override it one by one. Every other default is the paper's value where it gives one.
``--overlap`` steps the envs on a thread of their own while the learner takes its gradient steps
(two cores at work instead of one after the other; those steps then sample the replay without the
env step in flight, :func:`env_thread`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import json
import time
import typing
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numba
import torch
from tensordict import TensorDict
from tqdm import tqdm

import rtg
from rtg.algos import (ARCHITECTURES, CHAIN_ACTION_KEY, LOSS_FUNCTIONS, METHODS, RETURN_BOUND_KEY, TABLE2_GAMMA,
                       VALUE_TRANSFORMS, StartCurriculum, backplay_stages, chain_actions, demonstrations, evaluate,
                       iher_rewards, make_bc, make_cql, make_dqn, make_td3, random_transitions, rcg_stages,
                       scripted_transitions)
from rtg.data import MixedReplayBuffer, prioritized_buffer
from rtg.envs import PushEnv
from rtg.envs.dynamics import DYNAMICS_BACKENDS
from rtg.files import atomic_write_text, exclusive_lock
from rtg.machine import PRECISION_CHOICES, choose_precision, code_version, machine_info, torch_threads
from rtg.search import generate_dataset, load_dataset, pushes_to_goal, read_metadata, return_lower_bound
from rtg.search.dataset import is_complete
from rtg.search.figures import chain
from rtg.sim.work_sharing import SharedChunks, share_with

DOMAIN_RANDOMIZATION = {"gathering": 0.5, "sorting": 1.0, "artmanip": 0.5}  # App. D, object shifts in U(±δ)²
# what the run.json of runs made before None meant "the task's default" hold for it
LEGACY_DEFAULTS = {"gamma": -1.0, "domain_randomization": -1.0, "dataset": ""}
ALGOS = ("dqn", "ddqn", "td3")
PAPER_LEARNER = {"value_transform": "none", "network": "mlp", "hidden": "512,512,128", "lr": 5e-5}  # Table 2
# the learner of each --preset, per algorithm (log Q needs Double DQN or TD3's twin critics; TD3: the object
# actor and critic); BC and CQL have the paper's MLP
PRESETS = {
    "best": {"ddqn": {"value_transform": "log", "network": "objects", "hidden": "32", "lr": 5e-5},
             "dqn": {"value_transform": "none", "network": "objects", "hidden": "32", "lr": 5e-5},
             # (TD3's own learning rate, Fujimoto et al.: at Table 2's 5e-5 its critic had fitted the RTG
             # data's terminal pushes to Q 0.24 of 1 after 6k steps; chain targets and TD3+BC where the RTG
             # chains are the offline data: results/README.md, Figure 7)
             "td3": {"value_transform": "log", "network": "objects", "hidden": "64", "lr": 3e-4,
                     "chain_targets": True, "bc_weight": 2.5}},
    "paper": {"ddqn": PAPER_LEARNER, "dqn": PAPER_LEARNER, "td3": PAPER_LEARNER},
}
ON_CHAINS = {"chain_targets": False, "bc_weight": 0.0}  # what every run but those on the RTG chains (Method.chains) has


@dataclass(frozen=True)
class Method:
    """What a ``--method`` takes from the recipe: its offline data, where that data goes, how it starts episodes."""

    data: str = ""  # offline data: "rtg" (the RTG dataset), "random" (as many random-policy transitions),
    # "demonstrations" (the RTG chains into the goal), "scripted" (push-home demonstrations from p(s0)), "" none
    replay: bool = False  # sample offline_fraction of each batch from the offline data
    reset_pool: bool = False  # start reset_fraction of the episodes from the offline data's states
    interacts: bool = True  # False: offline only, the gradient steps of an online run and no interaction
    curriculum: str = ""  # "rcg" | "backplay": a start-state curriculum
    continuous: bool = False  # TD3 runs it too (the others need discrete pushes)

    @property
    def reads_dataset(self) -> bool:
        """Whether it reads (or generates) the RTG dataset: its data, its size or its chains."""
        return self.data in ("rtg", "random", "demonstrations") or self.curriculum == "backplay"

    @property
    def chains(self) -> bool:
        """Whether its offline rows are the RTG dataset itself, whose rows chain to the goal."""
        return self.data == "rtg" and self.replay and self.interacts


METHOD = {
    "rtg": Method(data="rtg", replay=True, reset_pool=True, continuous=True),
    "vanilla": Method(continuous=True),
    "iher": Method(continuous=True),  # (the implicit-HER reward: see the loop)
    "random": Method(data="random", replay=True, reset_pool=True, continuous=True),
    "rtg_dr": Method(data="rtg", replay=True, reset_pool=True),  # (domain-randomised starts: see the env)
    "rcg": Method(curriculum="rcg"),
    "backplay": Method(curriculum="backplay"),
    "bc": Method(data="demonstrations", replay=True, interacts=False),
    "cql": Method(data="rtg", replay=True, interacts=False),
    "scripted": Method(data="scripted", replay=True, reset_pool=True),
}
assert tuple(METHOD) == METHODS  # one entry per method of rtg.algos


def methods_where(quality: str) -> str:
    """The methods whose :class:`Method` has ``quality`` set, for error messages (``"rtg / vanilla / ..."``)."""
    return " / ".join(m for m, plan in METHOD.items() if getattr(plan, quality))
PHASES = ("policy", "env", "extend", "sample", "grad", "priority", "eval", "checkpoint")  # timed, in order
# what the losses read from a replayed row (the states stay out: 72 floats a row that only the reset
# pool, taken from the dataset itself, and the implicit-HER reward, taken before storing, need)
REPLAY_KEYS = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
               ("next", "terminated")]


@dataclass
class Config:
    task: str = "gathering"
    algo: str = "ddqn"  # "dqn" | "ddqn" | "td3"
    method: str = "rtg"  # see rtg.algos.METHODS
    seed: int = 0
    interactions: int = 350_000  # Table 2 (400k for ArtManip)
    num_envs: int = 32  # (not in the paper) envs stepped at once; 4x fewer calls than 8 for the same interactions
    simulator: str = "native"  # the env's physics (rtg.envs.DYNAMICS_BACKENDS); the RTG data stays native
    gamma: float | None = None  # None: Table 2's value for the task
    lr: float | None = None  # None: the preset's (Table 2's 5e-5; 3e-4 for the best TD3)
    batch_size: int = 512
    buffer_size: int = 1_500_000
    train_frequency: int = 4  # env interactions per gradient step
    learning_starts: int = 1_000
    eps_init: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.1  # of the interactions
    target_update_interval: int = 2_500  # gradient steps (10k interactions)
    loss: str = "l2"  # "l2" | "smooth_l1" (DQN / DDQN TD loss)
    max_grad_norm: float = 0.0  # > 0: clip the gradient norm (DQN / DDQN)
    preset: str = "best"  # the learner: "best" | "paper" (PRESETS; --value-transform, --network, --hidden, --lr override it)
    value_transform: str | None = None  # "none" | "log": DDQN (rtg.algos.LogValueDQNLoss) or TD3's critics learn log Q; None: the preset's
    floor_pushes: int = 0  # log Q: values below gamma^floor_pushes are not told apart (0: the horizon)
    return_bound: bool = False  # RTG rows learn toward at least the return of their replayed chain (log Q only)
    chain_targets: bool | None = None  # TD3, log Q: RTG rows back up from the better of the chain's next push and the actor's; None: the preset's
    priority_alpha: float = 0.6  # PER exponent of both replay sides (0: uniform sampling)
    priority_beta: float = 0.4  # PER importance-weight exponent
    offline_fraction: float = 0.5
    reset_fraction: float = 0.5
    offline_until: int = 0  # >0: the offline data (its share of each batch, its reset pool) for the first N interactions only
    domain_randomization: float | None = None  # rtg_dr; None: App. D's value for the task
    terminate_outside: bool = False  # end an episode when an object leaves the workspace (not in the paper)
    curriculum_threshold: float = 0.5  # rcg / backplay: success rate that advances a stage
    curriculum_window: int = 100  # rcg / backplay: finished episodes that rate is taken over
    dataset: str | None = None  # None: data/<task> (data/<task>-continuous for td3)
    dataset_transitions: int = 49_144  # generated when the dataset is missing (scripted: always)
    eval_interval: int = 25_000
    eval_episodes: int = 100
    eval_seed: int = 12_345
    hidden: str | None = None  # comma-separated layer widths; None: the preset's
    network: str | None = None  # "mlp" (the paper's) | "objects" (one head shared by all objects; TD3: the object actor and critic); None: the preset's
    layer_norm: bool = False  # DQN / DDQN: LayerNorm after every hidden layer (RLPD's critic; not in the paper)
    precision: str = "auto"  # DQN / DDQN: "auto" | "float32" | "bfloat16" (hidden layers in bf16, output layer f32)
    bc_weight: float | None = None  # TD3: > 0 adds TD3+BC's cloning term on the offline rows (2.5 in Fujimoto & Gu; not in the paper); None: the preset's
    out: str = "results"
    tag: str = ""  # appended to the run's folder name (letters, digits, '.', '_', '-')
    stop_after: int = 0  # >0: stop at the first checkpoint past this many interactions (rerun to resume)
    overlap: bool = False  # step the envs on a second core during the gradient steps (which then lag one env step)
    wandb: bool = False

    def __post_init__(self):
        """Take the learner options left at None from the preset (the paper's MLP for BC and CQL)."""
        if self.preset not in PRESETS:
            raise ValueError(f"--preset must be one of {tuple(PRESETS)}, got {self.preset!r}")
        plain = self.method in METHOD and not METHOD[self.method].interacts
        learner = PAPER_LEARNER if plain else PRESETS[self.preset].get(self.algo, PAPER_LEARNER)
        chains = self.method in METHOD and METHOD[self.method].chains
        for name, value in (ON_CHAINS | learner).items():
            if getattr(self, name) is None:
                setattr(self, name, value if chains or name not in ON_CHAINS else ON_CHAINS[name])


def parse(argv: list[str] | None = None) -> Config:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Config):
        kind = f.type if isinstance(f.type, type) else eval(f.type)  # noqa: S307 (field annotations only)
        kind = next(k for k in typing.get_args(kind) if k is not type(None)) if typing.get_args(kind) else kind
        if kind is bool:  # (a preset's switch, None by default, can be turned off: --no-<name>)
            parser.add_argument(f"--{f.name.replace('_', '-')}", default=f.default,
                                action=argparse.BooleanOptionalAction if f.default is None else "store_true")
        else:
            parser.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default, help="(default: %(default)s)")
    try:
        cfg = Config(**vars(parser.parse_args(argv)))
        validate(cfg)
    except ValueError as error:
        parser.error(str(error))
    return cfg


def validate(cfg: Config) -> None:
    """Raise a ValueError naming the first option out of range (before any data is loaded or written)."""
    flag = lambda name: f"--{name.replace('_', '-')}"  # noqa: E731
    choices = [("task", rtg.TASKS), ("algo", ALGOS), ("method", METHODS), ("simulator", DYNAMICS_BACKENDS),
               ("loss", LOSS_FUNCTIONS), ("value_transform", VALUE_TRANSFORMS), ("network", ARCHITECTURES),
               ("precision", PRECISION_CHOICES)]
    for name, allowed in choices:
        if getattr(cfg, name) not in allowed:
            raise ValueError(f"{flag(name)} must be one of {allowed}, got {getattr(cfg, name)!r}")
    at_least = {"seed": 0, "interactions": 1, "num_envs": 1, "batch_size": 1, "buffer_size": 1, "train_frequency": 1,
                "learning_starts": 0, "target_update_interval": 1, "floor_pushes": 0, "curriculum_window": 1,
                "dataset_transitions": 1, "eval_interval": 1, "eval_episodes": 1, "eval_seed": 0, "stop_after": 0,
                "offline_until": 0}
    for name, low in at_least.items():
        if getattr(cfg, name) < low:
            raise ValueError(f"{flag(name)} must be an integer >= {low}, got {getattr(cfg, name)!r}")
    unit = ("eps_init", "eps_end", "eps_fraction", "offline_fraction", "reset_fraction", "curriculum_threshold",
            "priority_beta")
    for name in unit:
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ValueError(f"{flag(name)} must be in [0, 1], got {getattr(cfg, name)!r}")
    if not (cfg.lr > 0 and cfg.priority_alpha >= 0 and cfg.max_grad_norm >= 0 and cfg.bc_weight >= 0):
        raise ValueError("--lr must be > 0, and --priority-alpha, --max-grad-norm and --bc-weight >= 0")
    if not (cfg.gamma is None or 0.0 < cfg.gamma <= 1.0):
        raise ValueError(f"--gamma must be in (0, 1] (left out: Table 2's value of the task), got {cfg.gamma!r}")
    if not (cfg.domain_randomization is None or cfg.domain_randomization >= 0.0):
        raise ValueError("--domain-randomization must be >= 0 (left out: App. D's value of the task), "
                         f"got {cfg.domain_randomization!r}")
    if cfg.overlap and not METHOD[cfg.method].interacts:
        raise ValueError(f"--overlap steps the envs beside the gradient steps; --method {cfg.method} steps none")
    if not all(c.isalnum() or c in "._-" for c in cfg.tag):
        raise ValueError(f"--tag may hold only letters, digits, '.', '_' and '-' (it names the run's folder), "
                         f"got {cfg.tag!r}")
    hidden = cfg.hidden.split(",")
    if not all(h.strip().isdigit() and int(h) > 0 for h in hidden):
        raise ValueError(f"--hidden must be comma-separated layer widths > 0, e.g. 512,512,128, got {cfg.hidden!r}")
    method = METHOD[cfg.method]
    if cfg.algo == "td3" and not method.continuous:
        raise ValueError(f"--algo td3 runs --method {methods_where('continuous')}; "
                         f"{cfg.method!r} needs discrete pushes")
    if (cfg.layer_norm or cfg.precision == "bfloat16") and (cfg.algo == "td3" or not method.interacts):
        raise ValueError("--layer-norm and --precision bfloat16 shape the DQN / DDQN Q network; "
                         "not for --algo td3 or --method bc / cql")
    if cfg.network != "mlp" and not method.interacts:
        raise ValueError("--network shapes the DQN / DDQN Q network and TD3's actor and critic; not for --method bc / cql")
    if cfg.bc_weight and not (cfg.algo == "td3" and method.replay):
        raise ValueError(f"--bc-weight needs --algo td3 and a method with offline data ({methods_where('replay')})")
    if cfg.return_bound and not (cfg.value_transform == "log" and method.chains):
        raise ValueError(f"--return-bound needs --value-transform log and --method {methods_where('chains')} "
                         "(the RTG chains)")
    if cfg.chain_targets and not (cfg.algo == "td3" and cfg.value_transform == "log" and method.chains):
        raise ValueError(f"--chain-targets needs --algo td3, --value-transform log and --method "
                         f"{methods_where('chains')} (the RTG chains)")
    if cfg.offline_until and not (method.interacts and (method.replay or method.reset_pool)):
        raise ValueError(f"--offline-until ends the offline data of an online run; --method {cfg.method} "
                         f"{'has none' if method.interacts else 'learns from it alone'}")
    if cfg.interactions < cfg.num_envs:
        raise ValueError(f"--interactions ({cfg.interactions}) must be >= --num-envs ({cfg.num_envs})")
    if cfg.interactions <= cfg.learning_starts:
        raise ValueError(f"--interactions ({cfg.interactions}) must exceed --learning-starts ({cfg.learning_starts}): "
                         "no gradient step would be taken and nothing evaluated")


def dataset_path(options: dict) -> str:
    """A run's RTG dataset: ``--dataset``, or by default ``data/<task>`` (``data/<task>-continuous`` for TD3)."""
    return options.get("dataset") or f"data/{options['task']}" + "-continuous" * (options["algo"] == "td3")


def differing_options(saved: dict, cfg: Config) -> list[str]:
    """The options in which a saved run's config differs from ``cfg`` (options added since take their
    defaults). What does not change what is learned may differ: where the run stops (``stop_after``),
    where its folder is (``out`` and ``tag``: a run moved elsewhere resumes), whether it reports to wandb,
    and the preset (the learner options it fills in are compared themselves)."""
    saved = {k: None if k in LEGACY_DEFAULTS and v == LEGACY_DEFAULTS[k] else v for k, v in saved.items()}
    saved = dataclasses.asdict(Config()) | saved
    now = dataclasses.asdict(cfg)
    reads = METHOD[cfg.method].reads_dataset  # (the default dataset, named or not, is one; a method without any none)
    saved["dataset"], now["dataset"] = (dataset_path(saved), dataset_path(now)) if reads else (None, None)
    return [f"--{k.replace('_', '-')} {saved[k]!r} (now {v!r})" for k, v in now.items()
            if k not in ("stop_after", "out", "tag", "wandb", "preset") and saved.get(k) != v]


def run_name(method: str, algo: str, simulator: str = "native", tag: str = "") -> str:
    """The folder of a run: ``<method>-<algo>``, or the method alone for the offline ones (no algorithm choice),
    then ``-box2d`` for a run in the Box2D twin and ``-<tag>`` for a tagged one."""
    name = method if not METHOD[method].interacts else f"{method}-{algo}"
    return "-".join([name] + [simulator] * (simulator != "native") + [tag] * bool(tag))


def train(cfg: Config) -> Path:
    validate(cfg)
    run = Path(cfg.out) / cfg.task / run_name(cfg.method, cfg.algo, cfg.simulator, cfg.tag) / f"seed{cfg.seed}"
    with exclusive_lock(run, "a training run"):
        _train(cfg, run, METHOD[cfg.method])
    return run


def _claim(run: Path, cfg: Config) -> tuple[str, str]:
    """Check that ``run`` is empty or holds this run, record its options in ``run.json``, and
    return the precision it trains in (chosen once, kept on resume) and why."""
    info, ckpt_path = run / "run.json", run / "checkpoint.pt"
    if info.exists():
        saved = json.loads(info.read_text())
    elif ckpt_path.exists():  # (runs from before run.json)
        ckpt = torch.load(ckpt_path, weights_only=False)
        precision = ckpt.get("precision", ckpt["config"].get("precision", "float32"))
        saved = {"config": ckpt["config"], "precision": precision, "precision_reason": "as the checkpoint was trained"}
    else:
        saved = None
    if saved is not None:
        differ = differing_options(saved["config"], cfg)
        if differ:
            raise SystemExit(f"{run} holds a run with other options ({'; '.join(differ)}); use another --out")
        return saved["precision"], saved["precision_reason"] + " (kept from the run's start)"
    if cfg.algo == "td3" or not METHOD[cfg.method].interacts:
        precision, reason = "float32", "the only precision of this learner"
    else:
        precision, reason = choose_precision(cfg.precision)
    atomic_write_text(info, json.dumps({"config": dataclasses.asdict(cfg), "precision": precision,
                                        "precision_reason": reason, "machine": machine_info()}, indent=1))
    return precision, reason


def _record_session(run: Path, budget: int) -> None:
    """Append this start of the run to ``run.json``'s ``sessions``: the budget it starts from, when, on which
    machine and code (``rtg.machine.code_version``), so a run resumed elsewhere says where each part trained."""
    info = run / "run.json"
    saved = json.loads(info.read_text())
    session = {"from_budget": budget, "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
               "machine": machine_info(), "code": code_version()}
    atomic_write_text(info, json.dumps(saved | {"sessions": [*saved.get("sessions", []), session]}, indent=1))


def _train(cfg: Config, run: Path, method: Method) -> None:
    precision, reason = _claim(run, cfg)
    tqdm.write(f"{run}: training in {precision} ({reason})")
    torch.manual_seed(cfg.seed)
    gamma = TABLE2_GAMMA[cfg.task] if cfg.gamma is None else cfg.gamma
    mode = "continuous" if cfg.algo == "td3" else "discrete"
    env_options = {"terminate_outside": cfg.terminate_outside, "backend": cfg.simulator}
    if cfg.method == "rtg_dr":
        env_options["domain_randomization"] = (DOMAIN_RANDOMIZATION[cfg.task] if cfg.domain_randomization is None
                                          else cfg.domain_randomization)
    env = rtg.make_env(cfg.task, num_envs=cfg.num_envs, seed=cfg.seed, action_mode=mode, **env_options)
    eval_env = rtg.make_env(cfg.task, num_envs=cfg.eval_episodes, seed=cfg.eval_seed, action_mode=mode, **env_options)
    eval_states = eval_env.task.sample_initial_states(cfg.eval_episodes, torch.Generator().manual_seed(cfg.eval_seed))

    # ---- replay: online PER, plus the RTG dataset as the offline PER side and the reset pool
    per = {"alpha": cfg.priority_alpha, "beta": cfg.priority_beta}
    online = prioritized_buffer(min(cfg.buffer_size, cfg.interactions), seed=cfg.seed, **per)
    offline_fraction = 0.0
    offline = prioritized_buffer(1, seed=cfg.seed + 1, **per)  # never sampled at offline fraction 0
    dataset_id = None
    if method.data == "scripted":
        data = scripted_transitions(cfg.task, cfg.dataset_transitions, seed=cfg.seed)
        dataset_id = {"scripted": cfg.dataset_transitions}
    if method.reads_dataset:
        path = Path(dataset_path(dataclasses.asdict(cfg)))
        if not (path / "metadata.json").exists():
            generate_dataset(path, cfg.task, cfg.dataset_transitions, seed=cfg.seed, action_mode=mode)
        elif not is_complete(meta := read_metadata(path, cfg.task, mode)):  # an interrupted generation: finish it
            tqdm.write(f"{path}: the dataset's generation was interrupted; finishing it first")
            generate_dataset(path, transitions=meta["target_transitions"], **meta["config"])
        data = load_dataset(path, cfg.task, mode)
        meta = read_metadata(path, cfg.task)
        dataset_id = {k: meta[k] for k in ("config", "transitions", "rtg_version")}
        if method.data == "random":  # the same amount of random-exploration data
            data = random_transitions(cfg.task, data.batch_size[0], seed=cfg.seed, action_mode=mode)
        elif method.data == "demonstrations":
            data = demonstrations(data)
    replay_keys = REPLAY_KEYS + [RETURN_BOUND_KEY] * cfg.return_bound + [CHAIN_ACTION_KEY] * cfg.chain_targets
    if cfg.return_bound:
        data[RETURN_BOUND_KEY] = return_lower_bound(chain_pushes(path, env, data), gamma)
    if cfg.chain_targets:
        data[CHAIN_ACTION_KEY] = chain_actions(data)
    if method.replay:
        offline = prioritized_buffer(data.batch_size[0], data=data.select(*replay_keys), seed=cfg.seed + 1, **per)
        offline_fraction = cfg.offline_fraction if method.interacts else 1.0
    if method.reset_pool:
        env.set_reset_pool(data["state"], cfg.reset_fraction)
    curriculum = None
    if method.curriculum:
        stages = rcg_stages(env, seed=cfg.seed) if method.curriculum == "rcg" else backplay_stages(chain(data))
        curriculum = StartCurriculum(env, stages, cfg.curriculum_threshold, cfg.curriculum_window)
    rb = MixedReplayBuffer(online, offline, offline_fraction, batch_size=cfg.batch_size)

    hidden = [int(h) for h in cfg.hidden.split(",")]
    if cfg.algo == "td3":
        agent = make_td3(env, gamma, cfg.lr, num_cells=hidden, bc_weight=cfg.bc_weight, architecture=cfg.network,
                         value_transform=cfg.value_transform, floor_pushes=cfg.floor_pushes,
                         chain_targets=cfg.chain_targets)
    elif cfg.method == "bc":
        agent = make_bc(env, cfg.lr, num_cells=hidden)
    elif cfg.method == "cql":
        agent = make_cql(env, gamma, cfg.lr, num_cells=hidden, target_update_interval=cfg.target_update_interval)
    else:
        agent = make_dqn(env, gamma, cfg.lr, double=cfg.algo == "ddqn", num_cells=hidden, eps_init=cfg.eps_init,
                         eps_end=cfg.eps_end, eps_steps=int(cfg.eps_fraction * cfg.interactions),
                         target_update_interval=cfg.target_update_interval, loss_function=cfg.loss,
                         max_grad_norm=cfg.max_grad_norm, value_transform=cfg.value_transform,
                         floor_pushes=cfg.floor_pushes, layer_norm=cfg.layer_norm,
                         architecture=cfg.network, precision=precision)

    # ---- resume
    ckpt_path = run / "checkpoint.pt"
    # budget: loop progress in interactions; equal to the env interactions, except that the offline
    # methods take the same gradient steps without interacting
    budget, interactions, grad_steps, owed = 0, 0, 0, 0.0  # owed: gradient steps due
    next_eval, timing = cfg.eval_interval, dict.fromkeys(PHASES, 0.0)
    td = env.reset()
    if ckpt_path.exists():
        ckpt = torch.load(ckpt_path, weights_only=False)
        if ckpt.get("dataset") != dataset_id:
            raise SystemExit(f"{ckpt_path} was trained on another dataset ({ckpt.get('dataset')}), not {dataset_id}; "
                             "use another --out")
        agent.load_state_dict(ckpt["agent"])
        rb.online.load_state_dict(ckpt["online"])
        if offline_fraction:
            rb.offline.load_state_dict(ckpt["offline"])
        env.rng.set_state(ckpt["env_rng"])
        torch.set_rng_state(ckpt["torch_rng"])
        td = _continued_episodes(env, ckpt["td"], fresh=td)
        if curriculum is not None:
            curriculum.load_state_dict(ckpt["curriculum"])
        budget, interactions, grad_steps, next_eval = (ckpt[k] for k in ("budget", "interactions", "grad_steps",
                                                                         "next_eval"))
        timing |= {k: v for k, v in ckpt["timing"].items() if k in PHASES}
        owed = ckpt.get("owed", 0.0)
    _record_session(run, budget)
    logger = MetricsLog(run, resume_at=budget)
    wandb_run = _wandb(cfg, run) if cfg.wandb else None

    bar = tqdm(total=cfg.interactions, initial=budget, unit="it", dynamic_ncols=True, mininterval=2.0)
    losses: list[float] = []
    lap = Laps(timing)

    def store(out: TensorDict) -> int:
        """Add one env step's transitions to the online replay (and to the curriculum's record); how many."""
        if cfg.method == "iher":  # (the implicit-HER reward, of the next state)
            out = iher_rewards(env, out.select(*REPLAY_KEYS, ("next", "state")))
        stored = out.select(*REPLAY_KEYS)
        if cfg.return_bound:  # (no return known for the agent's own rows)
            stored[RETURN_BOUND_KEY] = torch.zeros(cfg.num_envs)
        if cfg.chain_targets:  # (nor a chain)
            stored[CHAIN_ACTION_KEY] = torch.full_like(stored["action"], float("nan"))
        rb.extend(stored)
        agent.exploration.step(cfg.num_envs)
        if curriculum is not None:
            curriculum.record(out["next", "done"][:, 0], out["next", "reward"][:, 0] > 0)
        return cfg.num_envs

    with env_thread(cfg.overlap) as stepper:
        while budget < cfg.interactions:
            if cfg.offline_until and budget >= cfg.offline_until and rb.offline_fraction:  # (on resuming, too)
                rb.offline_fraction = 0.0
                env.set_reset_pool(None)
            lap.start()
            stepping = None
            if method.interacts:
                with torch.no_grad():
                    td = agent.policy(td)
                lap("policy")
                if stepper is not None:
                    stepping = stepper.submit(env.step_and_maybe_reset, td)
                else:
                    out, td = env.step_and_maybe_reset(td)
                    lap("env")
                    interactions += store(out)
                    lap("extend")
            budget += cfg.num_envs
            bar.update(cfg.num_envs)
            if budget >= cfg.learning_starts:
                owed += cfg.num_envs / cfg.train_frequency
                lap.start()
                while owed >= 1:
                    owed -= 1
                    batch = rb.sample()
                    lap("sample")
                    losses.append(agent.update(batch))
                    lap("grad")
                    if "td_error" in batch.keys():  # (BC writes none: its sampling stays uniform)
                        rb.update_tensordict_priority(batch)
                    lap("priority")
                    grad_steps += 1
            if stepping is not None:
                lap.start()
                out, td = stepper.result(stepping)
                lap("env")  # (the env step beyond the gradient steps, which the main thread helps with)
                interactions += store(out)
                lap("extend")
            if budget < cfg.learning_starts:
                continue
            if budget >= next_eval or budget >= cfg.interactions:
                next_eval += cfg.eval_interval
                scores = evaluate(eval_env, agent.greedy, eval_states)
                lap("eval")
                row = {"budget": budget, "interactions": interactions, "grad_steps": grad_steps, **scores,
                       "loss": sum(losses) / max(len(losses), 1), **{f"time_{k}_s": v for k, v in timing.items()}}
                if curriculum is not None:
                    row["curriculum_stage"] = curriculum.stage
                losses.clear()
                logger.write(row)
                if wandb_run is not None:
                    wandb_run.log(row, step=budget)
                bar.set_postfix(success=f"{row['success_rate']:.2f}", loss=f"{row['loss']:.2e}")
                torch.save({"config": dataclasses.asdict(cfg), "dataset": dataset_id, "agent": agent.state_dict(),
                            "online": rb.online.state_dict(),
                            "offline": rb.offline.state_dict() if offline_fraction else None,
                            "env_rng": env.rng.get_state(), "torch_rng": torch.get_rng_state(), "td": td.clone(),
                            "budget": budget, "interactions": interactions, "grad_steps": grad_steps, "owed": owed,
                            "next_eval": next_eval, "timing": timing, "precision": precision,
                            "curriculum": curriculum.state_dict() if curriculum is not None else None},
                           ckpt_path.with_suffix(".tmp"))
                ckpt_path.with_suffix(".tmp").replace(ckpt_path)
                lap("checkpoint")
                if cfg.stop_after and budget >= cfg.stop_after:
                    break
    bar.close()
    if wandb_run is not None:
        wandb_run.finish()


class EnvThread:
    """``--overlap``'s env thread: ``submit`` an env step to it; ``result`` waits for the step, the main
    thread meanwhile pushing the step's remaining batch elements itself (:mod:`rtg.sim.work_sharing`)."""

    def __init__(self, pool: ThreadPoolExecutor, chunks: SharedChunks):
        self.pool, self.chunks = pool, chunks

    def submit(self, fn, *args) -> Future:
        return self.pool.submit(fn, *args)

    def result(self, future: Future):
        self.chunks.help_until(future)
        return future.result()


@contextlib.contextmanager
def env_thread(enabled: bool):
    """``--overlap``: an :class:`EnvThread` that steps the envs (numba on one thread, which releases the GIL
    while it pushes) beside the gradient steps, which keep torch's threads less one; None without.

    The gradient steps due for an env step run while it is on that thread, so they sample the replay as
    it was before it: its transitions join the replay when it is back, one env step later than in the
    sequential loop. The policy that picks each push has every gradient step due before it. Once its
    gradient steps are done, the main thread pushes batch elements of the env step in flight too.
    """
    if not enabled:
        yield None
        return
    chunks = SharedChunks()

    def start() -> None:
        numba.set_num_threads(1)
        share_with(chunks)

    with torch_threads(max(torch.get_num_threads() - 1, 1)), ThreadPoolExecutor(1, initializer=start) as pool:
        yield EnvThread(pool, chunks)


def chain_pushes(path: Path, env, data) -> torch.Tensor:
    """:func:`rtg.search.pushes_to_goal` of the dataset at ``path``, cached in ``path/pushes_to_goal.pt``."""
    cache, metadata = path / "pushes_to_goal.pt", read_metadata(path)
    if cache.exists():
        saved = torch.load(cache)
        if saved["metadata"] == metadata:  # (else the dataset was regenerated since)
            return saved["pushes"]
    pushes = pushes_to_goal(env, data, progress=True)
    torch.save({"metadata": metadata, "pushes": pushes}, cache.with_suffix(".tmp"))
    cache.with_suffix(".tmp").replace(cache)
    return pushes


class Laps:
    """Seconds per phase of the training loop: ``lap(phase)`` adds the time since the last lap (or
    :meth:`start`) to ``totals[phase]``."""

    def __init__(self, totals: dict[str, float]):
        self.totals, self.last = totals, time.perf_counter()

    def start(self) -> None:
        self.last = time.perf_counter()

    def __call__(self, phase: str) -> None:
        now = time.perf_counter()
        self.totals[phase] += now - self.last
        self.last = now


class MetricsLog:
    """One row per evaluation, appended to ``metrics.csv`` and ``metrics.jsonl`` (flushed each time).

    ``resume_at``: budget of the checkpoint a run resumes from (0: a fresh run); rows written after
    that checkpoint, before an interruption, are dropped so the resumed curve has no duplicates.
    Both files are replaced atomically (the JSONL first: it is the source of truth), so a kill at
    any moment leaves every row up to the checkpoint in place.
    """

    def __init__(self, run: Path, resume_at: int = 0):
        self.csv, self.jsonl = run / "metrics.csv", run / "metrics.jsonl"
        self.rows = []
        if resume_at and self.jsonl.exists():
            lines = self.jsonl.read_text().splitlines()
            self.rows = [r for r in map(json.loads, filter(None, lines))
                         if r.get("budget", r["interactions"]) <= resume_at]
        self._save()

    def write(self, row: dict) -> None:
        self.rows.append(row)
        self._save()

    def _save(self) -> None:
        atomic_write_text(self.jsonl, "".join(json.dumps(r) + "\n" for r in self.rows))
        table = io.StringIO()
        if self.rows:
            w = csv.DictWriter(table, fieldnames=list(dict.fromkeys(k for r in self.rows for k in r)))
            w.writeheader()
            w.writerows(self.rows)
        atomic_write_text(self.csv, table.getvalue())


def _continued_episodes(env: PushEnv, saved: TensorDict, fresh: TensorDict) -> TensorDict:
    """The checkpoint's episodes, continued where they were. An episode whose saved state the env does
    not admit (a hinge torn open by a push stopped at Newton's former cap of 100 iterations) restarts
    from its state in ``fresh``, a just-reset TensorDict."""
    kept = env.task.admissible(saved["state"].to("cpu", torch.float64)).to(saved.device)
    if not kept.all():
        print(f"restarting the episodes of envs {(~kept).nonzero().flatten().tolist()}: their saved states are "
              "not admissible (task.admissible)")
    restored = saved.clone()  # (reset writes into its input)
    restored["state"] = torch.where(kept[:, None, None], saved["state"], fresh["state"].to(saved.device))
    td = env.reset(restored, set_state=True)
    td["step_count"] = torch.where(kept[:, None], saved["step_count"], 0)
    return td


def _wandb(cfg: Config, run: Path):
    import wandb

    return wandb.init(project="rtg", name=str(run), dir=str(run), mode="offline", config=dataclasses.asdict(cfg))


if __name__ == "__main__":
    print(f"wrote {train(parse())}")
