import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mjxbench.demos import dataset as ds_mod
from mjxbench.demos.dataset import (
    FIELDS,
    Dataset,
    Episode,
    EpisodeFileError,
    EpisodeWriter,
    load_episode,
)
from mjxbench.demos.export import LeRobotExportConfig, export_lerobot, export_rlds
from mjxbench.provenance import provenance

N_JOINTS = 7
SCENE = "desk"
CONFIG = {"perturbation": {"panel_xy": 0.05}, "ctrl_dt": 0.05, "expert": "waypoint"}


def make_episode(
    seed: int, t: int = 20, images: bool = True, instruction: str = "pick up the panel"
) -> Episode:
    rng = np.random.default_rng(seed)

    def blocky(n, size):  # random but compressible: 4x4 colour blocks, so video error stays small
        small = rng.integers(0, 256, size=(n, 4, 4, 3), dtype=np.uint8)
        return np.repeat(np.repeat(small, size // 4, axis=1), size // 4, axis=2)

    arrays = {
        "obs/force": rng.normal(size=(t, 6)).astype(np.float32),
        "obs/joints": rng.normal(size=(t, 2 * N_JOINTS)).astype(np.float32),
        "obs/object": rng.normal(size=(t, 7)).astype(np.float32),
        "obs/ee": rng.normal(size=(t, 7)),  # float64 on purpose: stored as float32
        "obs/suction": np.stack([np.arange(t) > t // 4, np.arange(t) > t // 3], 1).astype(np.float32),
        "obs/target": rng.normal(size=(t, 7)).astype(np.float32),
        "action/joint_delta": rng.integers(0, 2 * N_JOINTS + 3, size=t),
        "action/ee_delta": rng.uniform(-1, 1, size=(t, 7)).astype(np.float32),
        "stage/pickup": np.arange(t) > t // 3,
        "stage/place": np.arange(t) > t // 2,
        "stage/align": np.arange(t) > 2 * t // 3,
    }
    if images:
        arrays["images/agent"] = blocky(t, 32)
        arrays["images/wrist"] = blocky(t, 16)
    return Episode(
        arrays=arrays,
        instruction=instruction,
        scene=SCENE,
        seed=seed,
        success={"pickup": True, "place": seed % 2 == 0, "align": seed % 4 == 0},
        n_joints=N_JOINTS,
        scene_config={"panel_xy": [0.1 * seed, -0.2], "friction": 0.8},
    )


def assert_same(a: Episode, b: Episode):
    assert set(a.arrays) == set(b.arrays)
    for k in a.arrays:
        assert a[k].dtype == b[k].dtype == FIELDS[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert a.metadata() == b.metadata()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("store")
    episodes = [
        make_episode(s, t=t, instruction=i)
        for s, t, i in [
            (0, 20, "pick up the panel"),
            (1, 17, "place the panel"),
            (2, 23, "pick up the panel"),
            (3, 20, "place the panel"),
            (4, 18, "pick up the panel"),
        ]
    ]
    with EpisodeWriter(path, SCENE, CONFIG) as w:
        for ep in episodes:
            w.write(ep)
    return path, episodes


def test_round_trip(store):
    path, episodes = store
    d = Dataset(path)
    assert len(d) == 5 and d.indices == (0, 1, 2, 3, 4)
    assert d.lengths == (20, 17, 23, 20, 18)
    assert d.scene == SCENE and d.config == CONFIG
    for want, got in zip(episodes, d, strict=True):
        assert_same(want, got)
    assert_same(episodes[-1], d[-1])
    assert_same(episodes[2], load_episode(path / "episode_000002.npz"))
    np.testing.assert_array_equal(
        d.arrays("obs/joints"), np.concatenate([e["obs/joints"] for e in episodes])
    )
    assert d.arrays("images/wrist").shape == (98, 16, 16, 3)
    meta = json.loads((path / "meta.json").read_text())
    assert (
        meta["count"] == 5
        and meta["scene"] == SCENE
        and meta["schema_version"] == ds_mod.SCHEMA_VERSION
    )
    lines = (path / "index.jsonl").read_text().splitlines()
    assert [json.loads(line)["index"] for line in lines] == [0, 1, 2, 3, 4]
    with np.load(path / "episode_000000.npz") as z:  # checksum recorded in the file too
        assert str(z["__sha256__"]) == json.loads(lines[0])["sha256"]


def test_partial_load_reads_only_requested_and_required(store):
    path, episodes = store
    ep = Dataset(path).load(1, ["images/agent"])
    assert "images/agent" in ep.arrays and "images/wrist" not in ep.arrays
    np.testing.assert_array_equal(ep["images/agent"], episodes[1]["images/agent"])
    with pytest.raises(KeyError, match="unknown fields"):
        load_episode(path / "episode_000001.npz", ["obs/nope"])


def test_episode_validation_errors():
    good = make_episode(0, images=False)
    arrays = dict(good.arrays)
    with pytest.raises(ValueError, match=r"'obs/joints' must have shape \(T, 14\).*n_joints=7"):
        Episode(**{**_kw(good), "arrays": {**arrays, "obs/joints": np.zeros((20, 12))}})
    with pytest.raises(ValueError, match=r"missing required fields \['obs/force'\]"):
        Episode(**{**_kw(good), "arrays": {k: v for k, v in arrays.items() if k != "obs/force"}})
    with pytest.raises(ValueError, match="length T=20"):
        Episode(**{**_kw(good), "arrays": {**arrays, "obs/ee": np.zeros((19, 7))}})
    with pytest.raises(TypeError, match="'images/agent' must have a uint8 dtype"):
        Episode(**{**_kw(good), "arrays": {**arrays, "images/agent": np.zeros((20, 8, 8, 3))}})
    with pytest.raises(TypeError, match="'action/joint_delta' must have a int dtype"):
        Episode(**{**_kw(good), "arrays": {**arrays, "action/joint_delta": np.zeros(20)}})
    with pytest.raises(ValueError, match="unknown episode fields"):
        Episode(**{**_kw(good), "arrays": {**arrays, "obs/extra": np.zeros((20, 1))}})
    with pytest.raises(TypeError, match="success must be a dict of str -> bool"):
        Episode(**{**_kw(good), "success": {"pickup": 1}})
    again = dataclasses.replace(good, seed=5)  # read-only mappings pass validation again
    assert again.seed == 5 and again.scene_config == good.scene_config
    with pytest.raises(TypeError, match="config must be a dict or dataclass"):
        EpisodeWriter(Path("/nonexistent/never-created"), SCENE, [1, 2])


def _kw(ep: Episode) -> dict:
    return {"arrays": dict(ep.arrays), **ep.metadata()}


def test_resume_after_crash(tmp_path, monkeypatch):
    with EpisodeWriter(tmp_path, SCENE, CONFIG) as w:
        w.write(make_episode(0))
        w.write(make_episode(1))

        def crash(entry):
            raise KeyboardInterrupt("killed after os.replace, before the index line")

        monkeypatch.setattr(w, "_append_index", crash)
        with pytest.raises(KeyboardInterrupt):
            w.write(make_episode(2))
    assert (tmp_path / "episode_000002.npz").exists()  # on disk, but never committed
    # A temp file from a write killed mid-savez, and an index line cut short.
    real = (tmp_path / "episode_000001.npz").read_bytes()
    (tmp_path / "episode_000003.npz.x1y2.tmp").write_bytes(real[: len(real) // 2])
    with open(tmp_path / "index.jsonl", "ab") as f:
        f.write(b'{"index": 3, "file": "episode_0')

    d = Dataset(tmp_path)  # a reader accepts only committed episodes
    assert len(d) == 2 and d.indices == (0, 1)

    with EpisodeWriter(tmp_path, SCENE, CONFIG) as w:
        assert w.completed == [0, 1] and w.next_index == 2
        assert not (tmp_path / "episode_000002.npz").exists()
        assert not list(tmp_path.glob("*.tmp"))
        assert (tmp_path / "index.jsonl").read_bytes().endswith(b"\n")
        redo = make_episode(22)
        assert w.write(redo) == 2
        assert w.write(make_episode(3)) == 3
    d = Dataset(tmp_path)
    assert d.indices == (0, 1, 2, 3)
    assert_same(d[2], redo)
    assert json.loads((tmp_path / "meta.json").read_text())["count"] == 4


def test_reopen_with_other_setup_raises(store):
    path, _ = store
    with pytest.raises(ValueError, match="scene: store has 'desk', writer got 'ground'"):
        EpisodeWriter(path, "ground", CONFIG)
    with pytest.raises(ValueError, match=r"config differs in ctrl_dt: 0.05 -> 0.02"):
        EpisodeWriter(path, SCENE, {**CONFIG, "ctrl_dt": 0.02})
    with EpisodeWriter(path, SCENE, CONFIG) as w:  # same setup resumes; lock released after errors
        assert w.next_index == 5
        with pytest.raises(RuntimeError, match="another EpisodeWriter"):
            EpisodeWriter(path, SCENE, CONFIG)
        with pytest.raises(ValueError, match="differ from the store's"):
            w.write(make_episode(9, images=False))
        with pytest.raises(ValueError, match="does not match the store's scene"):
            w.write(Episode(**{**_kw(make_episode(9)), "scene": "ground"}))


def test_provenance_is_recorded_per_session_and_is_not_the_resume_key(store, tmp_path):
    """How a store was collected is provenance, not config: one written 2 at a time resumes 3 at a
    time. meta.json keeps both: one entry per session that committed episodes, in order, each with
    the index of its first episode (episode i: the last entry with first_index <= i)."""
    with EpisodeWriter(tmp_path, SCENE, CONFIG, provenance=provenance({"batch_size": 2})) as w:
        w.write(make_episode(0, images=False))
        w.write(make_episode(1, images=False))
    with EpisodeWriter(tmp_path, SCENE, CONFIG, provenance=provenance({"batch_size": 3})) as w:
        assert w.completed == [0, 1]
        w.write(make_episode(2, images=False))
    with EpisodeWriter(tmp_path, SCENE, CONFIG, provenance=provenance({"batch_size": 4})):
        pass  # a session that commits nothing records nothing
    d = Dataset(tmp_path)
    assert len(d) == 3 and d.config == CONFIG
    assert [(p["first_index"], p["config"]["batch_size"]) for p in d.provenance] == [(0, 2), (2, 3)]
    assert d.provenance[0]["platform"]["device_count"] >= 1 and d.provenance[0]["git_rev"]
    assert json.loads((tmp_path / "meta.json").read_text())["provenance"] == list(d.provenance)
    # A store without provenance (written before it existed, or by a writer given none) still reads.
    path, _ = store
    assert "provenance" not in json.loads((path / "meta.json").read_text())
    assert Dataset(path).provenance == ()


def _fresh(tmp_path, n=2):
    with EpisodeWriter(tmp_path, SCENE, CONFIG) as w:
        for s in range(n):
            w.write(make_episode(s))
    return Dataset(tmp_path)


def test_truncated_file_error_names_file(tmp_path):
    d = _fresh(tmp_path)
    p = tmp_path / "episode_000001.npz"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(EpisodeFileError, match=r"episode_000001\.npz is truncated"):
        d[1]
    with pytest.raises(EpisodeFileError, match=r"episode_000001\.npz"):
        list(d)
    assert_same(d[0], make_episode(0))  # the others still load


def _rewrite(path, change):
    """Re-save an episode file with `change(members)` applied, keeping everything else."""
    with np.load(path) as z:
        members = {k: z[k] for k in z.files}
    change(members)
    with open(path, "wb") as f:
        np.savez_compressed(f, **members)


def test_checksum_mismatch_errors(tmp_path):
    d = _fresh(tmp_path, n=3)
    p1 = tmp_path / "episode_000001.npz"

    def bump(m):
        m["obs/force"] = m["obs/force"] + 1.0

    _rewrite(p1, bump)
    with pytest.raises(
        EpisodeFileError, match=r"episode_000001\.npz: checksum mismatch for field 'obs/force'"
    ):
        d[1]

    def edit_meta(m):
        meta = json.loads(str(m["__meta__"]))
        meta["seed"] = 1234
        m["__meta__"] = np.array(json.dumps(meta, sort_keys=True))

    p2 = tmp_path / "episode_000002.npz"
    _rewrite(p2, edit_meta)
    with pytest.raises(
        EpisodeFileError, match=r"episode_000002\.npz: checksum mismatch in metadata"
    ):
        d[2]

    (tmp_path / "episode_000002.npz").write_bytes((tmp_path / "episode_000000.npz").read_bytes())
    with pytest.raises(
        EpisodeFileError, match=r"episode_000002\.npz: checksum \w+ does not match the index"
    ):
        d[2]

    # Flipping bytes inside the compressed stream is caught by zip's CRC or by the checksum.
    data = bytearray((tmp_path / "episode_000000.npz").read_bytes())
    data[len(data) // 3] ^= 0xFF
    (tmp_path / "episode_000000.npz").write_bytes(bytes(data))
    with pytest.raises(EpisodeFileError, match=r"episode_000000\.npz"):
        d[0]


def test_missing_and_schema_mismatched_files(tmp_path):
    d = _fresh(tmp_path, n=2)
    os.remove(tmp_path / "episode_000000.npz")
    with pytest.raises(
        FileNotFoundError,
        match=r"episode 0 is in .*index\.jsonl but its file .*episode_000000\.npz is missing",
    ):
        d[0]

    p = tmp_path / "episode_000001.npz"

    def old_schema(m):
        meta = json.loads(str(m["__meta__"]))
        meta["schema_version"] = 99
        text = json.dumps(meta, sort_keys=True)
        m["__meta__"] = np.array(text)
        m["__sha256__"] = np.array(ds_mod.hashlib.sha256(text.encode()).hexdigest())

    _rewrite(p, old_schema)
    with pytest.raises(EpisodeFileError, match=r"episode_000001\.npz has schema_version 99"):
        load_episode(p)

    bare = tmp_path / "plain.npz"
    np.savez(bare, x=np.zeros(3))
    with pytest.raises(EpisodeFileError, match=r"plain\.npz is not an mjxbench episode file"):
        load_episode(bare)
    with pytest.raises(FileNotFoundError, match=r"nowhere/meta\.json does not exist"):
        Dataset(tmp_path / "nowhere")


def test_store_of_an_older_schema_is_refused_with_the_fix(tmp_path):
    with EpisodeWriter(tmp_path / "old", SCENE, CONFIG) as w:
        w.write(make_episode(0, images=False))
    meta = json.loads((tmp_path / "old" / "meta.json").read_text())
    (tmp_path / "old" / "meta.json").write_text(json.dumps({**meta, "schema_version": 1}))
    # Names what changed since v1 and how to get a readable store, for readers and writers alike.
    want = r"schema_version 1, this code reads 2 \(since then: v2: obs/suction and obs/target.*re-collect"
    with pytest.raises(EpisodeFileError, match=want):
        Dataset(tmp_path / "old")
    with pytest.raises(EpisodeFileError, match=want):
        EpisodeWriter(tmp_path / "old", SCENE, CONFIG)


def test_corrupt_index_line_names_line(tmp_path):
    _fresh(tmp_path, n=2)
    lines = (tmp_path / "index.jsonl").read_text().splitlines()
    (tmp_path / "index.jsonl").write_text(lines[0] + "\n" + "{not json\n")
    with pytest.raises(EpisodeFileError, match=r"index\.jsonl line 2 is corrupt"):
        Dataset(tmp_path)
    (tmp_path / "index.jsonl").write_text(lines[0] + "\n")
    with pytest.raises(EpisodeFileError, match="lost committed episodes"):
        Dataset(tmp_path)  # meta.json counts 2


def test_split_reproducible_and_disjoint(store):
    path, _ = store
    d = Dataset(path)
    train, val = d.split(0.4, seed=3)
    train2, val2 = d.split(0.4, seed=3)
    assert train.indices == train2.indices and val.indices == val2.indices
    assert len(val) == 2 and len(train) == 3
    assert set(train.indices).isdisjoint(val.indices)
    assert set(train.indices) | set(val.indices) == set(d.indices)
    assert {d.split(0.4, seed=s)[1].indices for s in range(10)} != {val.indices}  # seed matters
    assert_same(val[0], d[val.indices[0]])
    assert d.split(0.0)[1].indices == () and len(d.split(0.01)[1]) == 1
    with pytest.raises(ValueError, match=r"val_fraction must be in \[0, 1\)"):
        d.split(1.0)
    with pytest.raises(ValueError, match="leaves no training episode"):
        val.split(0.9)  # 2 episodes: round(1.8) = 2 for val


def test_arrays_errors(tmp_path):
    with EpisodeWriter(tmp_path, SCENE, CONFIG) as w:
        w.write(make_episode(0, images=False))
    d = Dataset(tmp_path)
    with pytest.raises(KeyError, match="'images/agent' is absent from episodes"):
        d.arrays("images/agent")
    with pytest.raises(KeyError, match="unknown field 'obs/q'"):
        d.arrays("obs/q")


# ---------------------------------------------------------------- exports


def test_export_lerobot_reads_back(store, tmp_path):
    import imageio_ffmpeg

    path, episodes = store
    d = Dataset(path)
    cfg = LeRobotExportConfig(fps=20)
    out = export_lerobot(d, tmp_path / "lerobot", cfg)
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert (
        info["total_episodes"] == 5
        and info["total_frames"] == sum(d.lengths)
        and info["total_tasks"] == 2
    )
    feats = info["features"]
    video_keys = sorted(k for k, f in feats.items() if f["dtype"] == "video")
    assert video_keys == ["observation.images.agent", "observation.images.wrist"]
    assert feats["observation.images.agent"]["shape"] == [32, 32, 3]
    assert feats["observation.state"]["shape"] == [2 * N_JOINTS + 7]
    assert len(feats["observation.state"]["names"]) == 2 * N_JOINTS + 7

    table = pq.read_table(out / info["data_path"].format(chunk_index=0, file_index=0))
    assert set(table.column_names) == {k for k, f in feats.items() if f["dtype"] != "video"}
    assert table.num_rows == info["total_frames"]
    for k in table.column_names:
        f = feats[k]
        col = table.column(k)
        if f["shape"] == [1]:
            assert np.dtype(col.type.to_pandas_dtype()) == np.dtype(f["dtype"]), k
        else:
            assert col.type.list_size == f["shape"][0], k
            assert np.dtype(col.type.value_type.to_pandas_dtype()) == np.dtype(f["dtype"]), k
    cols = table.to_pydict()
    np.testing.assert_array_equal(cols["index"], np.arange(table.num_rows))
    state = np.asarray(cols["observation.state"], dtype=np.float32)
    want = np.concatenate(
        [np.concatenate([e["obs/joints"], e["obs/ee"]], 1) for e in episodes]
    ).astype(np.float32)
    np.testing.assert_array_equal(state, want)
    np.testing.assert_array_equal(
        np.asarray(cols["action"], np.float32),
        np.concatenate([e["action/ee_delta"] for e in episodes]),
    )
    # The recorded suction state and target pose travel as their own columns.
    assert feats["observation.suction"]["names"] == ["suction_cmd", "attached"]
    assert feats["observation.target"]["shape"] == [7]
    for col, key in (("observation.suction", "obs/suction"), ("observation.target", "obs/target")):
        np.testing.assert_array_equal(
            np.asarray(cols[col], np.float32), np.concatenate([e[key] for e in episodes])
        )

    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == [0, 1, 2, 3, 4]
    ep_index = np.asarray(cols["episode_index"])
    frame_index = np.asarray(cols["frame_index"])
    for e, src in zip(eps, episodes, strict=True):
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        assert hi - lo == e["length"] == src.length
        assert np.all(ep_index[lo:hi] == e["episode_index"]) and np.array_equal(
            frame_index[lo:hi], np.arange(hi - lo)
        )
        np.testing.assert_allclose(
            np.asarray(cols["timestamp"][lo:hi]), np.arange(hi - lo) / 20, atol=1e-6
        )
        assert e["tasks"] == [src.instruction]
        assert e["stats/action/count"] == [src.length]

    tasks = pq.read_table(out / "meta/tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0, 1], "task": ["pick up the panel", "place the panel"]}
    task_of = dict(zip(tasks["task"], tasks["task_index"], strict=True))
    for e, src in zip(eps, episodes, strict=True):
        assert set(
            np.asarray(cols["task_index"])[e["dataset_from_index"] : e["dataset_to_index"]]
        ) == {task_of[src.instruction]}

    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(feats)
    assert stats["observation.state"]["count"] == [info["total_frames"]]
    np.testing.assert_allclose(
        stats["action"]["mean"],
        want_mean := np.concatenate([e["action/ee_delta"] for e in episodes]).mean(0),
        rtol=1e-5,
    )
    assert (
        np.array(stats["observation.images.agent"]["mean"]).shape == (3, 1, 1)
        and len(want_mean) == 7
    )

    for vkey, cam in [
        ("observation.images.agent", "images/agent"),
        ("observation.images.wrist", "images/wrist"),
    ]:
        video = out / info["video_path"].format(video_key=vkey, chunk_index=0, file_index=0)
        reader = imageio_ffmpeg.read_frames(str(video))
        meta = next(reader)
        h, w = feats[vkey]["shape"][:2]
        assert tuple(meta["size"]) == (w, h) and meta["fps"] == 20
        frames = np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader])
        assert len(frames) == info["total_frames"]
        for e, src in zip(eps, episodes, strict=True):
            start = round(e[f"videos/{vkey}/from_timestamp"] * 20)
            assert round(e[f"videos/{vkey}/to_timestamp"] * 20) - start == src.length
            err = np.abs(
                frames[start : start + src.length].astype(int) - src[cam].astype(int)
            ).mean()
            assert err < 12, (vkey, err)  # lossy H.264, but the right frames in the right place


def test_lerobot_tasks_parquet_has_pandas_index(store, tmp_path):
    pd = pytest.importorskip("pandas")
    path, _ = store
    out = export_lerobot(
        Dataset(path), tmp_path / "lr", LeRobotExportConfig(action_key="action/joint_delta")
    )
    tasks = pd.read_parquet(out / "meta/tasks.parquet")
    assert tasks.index.name == "task" and int(tasks.loc["place the panel"].task_index) == 1
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["action"] == {"dtype": "int64", "shape": [1], "names": None}


def test_export_lerobot_input_errors(store, tmp_path):
    path, _ = store
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(FileExistsError, match="is not empty"):
        export_lerobot(Dataset(path), tmp_path / "full")
    with pytest.raises(ValueError, match="state_keys must be obs/"):
        LeRobotExportConfig(state_keys=("action/ee_delta",))
    with pytest.raises(ValueError, match="action_key must be one of"):
        LeRobotExportConfig(action_key="obs/ee")


def test_export_rlds_round_trip(store, tmp_path):
    tfds = pytest.importorskip("tensorflow_datasets")
    path, episodes = store
    train, val = Dataset(path).split(0.4, seed=0)
    builder_dir = export_rlds({"train": train, "val": val}, tmp_path / "rlds", success_key="place")
    builder = tfds.builder_from_directory(str(builder_dir))
    assert (
        builder.info.splits["train"].num_examples == 3
        and builder.info.splits["val"].num_examples == 2
    )
    for split, view in [("train", train), ("val", val)]:
        got = list(tfds.as_numpy(builder.as_dataset(split=split)))
        by_index = {int(g["episode_metadata"]["episode_index"]): g for g in got}
        assert sorted(by_index) == sorted(view.indices)
        for idx in view.indices:
            src, g = episodes[idx], by_index[idx]
            steps = list(g["steps"])  # a nested tf.data.Dataset, as RLDS readers expect
            t = src.length
            assert len(steps) == t
            obs = {
                k: np.stack([s["observation"][k] for s in steps]) for k in steps[0]["observation"]
            }
            np.testing.assert_array_equal(obs["image"], src["images/agent"])
            np.testing.assert_array_equal(obs["wrist_image"], src["images/wrist"])
            np.testing.assert_array_equal(obs["joints"], src["obs/joints"])
            np.testing.assert_array_equal(
                np.stack([s["action"] for s in steps]), src["action/ee_delta"]
            )
            np.testing.assert_array_equal([s["stage"]["place"] for s in steps], src["stage/place"])
            assert [bool(s["is_first"]) for s in steps] == [True] + [False] * (t - 1)
            assert [bool(s["is_last"]) for s in steps] == [False] * (t - 1) + [True]
            reward = [float(s["reward"]) for s in steps]
            assert reward == [0.0] * (t - 1) + [float(src.success["place"])]
            assert bool(steps[-1]["is_terminal"]) == src.success["place"]
            assert steps[0]["language_instruction"].decode() == src.instruction
            assert json.loads(g["episode_metadata"]["scene_config"]) == dict(src.scene_config)
            assert int(g["episode_metadata"]["seed"]) == src.seed
