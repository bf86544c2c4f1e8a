"""LeRobot-format import (guardvla/data/lerobot.py) on small data sets written here in the LeRobot layouts."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from guardvla import constants as K  # noqa: E402
from guardvla.config import GuardVLAError  # noqa: E402
from guardvla.data import format as F  # noqa: E402
from guardvla.data.lerobot import import_lerobot  # noqa: E402
from guardvla.data.loader import ChunkDataset  # noqa: E402
from guardvla.run.pipeline import ensure_dataset  # noqa: E402
from guardvla.run.presets import get_preset  # noqa: E402

TASKS = ["pick up the black bowl next to the plate and place it on the plate",
         "pick up the black bowl on the stove and place it on the plate"]


def _png(seed: int, side: int = 32) -> bytes:
    from PIL import Image

    a = np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)
    a[:8, :8] = (255, 0, 0)  # a marker at the top-left corner, to check orientation
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def _episode_rows(ep: int, task: int, length: int, start: int) -> dict:
    rng = np.random.default_rng(ep)
    state = rng.normal(size=(length, 8)).astype(np.float32)
    return {"image": [{"bytes": _png(100 * ep + t), "path": None} for t in range(length)],
            "wrist_image": [{"bytes": _png(100 * ep + t + 50), "path": None} for t in range(length)],
            "state": state.tolist(), "actions": rng.uniform(-1, 1, (length, 7)).astype(np.float32).tolist(),
            "timestamp": [t / 10 for t in range(length)], "frame_index": list(range(length)),
            "episode_index": [ep] * length, "index": list(range(start, start + length)),
            "task_index": [task] * length}


def _write(root: Path, version: str = "v2.1", video: bool = False) -> dict:
    """Three episodes over two tasks; v2.1: one parquet file per episode, tasks.jsonl; v3.0: one file, shuffled
    rows, tasks.parquet."""
    (root / "meta").mkdir(parents=True)
    img = {"dtype": "video" if video else "image", "shape": [32, 32, 3], "names": ["height", "width", "channel"]}
    info = {"codebase_version": version, "robot_type": "panda", "fps": 10,
            "features": {"image": img, "wrist_image": img, "state": {"dtype": "float32", "shape": [8]},
                         "actions": {"dtype": "float32", "shape": [7]}}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    eps = [(0, 1, 5), (1, 0, 4), (2, 1, 6)]
    rows, start = [], 0
    for ep, task, n in eps:
        rows.append(_episode_rows(ep, task, n, start))
        start += n
    if version.startswith("v2"):
        (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                           for i, t in enumerate(TASKS)))
        for (ep, _, _), r in zip(eps, rows):
            p = root / "data" / "chunk-000" / f"episode_{ep:06d}.parquet"
            p.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(r), p)
    else:
        pq.write_table(pa.table({"task_index": [0, 1], "task": TASKS}), root / "meta" / "tasks.parquet")
        merged = {k: sum((r[k] for r in rows), []) for k in rows[0]}
        perm = np.random.default_rng(0).permutation(len(merged["index"]))  # frames out of order
        merged = {k: [v[i] for i in perm] for k, v in merged.items()}
        p = root / "data" / "chunk-000" / "file-000.parquet"
        p.parent.mkdir(parents=True)
        pq.write_table(pa.table(merged), p)
    return {ep: r for (ep, _, _), r in zip(eps, rows)}


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_import_layouts_into_the_dataset_format(tmp_path, version):
    rows = _write(tmp_path / "src", version)
    names = {TASKS[0]: "spatial-0", TASKS[1].upper(): "spatial-1"}  # matching ignores case
    out = import_lerobot(tmp_path / "src", tmp_path / "out", image_size=16, task_names=names)
    meta = F.load_meta(out)
    assert meta.tasks == ("spatial-0", "spatial-1") and meta.instructions == tuple(TASKS) and meta.fps == 10
    assert [p.name for p in F.list_episodes(out, "spatial-1")] == ["ep_00000.npz", "ep_00001.npz"]
    ep = F.read_episode(F.episode_path(out, "spatial-1", 1))  # the second episode of task 1: episode 2
    src = rows[2]
    assert ep[K.THIRD_PERSON].shape == (6, 16, 16, 3) and ep[K.WRIST].shape == (6, 16, 16, 3)
    state = np.asarray(src["state"], dtype=np.float32)
    np.testing.assert_allclose(ep[K.PROPRIO], np.c_[state[:, :3], state[:, 6] - state[:, 7]], rtol=1e-6)
    np.testing.assert_allclose(ep[K.ACTION], np.asarray(src["actions"], dtype=np.float32))
    assert ep[K.TASK_ID] == 1 and ep[K.INSTRUCTION] == TASKS[1]
    assert tuple(ep[K.THIRD_PERSON][0, 1, 1]) == (255, 0, 0)  # the corner marker stays top-left (no flip)
    ds = ChunkDataset(out, chunk_size=4)
    assert ds.num_episodes == 3 and len(ds) == 15


def test_import_resumes_and_refuses_bad_input(tmp_path):
    _write(tmp_path / "src")
    out = import_lerobot(tmp_path / "src", tmp_path / "out", image_size=16, max_episodes=2)
    assert len(F.list_episodes(out)) == 2
    first = F.list_episodes(out)[0]
    stamp = first.stat().st_mtime_ns
    import_lerobot(tmp_path / "src", out, image_size=16)  # resumes: the third episode, nothing rewritten
    assert len(F.list_episodes(out)) == 3 and first.stat().st_mtime_ns == stamp
    assert [t for t in F.load_meta(out).tasks] == ["task-0", "task-1"]
    flipped = import_lerobot(tmp_path / "src", tmp_path / "flip", image_size=16, rotate180=True)
    a = F.read_episode(F.list_episodes(out)[0])[K.THIRD_PERSON]
    b = F.read_episode(F.list_episodes(flipped)[0])[K.THIRD_PERSON]
    np.testing.assert_array_equal(a[:, ::-1, ::-1], b)
    with pytest.raises(GuardVLAError, match="different dataset"):
        import_lerobot(tmp_path / "src", out, image_size=32)
    with pytest.raises(GuardVLAError, match="not a LeRobot data set"):
        import_lerobot(tmp_path / "nothing", tmp_path / "o2")
    with pytest.raises(GuardVLAError, match="no column for 'image_wrist'"):
        import_lerobot(tmp_path / "src", tmp_path / "o3", columns={K.WRIST: "nope"})
    with pytest.raises(GuardVLAError, match="not one of the given tasks"):
        import_lerobot(tmp_path / "src", tmp_path / "o4", task_names={TASKS[0]: "spatial-0"})
    with pytest.raises(GuardVLAError, match=r"state is 8-D.*--state-map|--state-map '0,1' has 2 terms"):
        import_lerobot(tmp_path / "src", tmp_path / "o5", state_map="0,1")
    with pytest.raises(GuardVLAError, match="--action-map uses column 9, the action has 7"):
        import_lerobot(tmp_path / "src", tmp_path / "o6", action_map="0,1,2,3,4,5,9")
    _write(tmp_path / "vid", video=True)  # video features, but no video files
    with pytest.raises(GuardVLAError, match="video_path"):
        import_lerobot(tmp_path / "vid", tmp_path / "o7")


def test_maps_take_any_width_onto_the_proprio_and_the_action():
    from guardvla.data.lerobot import apply_map, default_map, parse_map

    x = np.arange(12, dtype=np.float32).reshape(2, 6)
    got = apply_map(x, parse_map("5,0,3-1,=0.5", "state"), "state")
    np.testing.assert_allclose(got, [[5, 0, 2, 0.5], [11, 6, 2, 0.5]])
    assert default_map("state", 8) == "0,1,2,6-7" and default_map("action", 7) == "0,1,2,3,4,5,6"
    with pytest.raises(GuardVLAError, match="the data set's action is 6-D; map it with --action-map"):
        default_map("action", 6)
    with pytest.raises(GuardVLAError, match="term 'x' is not an index"):
        parse_map("0,1,2,x", "state")


def test_cli_data_import(tmp_path):
    from guardvla.cli.main import main

    _write(tmp_path / "src")
    assert main(["data-import", str(tmp_path / "src"), "--out", str(tmp_path / "out"), "--image-size", "16"]) == 0
    assert len(F.list_episodes(tmp_path / "out")) == 3
    assert main(["data-import", str(tmp_path / "src"), "--out", str(tmp_path / "o"), "--map", "bad"]) == 2


@pytest.mark.parametrize("preset", ["smoke", pytest.param("quick", marks=pytest.mark.slow)])
def test_a_lerobot_video_data_set_goes_through_the_whole_method(preset, tiny_dataset, smoke_cfg, tmp_path):
    """The preset's demonstrations written as LeRobot v3.0 (AV1) and v2.1 (H.264) video data sets, imported
    (tasks named by instruction after the env's), two training steps on each; then the v3.0 import protected end
    to end from the CLI with --dataset: protect, co-train, calibrate and verify all read the user's data. On the
    smoke preset (CI, seconds) the decision is only read; on quick (``pytest -m slow``, minutes) the watermarked
    model must be COPY and a held-out clean one UNWATERMARKED."""
    pytest.importorskip("av")
    from guardvla.cli.main import main
    from guardvla.data.lerobot_export import export_lerobot

    run = ["--preset", preset, "--set", f"output_dir={tmp_path / 'runs'}", "--set", f"cache_dir={tmp_path / 'cache'}",
           "--no-progress"]
    cfg = dataclasses.replace(get_preset(preset), output_dir=str(tmp_path / "runs"), cache_dir=str(tmp_path / "cache"))
    dataset = tiny_dataset if preset == "smoke" else ensure_dataset(cfg, progress=False)
    size, tasks = str(cfg.env.image_size), ",".join(cfg.env.tasks)
    source = F.read_episode(F.list_episodes(dataset)[-1])
    imported = {}
    for version, codec in (("v3.0", "libsvtav1"), ("v2.1", "libx264")):
        src = export_lerobot(dataset, tmp_path / f"lerobot-{version}", version, video=True, codec=codec)
        out = tmp_path / f"imported-{version}"
        assert main(["data-import", str(src), "--out", str(out), "--backend", "metaworld", "--tasks", tasks,
                     "--image-size", size]) == 0
        meta = F.load_meta(out)
        assert meta.tasks == F.load_meta(dataset).tasks and meta.backend == "metaworld"
        assert len(F.list_episodes(out)) == len(F.list_episodes(dataset))
        back = F.read_episode(F.list_episodes(out)[-1])
        np.testing.assert_allclose(back[K.ACTION], source[K.ACTION], rtol=1e-6)
        assert back[K.THIRD_PERSON].shape == source[K.THIRD_PERSON].shape
        assert np.abs(back[K.THIRD_PERSON].astype(int) - source[K.THIRD_PERSON]).mean() < 8  # lossy, same frames
        assert main(["train", *run, "--name", f"import-{version}", "--dataset", str(out), "--from-scratch",
                     "--set", "train.steps=2", "--set", "train.save_every=1"]) == 0
        imported[version] = out
    users = ["--dataset", str(imported["v3.0"]), "--name", "users-data"]
    assert main(["protect", *run, *users, "--all"]) == 0
    runs = tmp_path / "runs" / "users-data"
    assert json.loads((runs / "protect.json").read_text())["dataset"] == str(imported["v3.0"])
    assert main(["cotrain", *run, "--name", "users-data", "--dataset", str(imported["v2.1"])]) == 2  # another one
    assert main(["cotrain", *run, "--name", "users-data"]) == 0  # none given: protect's
    assert main(["calibrate", *run, *users]) == 0
    verdicts = {}
    for model in ("watermarked", "heldout-clean-1"):
        assert main(["verify", *run, *users, "--suspect", str(runs / "models" / model / "final"),
                     "--key", str(runs / "key"), "--no-log", "--out", str(tmp_path / model)]) == 0
        verdicts[model] = json.loads((tmp_path / model / "result.json").read_text())["decision"]
    if preset == "smoke":
        assert set(verdicts.values()) <= {"COPY", "UNWATERMARKED", "CRASHED"}
    else:
        assert verdicts == {"watermarked": "COPY", "heldout-clean-1": "UNWATERMARKED"}, verdicts
    assert main(["protect", *run, "--dataset", str(tmp_path / "nothing"), "--name", "x"]) == 2


def test_data_shorter_than_its_metadata_or_with_gaps_is_refused_with_the_numbers(tmp_path):
    _write(tmp_path / "src")
    (tmp_path / "src" / "meta" / "episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": e, "tasks": [TASKS[t]], "length": n}) + "\n"
        for e, t, n in [(0, 1, 5), (1, 0, 9), (2, 1, 6)]))  # episode 1 has 4 rows, its metadata says 9
    with pytest.raises(GuardVLAError, match="episode 1 has 4 rows under data/, but its metadata says 9 frames"):
        import_lerobot(tmp_path / "src", tmp_path / "o1", image_size=16)
    _write(tmp_path / "gap")
    p = tmp_path / "gap" / "data" / "chunk-000" / "episode_000002.parquet"
    t = pq.read_table(p).to_pydict()
    t["frame_index"][3] = 9  # a frame missing, another out of range
    pq.write_table(pa.table(t), p)
    with pytest.raises(GuardVLAError, match=r"episode 2's frame_index is not 0..5"):
        import_lerobot(tmp_path / "gap", tmp_path / "o2", image_size=16)


def test_a_data_set_with_a_short_video_is_refused(tiny_dataset, tmp_path):
    pytest.importorskip("av")
    from guardvla.data.lerobot_export import export_lerobot
    from guardvla.data.video import decode_all, encode

    src = export_lerobot(tiny_dataset, tmp_path / "lr", "v2.1", video=True, codec="libx264", max_episodes=2)
    video = sorted((src / "videos").rglob("*.mp4"))[-1]
    _, frames = decode_all(video, 0.0, 1e9)
    encode(video, frames[: len(frames) // 2], int(json.loads((src / "meta" / "info.json").read_text())["fps"]),
           codec="libx264")
    with pytest.raises(GuardVLAError, match=r"no frame at t=\d+\.\d+ s"):
        import_lerobot(src, tmp_path / "out", image_size=16, backend="metaworld")
