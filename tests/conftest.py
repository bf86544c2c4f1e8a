"""Shared fixtures: a tiny Meta-World dataset and a tiny trained checkpoint, made once per test session."""

from __future__ import annotations

import dataclasses
import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
if "GUARDVLA_SIGNING_KEY" not in os.environ:  # keys and audit heads are signed by a test identity, never the user's
    import tempfile

    os.environ["GUARDVLA_SIGNING_KEY"] = os.path.join(tempfile.mkdtemp(prefix="gv-identity-"), "signing-key.pem")

import torch  # noqa: E402

torch.set_num_threads(2)


@pytest.fixture(scope="session")
def smoke_cfg(tmp_path_factory):
    from guardvla.run.presets import get_preset

    root = tmp_path_factory.mktemp("gv")
    from guardvla.run.ownership import resolve_secrets

    # the run's secret and carrier key drawn now (as the first stage of a run does), so tests can name them
    return resolve_secrets(dataclasses.replace(get_preset("smoke"), output_dir=str(root / "runs"),
                                               cache_dir=str(root / "cache")))


@pytest.fixture(scope="session")
def tiny_dataset(smoke_cfg):
    from guardvla.run.pipeline import ensure_dataset

    return ensure_dataset(smoke_cfg, progress=False)


@pytest.fixture(scope="session")
def smoke_demo(smoke_cfg):
    """The main job on the smoke preset, run once per test session (its run folder is under smoke_cfg)."""
    from guardvla.stages.demo import run_demo

    return run_demo(smoke_cfg, progress=False)


@pytest.fixture(scope="session")
def causal_smoke_cfg(tmp_path_factory):
    """The smoke preset with the default's watermark: a keyed-head imprint drawn from a random imprint key (a
    head of 8 units on V's 32 features, so that its subspace leaves room for the exact test)."""
    from guardvla.config import apply_overrides
    from guardvla.run.presets import get_preset

    root = tmp_path_factory.mktemp("gv-causal")
    from guardvla.run.ownership import resolve_secrets

    return resolve_secrets(apply_overrides(get_preset("smoke"), [
        f"output_dir={root / 'runs'}", f"cache_dir={root / 'cache'}", "guard.imprint.method=keyed-head",
        "guard.imprint.key=draw", "guard.imprint.hidden=8", "guard.imprint.anchor=1"]))


@pytest.fixture(scope="session")
def causal_smoke_demo(causal_smoke_cfg):
    from guardvla.stages.demo import run_demo

    return run_demo(causal_smoke_cfg, progress=False)
