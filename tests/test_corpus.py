"""The generated task corpus: held-out paper scenes, one model structure per family, tasks as data."""

import dataclasses

import jax
import numpy as np
import pytest

from mjxbench.demos.corpus import FamilyData, bind
from mjxbench.envs.panel_env import PanelEnv
from mjxbench.envs.render import make_renderer
from mjxbench.scenes import compile_task
from mjxbench.scenes.corpus import FAMILIES, CorpusConfig, by_family, generate_tasks, paper_scene_like
from mjxbench.scenes.tasks import DESK, GROUND

CONFIG = CorpusConfig(tasks_per_family=3, seed=7)


@pytest.fixture(scope="module")
def tasks():
    return generate_tasks(CONFIG)


def test_generation_is_reproducible_and_covers_every_family(tasks):
    again = generate_tasks(CONFIG)
    assert tasks == again
    assert generate_tasks(dataclasses.replace(CONFIG, seed=8)) != tasks
    families = by_family(tasks)
    assert sorted(families) == sorted(FAMILIES)
    assert all(len(v) == CONFIG.tasks_per_family for v in families.values())
    assert {t.arm.name for t in families["panda_stand"]} == {"panda"}
    assert {t.target.name for t in families["ur5e_frame"]} == {"frame"}
    # What a family varies does vary: panel size and mass, fixture pose, camera, colour, wording.
    for fam in families.values():
        for get in (lambda t: t.piece.size, lambda t: t.piece.mass, lambda t: t.target.pos,
                    lambda t: t.cameras[0].pos, lambda t: t.source.piece_pos):
            assert len({get(t) for t in fam}) == len(fam)
    assert len({t.instruction for t in tasks}) > len(tasks) // 2


def test_paper_scenes_are_held_out(tasks):
    assert all(paper_scene_like(t) is None for t in tasks)
    for paper in (DESK, GROUND):
        assert all(t != paper and dataclasses.replace(t, name=paper.name, instruction=paper.instruction) != paper
                   for t in tasks)
        # The check itself recognises the paper scenes, renamed or reworded.
        assert paper_scene_like(dataclasses.replace(paper, name="corpus_x", instruction="other words")) == paper.name
    nudged = dataclasses.replace(DESK, piece=dataclasses.replace(DESK.piece, size=(0.201, 0.15, 0.01)))
    assert paper_scene_like(nudged) == "desk"


def test_every_task_compiles_with_the_family_structure(tasks):
    for fam in by_family(tasks).values():
        models = [compile_task(t) for t in fam]
        for field in ("nbody", "ngeom", "njnt", "npair", "ncam"):
            assert len({getattr(m, field) for m in models}) == 1, field
        assert all(np.array_equal(models[0].geom_type, m.geom_type) for m in models)


def test_invalid_config_names_the_field():
    with pytest.raises(ValueError, match="families"):
        CorpusConfig(families=("panda_shelf",))
    with pytest.raises(ValueError, match="stand_height"):
        CorpusConfig(stand_height=(0.3, 0.1))


@pytest.fixture(scope="module")
def family_envs(tasks):
    return [PanelEnv(t) for t in by_family(tasks)["panda_frame"][:2]]


def test_a_bound_env_is_the_task_it_is_given(family_envs):
    """The family's first env with task 1's arrays as data resets and renders as task 1's own env."""
    data = FamilyData.of(family_envs)
    assert data.n_tasks == 2 and data.varying
    template, other = family_envs
    render = make_renderer(template.mj_model, "agentview", 16, 16)

    @jax.jit
    def observe(varying, key):
        env = bind(template, data.rebuild(varying))
        state = env.reset(key)
        return state.obs, render(state.data, env.mjx_model)[0]

    key = jax.random.PRNGKey(3)
    row = [x[0] for x in data.select(np.array([1]))]
    obs, image = observe(row, key)
    want = jax.jit(other.reset)(key)
    for k in ("object", "target", "ee", "joints"):
        got, ref = np.asarray(obs[k]), np.asarray(want.obs[k])
        if k != "joints":  # a pose: the quaternion up to sign (w ~ 0 for the downward cup flips it)
            got = np.concatenate([got[:3], got[3:] * np.sign(np.dot(got[3:], ref[3:]))])
        np.testing.assert_allclose(got, ref, atol=1e-5, err_msg=k)
    own = make_renderer(other.mj_model, "agentview", 16, 16)(want.data)[0]
    assert np.mean(np.abs(np.asarray(image, float) - np.asarray(own, float))) < 1.0
    # ... and differs from what the template task looks like (so the comparison can fail).
    first, _ = observe([x[0] for x in data.select(np.array([0]))], key)
    assert not np.allclose(first["object"], obs["object"], atol=1e-3)



def test_one_family_program_collects_every_task(tasks):
    """Two tasks of a family in one compiled recorded rollout: each episode is its own task's."""
    from mjxbench.demos.collect import CollectConfig
    from mjxbench.demos.corpus import FamilyCollector
    from mjxbench.demos.expert import ExpertConfig
    from mjxbench.eval.evaluator import rollout_keys

    family = by_family(tasks)["panda_stand"][:2]
    config = CollectConfig(max_steps=150, require="pickup")
    collector = FamilyCollector(family, ExpertConfig(), config)
    episodes, outcome = collector.round(0)
    assert [t for t, _, _ in episodes] == [0, 1]
    assert np.all(outcome["pickup"]), outcome["pickup"]
    for t, index, episode in episodes:
        assert episode is not None and episode.length > 1
        # Step 0 is task t's own reset from that rollout's placement key (reset takes split(key, 3)[0]).
        key = jax.random.split(rollout_keys(config.seed, np.array([index]), config.purpose)[0], 3)[0]
        own = jax.jit(PanelEnv(family[t], action_space="ee_delta").reset)(key)
        np.testing.assert_allclose(episode["obs/object"][0], np.asarray(own.obs["object"]), atol=1e-5)
