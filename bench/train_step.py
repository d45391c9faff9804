"""Training-step benchmark: ms per replay sample, gradient step and priority update, per Q network.

What one iteration of ``recipes/train.py``'s inner loop costs apart from simulation: a batch from
:class:`rtg.data.MixedReplayBuffer` (two prioritized sides, 50 / 50), one Double DQN gradient step
(the paper's TD loss or ``--value-transform log``) and the priority write-back, for the paper's MLP
``[512, 512, 128]`` and the object network (``--network objects``), in float32 and with bfloat16 hidden
layers (``--precision bfloat16``), and which of the two ``--precision auto`` picks on this machine
(:func:`rtg.machine.choose_precision`; bf16 is fast only with native bf16 units). Each gradient step
is timed twice: through the TorchRL loss module (``torchrl``) and through :class:`rtg.algos.q_step.QStep`
(``qstep``, what the agents use), and the object network at each of ``--widths``. Both buffers hold random-policy
Gathering transitions (the cost does not depend on what they hold). All configurations are timed
interleaved, round by round, so that load drifts hit them alike; medians are reported.

Usage:
    python bench/train_step.py [--batch 512] [--rounds 40] [--widths 128 64] [--precisions float32 bfloat16]

Writes bench/results/train_step.json next to this file: one entry per CPU model, so that runs on
different machines sit side by side instead of replacing each other.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

import rtg
from rtg.algos import make_dqn
from rtg.data import MixedReplayBuffer, prioritized_buffer
from rtg.machine import choose_precision, machine_info

import per_cpu  # bench/per_cpu.py, beside this file

KEYS = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
        ("next", "terminated")]
PATHS = ("torchrl", "qstep")  # the loss module's forward, or QStep on the batch's tensors
MLP = (512, 512, 128)  # Table 2


def random_transitions(env, steps: int) -> TensorDict:
    """``steps × env.num_envs`` transitions of uniformly random pushes."""
    td, out = env.reset(), []
    for _ in range(steps):
        td["action"] = torch.randint(env.num_actions, (env.num_envs,))
        stepped, td = env.step_and_maybe_reset(td)
        out.append(stepped.select(*KEYS).clone())
    return torch.cat(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--widths", type=int, nargs="+", default=[128, 64], help="object-network widths")
    parser.add_argument("--precisions", nargs="+", choices=("float32", "bfloat16"), default=["float32", "bfloat16"])
    args = parser.parse_args()
    if args.batch < 2 or args.rounds < 1 or min(args.widths) < 1:
        parser.error("--batch must be >= 2, --rounds >= 1 and every --widths >= 1")

    env = rtg.make_env("gathering", num_envs=64, seed=0)
    data = random_transitions(env, 32)
    half = data.shape[0] // 2
    rb = MixedReplayBuffer(prioritized_buffer(half, data=data[:half]), prioritized_buffer(half, data=data[half:]),
                           0.5, batch_size=args.batch)
    nets = [("mlp", MLP)] + [("objects", (w,)) for w in args.widths]
    agents = {}
    for precision in args.precisions:
        for (net, cells), vt, path in itertools.product(nets, ("none", "log"), PATHS):
            agent = make_dqn(env, 0.8, value_transform=vt, architecture=net, precision=precision, num_cells=cells)
            if path == "torchrl":
                agent.q_step = None  # (DQNAgent.update then runs the loss module)
            agents[(net, cells[-1], vt, precision, path)] = agent
    times = {key: {"sample": [], "gradient": [], "priority": []} for key in agents}
    for r in range(args.rounds + 1):  # round 0 warms up
        for key, agent in agents.items():
            t0 = time.perf_counter()
            batch = rb.sample()
            t1 = time.perf_counter()
            agent.update(batch)
            t2 = time.perf_counter()
            rb.update_tensordict_priority(batch)
            t3 = time.perf_counter()
            if r:
                for part, dt in zip(("sample", "gradient", "priority"), (t1 - t0, t2 - t1, t3 - t2)):
                    times[key][part].append(1e3 * dt)

    auto, reason = choose_precision("auto")
    rows = []
    print(f"{'network':>8} {'width':>5} {'loss':>5} {'precision':>9} {'step':>7} {'sample ms':>10} {'grad ms':>8} "
          f"{'prio ms':>8} {'total ms':>9} {'× torchrl':>9}")
    for (net, width, vt, precision, path), parts in times.items():
        med = {part: statistics.median(v) for part, v in parts.items()}
        rows.append({"network": net, "width": width, "value_transform": vt, "precision": precision, "step": path,
                     **{f"{k}_ms": v for k, v in med.items()}, "total_ms": sum(med.values())})
    reference = {tuple(row[k] for k in ("network", "width", "value_transform", "precision")): row["gradient_ms"]
                 for row in rows if row["step"] == "torchrl"}
    for row in rows:
        row["gradient_over_torchrl"] = row["gradient_ms"] / reference[
            tuple(row[k] for k in ("network", "width", "value_transform", "precision"))]
        print(f"{row['network']:>8} {row['width']:>5} {row['value_transform']:>5} {row['precision']:>9} "
              f"{row['step']:>7} {row['sample_ms']:>10.2f} {row['gradient_ms']:>8.2f} {row['priority_ms']:>8.2f} "
              f"{row['total_ms']:>9.2f} {row['gradient_over_torchrl']:>9.2f}")
    print(f"--precision auto picks {auto} here ({reason})")
    out = Path(__file__).parent / "results" / "train_step.json"
    machine = machine_info()
    command = (f"python bench/train_step.py --batch {args.batch} --rounds {args.rounds} --widths "
               + " ".join(map(str, args.widths)) + " --precisions " + " ".join(args.precisions))
    run = {"command": command, "machine": machine,
           "auto_precision": auto, "auto_precision_reason": reason, "rows": rows}
    kept = [m for m in _per_cpu(out) if not per_cpu.same_cpu(m["machine"], machine)]
    per_cpu.save(out, run, kept)
    print(f"wrote {out} (this CPU's entry; {len(kept)} other CPU{'s' * (len(kept) != 1)} kept)")


def _per_cpu(out: Path) -> list[dict]:
    """The entries of ``out``, one per CPU (a file from before the machine was recorded is one entry of its own)."""
    if not out.exists():
        return []
    old = json.loads(out.read_text())
    if "per_cpu" in old:
        return old["per_cpu"]
    return [{"command": f"python bench/train_step.py --batch {old['batch']} --rounds {old['rounds']}",
             "machine": {"cpu": "unrecorded: a 2-core x86 CPU with AMX", "torch": old.get("torch"),
                         "torch_threads": old.get("threads")}, "rows": old["rows"]}]


if __name__ == "__main__":
    main()
