"""The LIBERO backend: task names (always), and with the libero extra installed the env and the expert (slow:
LIBERO's first env build takes seconds and an expert episode tens of seconds on CPU)."""

from __future__ import annotations

import numpy as np
import pytest

from guardvla.config import ConfigError


def test_task_names_and_suites():
    from guardvla.envs.libero.tasks import SUITES, parse_task, suite_tasks

    t = parse_task("spatial-3")
    assert (t.suite, t.index, t.benchmark_name, t.max_steps) == ("spatial", 3, "libero_spatial", 220)
    assert [SUITES[s][1] for s in ("spatial", "object", "goal", "10")] == [220, 280, 300, 520]
    assert suite_tasks("object")[-1] == "object-9"
    for bad in ("spatial-10", "kitchen-1", "spatial", "spatial-x"):
        with pytest.raises(ConfigError, match="unknown LIBERO task"):
            parse_task(bad)


def test_expert_benchmark_merges_shards_without_running_what_they_hold(tmp_path):
    """libero_experts.py --merge: the shards' tasks join the report (more inits win) and are not run again (no
    episode runs here: none is needed, and the libero extra may be missing)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    def shard(name, task, inits, ok):
        eps = [{"init": i, "success": ok, "steps": 9, "tried": 1, "planned": True} for i in range(inits)]
        (tmp_path / name).write_text(json.dumps({"benchmark": "libero_experts", "command": name, "per_task": {
            task: {"task": task, "success_rate": float(ok), "inits": inits, "episodes": eps}}}))
        return str(tmp_path / name)

    files = [shard("a", "spatial-0", 2, True), shard("b", "spatial-0", 1, False), shard("c", "object-1", 2, False)]
    script = Path(__file__).parents[1] / "benchmarks" / "libero_experts.py"
    out = tmp_path / "r.json"
    subprocess.run([sys.executable, str(script), "--suites", "spatial", "--tasks", "0", "--inits", "2",
                    "--out", str(out), "--merge", *files], check=True, capture_output=True, timeout=120)
    rec = json.loads(out.read_text())
    assert rec["overall"] == {"object": 0.0, "spatial": 1.0} and sorted(rec["per_task"]) == ["object-1", "spatial-0"]
    assert rec["measured"]["spatial"] == {"tasks": 1, "of": 10, "episodes": 2}
    assert [(m["command"], m["tasks"]) for m in rec["merged_from"]] == [("a", ["spatial-0"]), ("b", []),
                                                                       ("c", ["object-1"])]
    (tmp_path / "bad").write_text("{}")
    bad = subprocess.run([sys.executable, str(script), "--out", str(out), "--merge", str(tmp_path / "bad")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "not a libero_experts report" in bad.stderr


def test_libero_benchmark_records_a_stopped_call_and_refuses_another_run(tmp_path, monkeypatch):
    """libero_demo.py: a call stopped part-way is recorded (its minutes, not finished, no rows) and the next call
    adds its own; a report of other tasks or trials is refused (no LIBERO needed: the demo is replaced)."""
    import json

    from guardvla.cli.common import add_env_args, add_run_args, resolve
    from guardvla.config import GuardVLAError
    from guardvla.experiments import libero as L

    out = tmp_path / "l.json"
    args = ["--preset", "smoke", "--env", "libero", "--tasks", "spatial-0", "--set",
            f"output_dir={tmp_path / 'runs'}", "--no-progress"]

    def cfg_of(argv):
        import argparse

        p = argparse.ArgumentParser()
        add_run_args(p)
        add_env_args(p)
        return resolve(p.parse_args(argv))

    def stop(cfg, progress=True):
        raise KeyboardInterrupt

    monkeypatch.setattr(L, "run_demo", stop)
    for _ in range(2):
        with pytest.raises(KeyboardInterrupt):
            L.run(cfg_of(args), out, "libero_demo.py", progress=False)
    rec = json.loads(out.read_text())["runs"]["smoke"]
    assert [c["finished"] for c in rec["calls"]] == [False, False] and "models" not in rec
    assert rec["minutes"] == sum(c["minutes"] for c in rec["calls"]) and rec["tasks"] == ["spatial-0"]
    assert rec["suite"] == "spatial"
    with pytest.raises(GuardVLAError, match="holds another run"):
        L.run(cfg_of(args + ["--trials", "3"]), out, "libero_demo.py", progress=False)
    with pytest.raises(GuardVLAError, match="span the suites goal, spatial"):
        L.run(cfg_of(args[:5] + ["spatial-0,goal-1"] + args[6:]), out, "libero_demo.py", progress=False)

    def demo(cfg, progress=True):
        return {"models": [{"name": "watermarked", "role": "watermarked", "sr": 0.5, "wic": 0.9, "decision": "COPY",
                            "p_value": 1e-9, "log10_p": -9.0, "queries": 40}], "tau_sr": 0.1, "tau_wic": 0.5,
                "decision_rule": "exact", "alpha": 1e-3, "imprint_method": "keyed-head",
                "timings": {"total_minutes": 7.0}}

    monkeypatch.setattr(L, "run_demo", demo)  # a second suite's run is filed beside the first
    L.run(cfg_of(args[:5] + ["object-1"] + args[6:] + ["--name", "smoke-object"]), out, "x", progress=False)
    assert json.loads(out.read_text())["command"] == "x"  # the file names the script that writes it
    runs = json.loads(out.read_text())["runs"]
    assert sorted(runs) == ["smoke", "smoke-object"] and runs["smoke-object"]["suite"] == "object"
    assert runs["smoke-object"]["models"][0]["p_value"] == 1e-9 and "queries" not in runs["smoke-object"]["models"][0]
    assert "LIBERO-Object" in L.table(json.loads(out.read_text())) and "7 min" in L.table(json.loads(out.read_text()))


def test_a_one_run_libero_report_is_filed_under_its_run_name(tmp_path):
    """libero.json of the older layout (one run at the top level) keeps its rows when the next run is filed."""
    import json

    from guardvla.experiments import libero as L

    old = {"benchmark": "libero", "command": "c", "machine": {"cpu_count": 2}, "run": "runs/libero",
           "tasks": ["spatial-0"], "rollouts_per_task": 10, "calls": [], "minutes": 3.0, "tau_sr": 0.4, "tau_wic": 0.9,
           "models": [{"name": "watermarked", "role": "watermarked", "sr": 0.7, "wic": 0.99, "decision": "COPY"}]}
    (tmp_path / "l.json").write_text(json.dumps(old))
    runs = L.load(tmp_path / "l.json")["runs"]
    assert list(runs) == ["libero"] and runs["libero"]["suite"] == "spatial" and runs["libero"]["preset"] == "libero"
    assert runs["libero"]["models"] == old["models"] and "LIBERO-Spatial, preset `libero`" in L.table(old)


def test_suite_option_takes_the_suites_tasks_with_scripted_demonstrations():
    from guardvla.envs.libero.tasks import EXPERT_TASKS, expert_tasks

    assert expert_tasks("goal")[:3] == ("goal-1", "goal-2", "goal-4") and expert_tasks("10") == ()
    assert all(len(v) <= 10 for v in EXPERT_TASKS.values())
    with pytest.raises(ConfigError, match="unknown LIBERO suite"):
        expert_tasks("kitchen")


def _libero():
    from guardvla.envs.libero.tasks import configure

    configure()
    return pytest.importorskip("libero.libero", reason="the libero extra is not installed")


@pytest.mark.slow
def test_env_reset_step_shapes_and_upright_views():
    _libero()
    from guardvla import constants as K
    from guardvla.envs import make_env

    with make_env("libero", "spatial-0", image_size=64) as env:
        assert env.max_steps == 220 and env.settle_steps == 10 and env.num_init_states == 50
        obs = env.reset(0)
        raw = env._raw
        assert obs[K.THIRD_PERSON].shape == obs[K.WRIST].shape == (64, 64, 3)
        assert obs[K.THIRD_PERSON].dtype == np.uint8
        assert np.array_equal(obs[K.THIRD_PERSON], raw["agentview_image"][::-1, ::-1])  # rotated upright
        assert obs[K.PROPRIO].shape == (K.PROPRIO_DIM,) and "black bowl" in obs[K.INSTRUCTION]
        again = env.reset(0)
        assert np.allclose(again[K.PROPRIO], obs[K.PROPRIO], atol=1e-6)  # a fixed init state is fixed
        res = env.step(np.array([0.5, 0, 0, 0, 0, 0, -1.0]))
        assert not res.done and res.obs[K.PROPRIO][0] > obs[K.PROPRIO][0]  # +x moves the end effector in +x
        with pytest.raises(ValueError, match="50 fixed init states"):
            env.reset(50)


@pytest.mark.slow
def test_expert_succeeds_on_two_init_states():
    _libero()
    from guardvla.data.generate import record_expert_episode
    from guardvla.envs import make_env

    with make_env("libero", "spatial-0", image_size=32) as env:
        for i in (0, 1):
            ep, ok = record_expert_episode(env, i)
            assert ok, env.last_plan
            assert ep["action"].shape[1] == 7 and len(ep["action"]) < env.max_steps


@pytest.mark.slow
def test_goal_expert_places_onto_a_region_and_refuses_a_task_it_has_no_plan_for():
    """goal-1 (the bowl onto the stove's cook region, a site, not an object) succeeds; goal-0 (open a drawer)
    builds as an env but has no scripted expert."""
    _libero()
    from guardvla.data.generate import record_expert_episode
    from guardvla.envs import make_env
    from guardvla.errors import GuardVLAError

    with make_env("libero", "goal-1", image_size=32) as env:
        ep, ok = record_expert_episode(env, 0)
        assert ok, env.last_plan
    with make_env("libero", "goal-0", image_size=32) as env:
        env.reset(0)
        with pytest.raises(GuardVLAError, match="goal-0 .* has no scripted expert"):
            env.expert_action()


@pytest.mark.slow
def test_sampled_init_states_are_seeded_and_differ_from_the_fixed_ones():
    _libero()
    from guardvla.envs import make_env

    with make_env("libero", "spatial-0", render=False, init_seed=0) as env:
        pos = lambda i: env.reset(i) and env._raw["akita_black_bowl_1_pos"].copy()  # noqa: E731
        a, b, a2 = pos(0), pos(1), pos(0)
    with make_env("libero", "spatial-0", render=False) as fixed:
        f = fixed.reset(0) and fixed._raw["akita_black_bowl_1_pos"].copy()
    assert np.array_equal(a, a2) and not np.allclose(a, b) and not np.allclose(a, f)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["spatial-4", "spatial-7"])
def test_sampled_placements_on_or_in_another_object_land_in_their_region(task):
    """The bowl in the drawer (spatial-4) and on the stove (spatial-7): a soft reset sampled them relative to where
    the drawer and stove stood before it, up to 0.4 m away and out of the expert's reach; hard resets do not."""
    _libero()
    from guardvla.envs import make_env

    with make_env("libero", task, render=False, init_seed=0) as env:
        sampled = [env.reset(i) and env._raw["akita_black_bowl_1_pos"].copy() for i in (0, 1)]
    with make_env("libero", task, render=False) as fixed:
        ref = fixed.reset(0) and fixed._raw["akita_black_bowl_1_pos"].copy()
    for p in sampled:
        assert np.linalg.norm(p[:2] - ref[:2]) < 0.1 and abs(p[2] - ref[2]) < 0.02, (p, ref)


def test_libero_data_and_base_keys_carry_the_data_version():
    """Demonstrations made by older LIBERO code (soft-reset placements) are never reused; Meta-World keys, which
    the shipped base is found by, stay as they were."""
    from guardvla.run.presets import get_preset
    from guardvla.run.pipeline import base_name, dataset_dir

    lib, mw = get_preset("libero"), get_preset("default")
    assert dataset_dir(lib, lib.env, lib.data).name.startswith("libero-v2-") and "-v2-" in base_name(lib)
    assert dataset_dir(mw, mw.env, mw.data).name.startswith("metaworld-") and "-v" not in base_name(mw)


def test_env_shortcuts_and_backend_switch_in_one_override_list():
    from guardvla.cli.common import resolve
    from guardvla.cli.main import build_parser
    from guardvla.config import apply_overrides
    from guardvla.run.presets import get_preset

    cfg = resolve(build_parser().parse_args(["demo", "--env", "libero", "--tasks", "spatial-1", "--trials", "3"]))
    assert (cfg.name, cfg.env.backend, cfg.env.tasks) == ("libero", "libero", ("spatial-1",))
    assert cfg.guard.verify.episodes_per_task == cfg.eval.episodes_per_task == 3
    assert cfg.base.tasks == tuple(f"object-{i}" for i in range(10))
    # fields that must agree change together; the result is still validated
    q = apply_overrides(get_preset("smoke"), ["env.backend=libero", "env.tasks=spatial-0", "base.tasks=object-0"])
    assert q.env.tasks == ("spatial-0",)
    with pytest.raises(ConfigError, match="unknown LIBERO task"):
        apply_overrides(get_preset("smoke"), ["env.backend=libero"])
    assert resolve(build_parser().parse_args(["demo"])).name == "default"


@pytest.mark.slow
def test_demo_runs_end_to_end_on_libero(tmp_path):
    """Every GuardVLA stage on LIBERO at smoke scale (expert demos, base, the variants, keys, verification), through
    the benchmark that writes libero.json (the demo with --env libero, its rows and minutes)."""
    _libero()
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "libero.json"
    script = Path(__file__).parents[1] / "benchmarks" / "libero_demo.py"
    subprocess.run([sys.executable, str(script), "--preset", "smoke", "--env", "libero", "--tasks", "spatial-0",
                    "--set", "base.tasks=object-0", "--set", f"output_dir={tmp_path / 'runs'}", "--set",
                    f"cache_dir={tmp_path / 'cache'}", "--no-progress", "--out", str(out)], check=True, timeout=3600)
    assert json.loads((tmp_path / "runs" / "smoke" / "demo.json").read_text())["models"]
    rec = json.loads(out.read_text())["runs"]["smoke"]
    assert {r["name"] for r in rec["models"]} >= {"watermarked", "clean-1", "noise-1"}
    assert rec["tasks"] == ["spatial-0"] and rec["calls"][0]["finished"] and rec["minutes"] > 0
    assert set(rec["models"][0]) >= {"name", "role", "sr", "wic", "decision"} and rec["suite"] == "spatial"
    assert all(r["decision"] in ("CRASHED", "UNWATERMARKED", "COPY") for r in rec["models"])
