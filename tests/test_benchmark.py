"""experiments/benchmark.py --stage all --quick end to end (one run shared by the module), and the
sample-efficiency sweep's pieces on constructed data: the masked sampler, the minimum count."""

import dataclasses
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxbench.agents.mlp_bc import FitConfig, make_fit
from mjxbench.agents.networks import MLP
from mjxbench.bench import compare, grid, sweep
from mjxbench.commands import benchmark
from mjxbench.envs import make
from mjxbench.eval.evaluator import EvalConfig, Evaluator
from mjxbench.policies import stateless
from mjxbench.vla import data as vdata

STAGES = ("pickup", "place", "align")
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick():
    """The quick run's Args and files, from the output of
    `python experiments/benchmark.py --stage all --quick --out R/results --runs R/runs --data R/data`
    named by MJXBENCH_QUICK_ROOT=R. .ci/run runs that command first, as a user would, and sets
    the variable; a plain `pytest` skips these tests rather than spend minutes on the run."""
    given = os.environ.get("MJXBENCH_QUICK_ROOT")
    if not given:
        pytest.skip("set MJXBENCH_QUICK_ROOT to the parent of a `benchmark.py --stage all --quick` run's "
                    "--out/--runs/--data (results/, runs/, data/)")
    root = Path(given)
    args = benchmark.quick(benchmark.Args(stage="all", quick=True, out=root / "results", runs=root / "runs",
                                          data=root / "data"))
    return args, [p for p in args.out.rglob("*") if p.is_file()]


def _json(path):
    return json.loads(Path(path).read_text())


def _png(path):
    data = Path(path).read_bytes()
    assert data[:8] == PNG and len(data) > 5000, f"{path} is not a drawn PNG"


def _provenance(result, quick=True):
    assert {"config", "git_rev", "versions", "created"} <= set(result)
    assert {"jax", "mujoco", "mujoco-mjx"} <= set(result["versions"])
    assert result["benchmark"]["quick"] is quick


def test_quick_writes_every_stage(quick):
    args, written = quick
    out = args.out
    names = {p.relative_to(out).as_posix() for p in written}
    expected = ({f"table1/desk_{a}.json" for a in args.agents} | {f"table2/desk_{v}.json" for v in args.variants}
                | {"sweep/desk.json", "sweep/desk.md", "sweep/desk.png", "robustness/robustness.json",
                   "robustness/robustness.png", "stage3/comparison.json", "stage3/comparison.md", "stage3/comparison.png"})
    assert expected <= names
    assert all(p.is_file() for p in written)
    for p in written:
        if p.suffix == ".png":
            _png(p)
    readme = (out / "README.md").read_text()
    for title in ("Table 1", "Table 2", "Sample efficiency", "Robustness", "Stage III"):
        assert f"## {title}" in readme


def test_quick_tables_1_and_2_are_results_of_the_quick_protocol(quick):
    args, _ = quick
    for table, names in (("table1", args.agents), ("table2", args.variants)):
        for name in names:
            result = _json(args.out / table / f"desk_{name}.json")
            _provenance(result)
            for stage in STAGES:
                block = result[stage]
                assert block["n"] % args.eval_rollouts == 0 and 0 <= block["ci"][0] <= block["rate"] <= block["ci"][1] <= 1
            assert result["scene"] == "desk"
    for name in args.agents:  # the fixed-placement column, run in the perturbed evaluation's program
        fixed = _json(args.out / "table1" / f"desk_{name}.json")["fixed"]
        assert fixed["n_rollouts"] == 1 and fixed["pickup"]["n"] == 1
        assert fixed["perturbation"]["piece_xy"] == [0.0, 0.0] and fixed["perturbation"]["piece_yaw"] == 0.0
    # train_dqn.py's wall time split into its phases (demos, setup, train, evaluate, random baseline).
    dqn = _json(args.out / "table1" / "desk_dqn.json")
    phases = dqn["phase_seconds"]
    assert set(phases) == {"demos", "setup", "train", "evaluate", "random_baseline"}
    assert min(phases.values()) >= 0 and phases["train"] == dqn["train_seconds"]
    assert sum(phases.values()) <= dqn["wall_seconds"]


def test_quick_sweep_has_one_curve_point_per_count_and_seed(quick):
    args, _ = quick
    result = _json(args.out / "sweep" / "desk.json")
    _provenance(result)
    cfg = args.sweep
    assert result["config"]["counts"] == list(cfg.counts)
    assert set(result["learners"]) == set(cfg.learners) == {"mlp", "dqn", "mlp_label"}
    for name, learner in result["learners"].items():
        # Each learner on its own store: the label MLP on ee_delta demonstrations, the others on joint_delta.
        space = sweep.LEARNERS[name].action_space
        assert learner["demos"]["count"] == max(cfg.counts) and learner["demos"]["action_space"] == space
        assert learner["action_space"] == space
        assert [row["n_demos"] for row in learner["curve"]] == list(cfg.counts)
        for row, outcomes in zip(learner["curve"], learner["per_rollout"]["pickup"], strict=True):
            assert np.shape(outcomes) == (cfg.seeds, cfg.eval_rollouts)
            assert row["pickup"]["n"] == cfg.seeds * cfg.eval_rollouts
            assert row["pickup"]["successes"] == int(np.sum(outcomes))
            assert row["pickup"]["per_seed"] == pytest.approx(np.mean(outcomes, 1).tolist())
        assert set(learner["min_demos"]) == {"pickup_80", "pickup_100", "place_80"}
        assert learner["timing"]["train_cpu_seconds"] > 0
    assert "| MLP |" in (args.out / "sweep" / "desk.md").read_text() and "| MLP (label) |" in (args.out / "sweep" / "desk.md").read_text()


def test_quick_robustness_covers_the_magnitudes_and_the_noise_ablation(quick):
    args, _ = quick
    summary = _json(args.out / "robustness" / "robustness.json")
    assert set(summary["ablation"]) == {"desk_dqn_noise_off", "desk_dqn_noise_on"}
    for name in summary["policies"]:
        curve = _json(args.out / "robustness" / f"{name}.json")
        assert curve["magnitudes"] == list(args.robustness.magnitudes)
        assert [b["n"] for b in curve["pickup"]] == [args.robustness.eval_rollouts] * len(curve["magnitudes"])
    # The off arm is Stage I's DQN (the same config), not a second training; the on arm its own run.
    off = _json(args.out / "robustness" / "desk_dqn_noise_off.json")
    assert off["artifact"] == str(args.runs / "desk_dqn" / "artifact") and off["ablation"]["noise"] == "off"
    on = _json(args.out / "robustness" / "desk_dqn_noise_on.json")
    assert on["artifact"] == str(args.runs / "dqn_noise_on" / "artifact")
    assert on["ablation"]["noise"] == "on" and on["config"]["eval_rollouts"] == args.robustness.eval_rollouts
    assert "desk_mlp" in summary["policies"]  # a shipped policy from checkpoints/


def test_quick_stage3_picks_the_best_of_each_family_and_measures_its_costs(quick):
    args, _ = quick
    result = _json(args.out / "stage3" / "comparison.json")
    desk = result["scenes"]["desk"]
    rows = compare.load_rows(args.out)
    for family in ("RL", "VLA"):
        entry = desk[family]
        best = max((r for r in rows if r["family"] == family), key=compare.score)
        assert entry["name"] == best["name"]
        with np.load(Path(entry["artifact"]) / "params.npz") as params:
            assert entry["parameters"] == sum(params[k].size for k in params.files) > 0
        assert 0 < entry["latency"]["median_ms"] <= entry["latency"]["max_ms"]
        assert entry["train_seconds"] > 0 and entry["peak_force"] >= 0
    assert desk["RL"]["robustness_pickup_2x"] is None or desk["RL"]["robustness_pickup_2x"]["n"] > 0
    assert "| desk | RL |" in (args.out / "stage3" / "comparison.md").read_text()


def test_masked_fit_step_samples_only_the_leading_rows():
    # Rows past `rows` are NaN: one draw from them would turn every weight NaN.
    model = MLP((8,), 1)
    x = np.concatenate([np.ones((5, 3)), np.full((7, 3), np.nan)]).astype(np.float32)
    data = {"x": jnp.asarray(x), "y": jnp.asarray(np.where(np.isnan(x[:, :1]), np.nan, 2.0), jnp.float32)}
    loss = lambda p, b: (jnp.mean((model.apply(p, b["x"]) - b["y"]) ** 2), {})  # noqa: E731
    fitter = make_fit(model, loss, x[0], FitConfig(batch_size=16, steps=20, steps_per_chunk=20))
    state = jax.jit(lambda k: jax.lax.fori_loop(0, 20, lambda _, s: fitter.step(s, data, 5), fitter.init(k)))(
        jax.random.PRNGKey(0))
    assert all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree_util.tree_leaves(state.params))


def test_grid_runs_every_setting_as_the_evaluator_runs_it():
    # Settings differ in params (the policy plays one lattice action: 0 holds, 1 turns joint 0) and
    # in magnitude (0: the fixed placement, as the evaluator's fixed rollouts draw it).
    steps = 30  # two of the grid's 25-step chunks: its early-stop loop runs
    env = make("desk", action_space="joint_delta", perturbation="paper", episode_steps=steps)
    policy = stateless(lambda action, obs, key: action)
    settings = (np.array([0, 1, 0, 1], np.int32), np.array([1, 1, 0, 0], np.float32))
    out = grid.grid_outcomes(env, policy, steps, settings, 2)
    assert out["final_distance"].shape == (4, 2)
    evaluator = Evaluator(env, policy, EvalConfig(n_rollouts=2, fixed_rollouts=2))
    for action in (0, 1):
        result = evaluator.evaluate(jnp.int32(action))
        for row, part in ((action, result), (2 + action, result["fixed"])):
            np.testing.assert_allclose(out["final_distance"][row], part["per_rollout"]["final_distance"], rtol=1e-5)
            assert out["episode_length"][row].tolist() == part["per_rollout"]["episode_length"]
    assert not np.allclose(out["final_distance"][0], out["final_distance"][1])  # the params reach the rollouts
    assert not np.allclose(out["final_distance"][0], out["final_distance"][2])  # and the magnitude


def test_grid_chunks_are_as_few_as_the_cap_allows_and_pad_least():
    assert grid.chunk_plan(60, 20, 2, 256) == (20, 3)  # the default sweep: 3 runs, no copies (was 3 x 24)
    assert grid.chunk_plan(5, 50, 2, 256) == (6, 1)  # robustness' 5 magnitudes: one copy, for the 2 devices
    for n, rollouts, n_dev, cap in [(1, 1, 1, 1), (7, 3, 2, 8), (100, 50, 2, 256), (5, 256, 1, 256), (13, 4, 4, 16)]:
        per_run, chunks = grid.chunk_plan(n, rollouts, n_dev, cap)
        assert per_run % n_dev == 0 and per_run // n_dev * rollouts <= max(cap, rollouts)
        assert per_run * chunks >= n > per_run * (chunks - 1)  # every setting runs, no chunk only copies
        fullest = max(1, min(cap // rollouts, -(-n // n_dev))) * n_dev
        assert chunks == -(-n // fullest)  # no more runs than filling each to the cap
        assert per_run * chunks - n < chunks * n_dev  # fewer copies than one per device and run


def test_minimum_count_is_the_first_count_reaching_the_threshold():
    counts = (10, 20, 30, 40)
    rates = {"pickup": [0.2, 0.85, 1.0, 1.0], "place": [0.0, 0.0, 0.5, 0.9]}
    rng = np.random.default_rng(0)
    outcomes = {}
    for stage, per_count in rates.items():
        # 2 seeds x 20 placements with exactly round(rate * 20) successes each
        outcomes[stage] = np.stack([[rng.permutation(np.arange(20) < round(r * 20)) for _ in range(2)] for r in per_count])
    result = sweep.minimum_count(outcomes, counts, n_boot=300)
    assert result["pickup_80"]["count"] == 20 and result["pickup_100"]["count"] == 30
    assert result["place_80"]["count"] == 40
    lo, hi = result["pickup_80"]["ci"]
    assert lo in counts and lo <= 20 <= (hi if hi is not None else 10**9)
    never = sweep.minimum_count({s: np.zeros((4, 2, 20), bool) for s in ("pickup", "place")}, counts, n_boot=50)
    assert never["pickup_80"] == {"stage": "pickup", "threshold": 0.8, "count": None, "ci": [None, None],
                                  "reached_fraction": 0.0}


def test_stage1_runs_trains_on_given_stores_of_the_named_scene(tmp_path):
    # experiments/demo_sources.py's call: its own store, the scene's Stage I settings, no collection.
    store = tmp_path / "expert100_align_matched"
    args = benchmark.Args(agents=("mlp", "dqn"), runs=tmp_path / "runs", mlp_ground=benchmark.TABLE1_MLP)
    runs = benchmark.stage1_runs(args, "ground", {"joint_delta": store})
    assert set(runs) == {"mlp", "dqn"}
    for _, run_args in runs.values():
        assert run_args.scene == "ground" and run_args.demos == store
        assert run_args.episode_steps == args.episode_steps_ground
    with pytest.raises(ValueError, match="ee_delta"):
        benchmark.stage1_runs(dataclasses.replace(args, agents=("mlp_ee",)), "desk", {"joint_delta": store})
    # By default ground's MLP regresses the label of ee_delta demonstrations; desk's stays Table 1's.
    default = dataclasses.replace(args, mlp_ground=benchmark.GROUND_MLP)
    with pytest.raises(ValueError, match=r"rows \['dqn', 'mlp'\] need demonstrations in \['ee_delta'\]"):
        benchmark.stage1_runs(default, "ground", {"joint_delta": store})
    ee = tmp_path / "ground100_ee_delta"
    ground = benchmark.stage1_runs(default, "ground", {"joint_delta": store, "ee_delta": ee})
    mlp = ground["mlp"][1]
    assert (mlp.demos, mlp.demo_action_space, mlp.action_space, mlp.bc) == (ee, "ee_delta", "ee_delta", benchmark.LABEL_MLP)
    assert ground["dqn"][1].demos == store
    desk = benchmark.stage1_runs(default, "desk", {"joint_delta": store})["mlp"][1]
    assert (desk.action_space, desk.bc.target, desk.bc.smoothing.window) == ("joint_delta", "motion", 5)
    with pytest.raises(ValueError, match="acts in ee_delta"):
        benchmark.MLPRow("joint_delta", benchmark.LABEL_MLP)


def test_stage3_reads_the_sweep_of_the_rows_learner(tmp_path):
    (tmp_path / "sweep").mkdir()
    lattice, label = {"count": 10, "ci": [10, 10]}, {"count": 30, "ci": [20, 40]}
    (tmp_path / "sweep" / "ground.json").write_text(json.dumps({"learners": {
        "mlp": {"min_demos": {"pickup_80": lattice}}, "mlp_label": {"min_demos": {"pickup_80": label}}}}))
    row = lambda space, target: {"name": "ground_mlp", "data": {"scene": "ground", "action_space": space,  # noqa: E731
                                                                "config": {"bc": {"target": target}}}}
    assert compare.row_sweep_minimum(tmp_path, row("joint_delta", "motion")) == lattice
    assert compare.row_sweep_minimum(tmp_path, row("ee_delta", "label")) == label  # Stage I's ground MLP
    assert compare.row_sweep_minimum(tmp_path, row("ee_delta", "motion")) is None  # the joint-motion MLP via IK: none


def test_stage3_rows_include_stage1_on_other_scenes(tmp_path):
    for table, name, scene in (("table1", "desk_dqn", "desk"), ("table1_ground", "ground_mlp", "ground"),
                               ("table2", "ground_pi05", "ground")):
        (tmp_path / table).mkdir(exist_ok=True)
        (tmp_path / table / f"{name}.json").write_text(json.dumps({"scene": scene}))
    rows = {(r["family"], r["name"]) for r in compare.load_rows(tmp_path)}
    assert rows == {("RL", "desk_dqn"), ("RL", "ground_mlp"), ("VLA", "ground_pi05")}



def test_stage1_ships_extra_rows_under_their_own_name(tmp_path, monkeypatch):
    # Stage III may pick an extra row (desk's mlp_ee): --checkpoints ships it beside, not over, the
    # scene's reference MLP.
    shipped = {}
    monkeypatch.setattr(benchmark, "stage1_runs", lambda args, scene: {n: (None, n) for n in ("mlp", "mlp_ee")})
    monkeypatch.setattr(benchmark, "run", lambda args, name, main, run_args: {"artifact": f"runs/{name}/artifact"})
    monkeypatch.setattr(benchmark, "record", lambda args, table, name, result, run_args: tmp_path / f"{name}.json")
    monkeypatch.setattr(benchmark.reference, "ship",
                        lambda source, root, result, rollouts, name=None: shipped.setdefault(source, name))
    benchmark.stage1(benchmark.Args(rl_scenes=("desk",), checkpoints=tmp_path / "checkpoints"))
    assert shipped == {"runs/mlp/artifact": None, "runs/mlp_ee/artifact": "desk_mlp_ee"}

def test_committed_stage3_picks_are_shipped_so_a_fresh_clone_finds_their_artifacts():
    root = Path(__file__).resolve().parents[1]
    picks = json.loads((root / "results" / "stage3" / "comparison.json").read_text())["scenes"]
    for scene, families in picks.items():
        for family, entry in families.items():
            # A fresh clone has no runs/: the row's recorded run artifact is missing there.
            row = {"name": entry["name"], "data": {"artifact": str(root / "runs" / "absent" / entry["name"])}}
            assert compare.artifact_dir(row, root / "checkpoints") == root / "checkpoints" / entry["name"], (
                f"{scene} {family} pick {entry['name']} is not shipped in checkpoints/: "
                f"experiments/ship_policy.py ARTIFACT --result {entry['result_file']} --name {entry['name']}")


def test_stage2_head_flags_reach_every_variant_that_has_an_action_expert():
    from mjxbench.commands.finetune_flow_head import Head
    from mjxbench.vla.variants import make_variant

    head = Head(width=64, state_path="expert", state_octaves=6)
    for variant in benchmark.VARIANTS:
        config = make_variant(variant, **benchmark.vla_head(head, variant).overrides(variant)).config
        assert config.width == 64
        # openvla's one-step token head reads the state in its prefix only: the flag is not its.
        want = ("prefix", 0) if variant == "openvla" else ("expert", 6)
        assert (config.state_path, config.state_octaves) == want, variant


def test_stage2_passes_the_heads_inputs_and_replanning_to_every_run(tmp_path, monkeypatch):
    runs = {}
    monkeypatch.setattr(benchmark, "collect", lambda args, scene, n, *a, **k: tmp_path / f"{scene}{n}")
    monkeypatch.setattr(benchmark, "run", lambda args, name, main, run_args: runs.setdefault(name, run_args) and {})
    monkeypatch.setattr(benchmark, "record", lambda args, table, name, result, run_args: tmp_path / name)
    args = benchmark.Args(stage="2", scenes=("ground",), variants=("pi05",), out=tmp_path, runs=tmp_path, data=tmp_path,
                          vla_replan_every=1, vla_data=vdata.DataConfig(extra_state=("object", "target")))
    benchmark.stage2(args)
    run_args = runs["ground_pi05"]
    assert run_args.replan_every == 1 and run_args.data.extra_state == ("object", "target")
    assert run_args.n_demos == args.n_demos_ground
