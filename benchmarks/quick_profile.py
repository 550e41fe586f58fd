"""Where `experiments/benchmark.py --quick` spends its time: per stage, and per compiled program (not in CI).

    python benchmarks/quick_profile.py [benchmark.py flags, e.g. --stage all --out /tmp/q/results ...]
        [--profile-json PATH] [--default]

Runs benchmark.py's main in this process with its --quick flag set (with --default: not set, the
default protocol, e.g. one stage of it into /tmp) and JAX's monitoring events
recorded: for every jitted program, the seconds spent tracing it to a jaxpr, lowering it to
StableHLO and compiling it with XLA (or loading it from the persistent compilation cache: a hit),
attributed to the benchmark stage that was running. Prints, per stage, its wall and CPU seconds
and those sums, then every program that cost over a second, most expensive first. The cache is
the one every command uses (MJXBENCH_CACHE_DIR; point it at an empty directory for a cold run).
"""

from __future__ import annotations

import collections
import json
import os
import pathlib
import sys
import time

import mjxbench  # noqa: F401  (CPU XLA flags and the compilation cache before JAX starts)
import tyro
from jax._src import dispatch, monitoring

from mjxbench.commands import benchmark

EVENTS = {dispatch.JAXPR_TRACE_EVENT: "trace", dispatch.JAXPR_TO_MLIR_MODULE_EVENT: "lower",
          dispatch.BACKEND_COMPILE_EVENT: "compile"}
STAGE_FUNCTIONS = (("1", benchmark, "stage1"), ("2", benchmark, "stage2"),
                   ("sweep", benchmark.bench_stages, "sweep_stage"),
                   ("robustness", benchmark.bench_stages, "robustness_stage"), ("3", benchmark.bench_stages, "stage3"))

current = ["setup"]
programs: list[dict] = []
hit = [False]


def on_duration(event, duration, **kwargs):
    kind = EVENTS.get(event)
    if kind is None:
        return
    row = {"stage": current[0], "kind": kind, "name": str(kwargs.get("fun_name", "?")), "seconds": duration}
    if kind == "compile":
        row["cache_hit"], hit[0] = hit[0], False
    programs.append(row)
    if duration > 1:  # as it happens, to follow a long run
        print(f"[profile] {row['stage']} {kind} {row['name']} {duration:.1f}s{' (cache hit)' if row.get('cache_hit') else ''}",
              flush=True)


def on_event(event, **kwargs):
    if event == "/jax/compilation_cache/cache_hits":
        hit[0] = True


def timed(stage: str, fn, stages: dict):
    def run(*args, **kwargs):
        current[0] = stage
        print(f"[profile] stage {stage} starts, load {os.getloadavg()}", flush=True)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            stages[stage] = {"wall_seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
                             "loadavg_after": list(os.getloadavg())}
            current[0] = "between"
    return run


def summary(stages: dict) -> dict:
    per_stage = {}
    for stage, t in stages.items():
        rows = [p for p in programs if p["stage"] == stage]
        sums = collections.Counter()
        for p in rows:
            sums[p["kind"]] += p["seconds"]
        compiles = [p for p in rows if p["kind"] == "compile"]
        per_stage[stage] = {**t, **{f"{k}_seconds": v for k, v in sums.items()}, "programs": len(compiles),
                            "cache_hits": sum(p["cache_hit"] for p in compiles),
                            "slow_compiles": sum(p["seconds"] > 1 for p in compiles)}
    return per_stage


def main():
    argv = sys.argv[1:]
    out_json = None
    if "--profile-json" in argv:
        i = argv.index("--profile-json")
        out_json = pathlib.Path(argv[i + 1])
        del argv[i:i + 2]
    default = "--default" in argv
    argv = [a for a in argv if a != "--default"]
    args = tyro.cli(benchmark.Args, args=argv + ([] if default else ["--quick"]))
    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    stages: dict = {}
    for stage, module, name in STAGE_FUNCTIONS:
        setattr(module, name, timed(stage, getattr(module, name), stages))
    load0 = os.getloadavg()
    t0, c0 = time.perf_counter(), time.process_time()
    benchmark.main(args)
    total = {"wall_seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
             "loadavg_before": list(load0), "loadavg_after": list(os.getloadavg()),
             "cache_dir": mjxbench.enable_compilation_cache()}
    per_stage = summary(stages)
    print(f"\n{'stage':<11}{'wall s':>8}{'cpu s':>8}{'trace':>8}{'lower':>8}{'compile':>9}{'programs':>9}{'hits':>6}")
    for stage, s in per_stage.items():
        print(f"{stage:<11}{s['wall_seconds']:>8.0f}{s['cpu_seconds']:>8.0f}{s.get('trace_seconds', 0):>8.0f}"
              f"{s.get('lower_seconds', 0):>8.0f}{s.get('compile_seconds', 0):>9.0f}{s['programs']:>9}{s['cache_hits']:>6}")
    print(f"total {total['wall_seconds']:.0f} s wall, {total['cpu_seconds']:.0f} s CPU, load {total['loadavg_before']} "
          f"-> {total['loadavg_after']}, cache {total['cache_dir']}")
    print("\nprograms over 1 s (stage, kind, name, seconds, cache hit):")
    for p in sorted(programs, key=lambda p: -p["seconds"]):
        if p["seconds"] > 1:
            print(f"  {p['stage']:<11}{p['kind']:<8}{p['name'][:60]:<62}{p['seconds']:>7.1f}  {p.get('cache_hit', '')}")
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps({"total": total, "stages": per_stage, "programs": programs}, indent=1))


if __name__ == "__main__":
    main()
