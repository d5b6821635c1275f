"""The command line of ``python -m taco_bench.bench`` (see the package docstring)."""

from __future__ import annotations

import argparse
import json
import os
import sys

from taco_bench import bench
from taco_bench.bench.accel import bench_accel, bench_ratios
from taco_bench.bench.envs import bench_single_env, bench_vector_env
from taco_bench.bench.learn import evaluate_learned, learn_mtrl, learn_single_task
from taco_bench.bench.loop import bench_collection
from taco_bench.bench.sizes import FULL, QUICK
from taco_bench.bench.update import bench_update, bench_update_ratio, cost_over_reference


def cost_table(figures: dict[str, dict]) -> str:
    """The cost figures as a Markdown table, one row per method."""
    rows = ["| method | FLOPs / mhsac's | time / mhsac's | efficiency | GFLOP/update | "
            "GFLOP/s | matmul peak GFLOP/s | of peak |", "|---|---|---|---|---|---|---|---|"]
    for key, figure in figures.items():
        if key.startswith("cost_"):
            cost = figure["over_mhsac"]
            rows.append(f"| {cost['method']} | {cost['flop_ratio']:.2f} | "
                        f"{cost['time_ratio']:.2f} | {cost['efficiency']:.2f} | "
                        f"{figure['gflop_per_update']:.2f} | {figure['update_gflops']:.1f} | "
                        f"{figure['peak_matmul_gflops']:.1f} | {figure['fraction_of_peak']:.2f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    # --quick changes the defaults of the size flags, so it is read first
    size = QUICK if "--quick" in (sys.argv[1:] if argv is None else argv) else FULL
    parser = argparse.ArgumentParser(prog="python -m taco_bench.bench", description=bench.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    from taco_bench.cli import add_version_flag

    add_version_flag(parser)
    parser.add_argument("what", nargs="*", default=["env"],
                        choices=["env", "update", "paco-cost", "cost", "collect", "learn",
                                 "learn-mtrl", "eval-learned", "accel", "accel-ratios"],
                        help="which figures to measure")
    parser.add_argument("--methods", default="mtsac,mhsac" if size == FULL else "mtsac",
                        help="methods for 'update', 'cost', 'accel'")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--task", default="reach", help="task for 'learn'")
    parser.add_argument("--task-set", default="mt10", help="task set for 'learn-mtrl'")
    parser.add_argument("--method", default="mtsac", help="method for 'learn-mtrl'")
    parser.add_argument("--eval-interval", type=int,
                        default=20_000 if size == FULL else size.learn_steps,
                        help="for 'learn-mtrl'")
    parser.add_argument("--goals", type=int, default=size.goals,
                        help="distinct goals per task for 'eval-learned'")
    parser.add_argument("--untrained", action="store_true",
                        help="'eval-learned': the run's policy as initialised, not as learned")
    parser.add_argument("--seeds", default="0,1,2" if size == FULL else "0",
                        help="seeds for 'learn'")
    parser.add_argument("--steps", type=int, default=size.learn_steps,
                        help="env steps for 'learn'")
    parser.add_argument("--out", default="runs/bench", help="run folders for 'learn'")
    parser.add_argument("--rounds", type=int, default=size.rounds)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="'learn-mtrl', 'eval-learned': a method or stage setting")
    parser.add_argument("--compile", default=None, metavar="MODE",
                        help="'learn': compile the update (torch.compile's mode, e.g. default)")
    parser.add_argument("--stacks", default=size.stacks, help="stack sizes for 'accel'")
    parser.add_argument("--modes", default="eager,compiled,graph" if size == FULL else "eager",
                        help="update modes for 'accel' (graph: CUDA only; --quick: eager, "
                             "as compiling costs tens of seconds a graph on a CPU and "
                             "'accel-ratios' compiles one)")
    parser.add_argument("--real-steps", type=int, default=size.real_steps,
                        help="'accel': env steps a seed of the short real run (0: none)")
    parser.add_argument("--real-stack", type=int, default=size.real_stack,
                        help="'accel': seeds stacked in the short real run")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    parser.add_argument("--quick", action="store_true",
                        help="every bench's code path at a tiny size, in seconds: a check "
                             "that it runs (CI's), not a measurement")
    args = parser.parse_args(argv)
    args.set = [*size.settings, *args.set]
    batch, width = size.batch_size, size.width
    figures: dict[str, dict] = {}
    if "env" in args.what:
        env_rounds = 4 * args.rounds if size == FULL else 1
        figures["single_env"] = bench_single_env("reach", steps=size.env_steps,
                                                 rounds=env_rounds)
        print(json.dumps(figures["single_env"], indent=2), flush=True)
        figures["vector_env"] = bench_vector_env(10 if size == FULL else 2, rounds=env_rounds,
                                                prebuild=size.prebuild)
        print(json.dumps(figures["vector_env"], indent=2), flush=True)
    if "update" in args.what:
        for method in args.methods.split(","):
            key = f"update_{method}"
            figures[key] = bench_update(method, batch, width, 10, args.rounds, args.device,
                                        size.peak_matmul_size)
            print(json.dumps(figures[key], indent=2), flush=True)
    if "paco-cost" in args.what:
        figures["paco_over_mhsac"] = bench_update_ratio("paco", "mhsac", 2 * args.rounds,
                                                        batch, width)
        print(json.dumps(figures["paco_over_mhsac"], indent=2), flush=True)
    if "cost" in args.what:  # each method's update beside mhsac's, interleaved
        for method in args.methods.split(","):
            figures[f"cost_{method}"] = {
                **bench_update(method, batch, width, 10, args.rounds, args.device,
                               size.peak_matmul_size),
                "over_mhsac": cost_over_reference(method, "mhsac", 2 * args.rounds, batch,
                                                  width)}
            print(json.dumps(figures[f"cost_{method}"], indent=2), flush=True)
        print(cost_table(figures), flush=True)
    if "collect" in args.what:
        os.makedirs(args.out, exist_ok=True)
        figures["collect"] = bench_collection("mtsac", size.collect_steps, size.loop_steps,
                                              args.out, rounds=args.rounds, size=size)
        print(json.dumps(figures["collect"], indent=2), flush=True)
    if "learn" in args.what:
        for seed in (int(x) for x in args.seeds.split(",")):
            key = f"learn_{args.task}_seed{seed}"
            figures[key] = learn_single_task(
                args.task, seed, args.steps, args.out, compile_mode=args.compile,
                **({} if size == FULL else {"batch_size": batch, "eval_interval": args.steps,
                                            "exploration_env_steps": args.steps // 10,
                                            "eval_episodes": 1, "hidden_sizes": (width,) * 3}))
            print(json.dumps(figures[key]), flush=True)
    if "learn-mtrl" in args.what:
        for seed in (int(x) for x in args.seeds.split(",")):
            key = f"learn_mtrl_{args.method}_{args.task_set}_seed{seed}"
            figures[key] = learn_mtrl(args.method, args.task_set, seed, args.steps,
                                      args.eval_interval, args.out, tuple(args.set))
            print(json.dumps(figures[key]), flush=True)
    if "eval-learned" in args.what:  # the final policy of each 'learn-mtrl' run
        for seed in (int(x) for x in args.seeds.split(",")):
            key = f"eval_learned_{args.method}_{args.task_set}_seed{seed}"
            figures[key] = evaluate_learned(args.method, args.task_set, seed, args.out,
                                            args.goals, args.untrained, tuple(args.set))
            print(json.dumps(figures[key]), flush=True)
    if "accel" in args.what:
        os.makedirs(args.out, exist_ok=True)
        figures["accel"] = bench_accel(
            args.device, args.methods.split(","), [int(s) for s in args.stacks.split(",")],
            args.modes.split(","), args.real_steps, args.real_stack, args.out, args.json,
            size)
    if "accel-ratios" in args.what:
        figures["accel_ratios"] = bench_ratios(args.methods.split(","), args.device,
                                               **({"rounds": 1} if args.quick else {}),
                                               size=size)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(figures, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
