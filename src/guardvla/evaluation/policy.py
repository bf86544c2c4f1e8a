"""Policies that act in an env: the VLA in benign mode, and the scripted expert (the reference)."""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

from guardvla import constants as K
from guardvla.audit.suspect import LocalSuspect
from guardvla.models import VLA


class Policy(abc.ABC):
    """``act(observations) -> actions (B, horizon, ACTION_DIM)`` for a batch of raw observations."""

    @abc.abstractmethod
    def act(self, obs: list[dict[str, Any]], envs: list | None = None) -> np.ndarray:
        """One action chunk per observation."""


class ExpertPolicy(Policy):
    """The env's scripted expert, one step at a time (needs the envs, it reads privileged state)."""

    def act(self, obs: list[dict[str, Any]], envs: list | None = None) -> np.ndarray:
        assert envs is not None
        return np.stack([e.expert_action() for e in envs])[:, None]


class SuspectPolicy(Policy):
    """Benign mode through a suspect's ``act`` call: a loaded model (:class:`VLAPolicy`) or one behind an audit
    server (guardvla.audit.client.RemoteSuspect)."""

    def __init__(self, suspect):
        self.suspect = suspect

    def act(self, obs: list[dict[str, Any]], envs: list | None = None) -> np.ndarray:
        images = np.stack([np.stack([np.asarray(o[k]) for k in K.IMAGE_KEYS]) for o in obs]).astype(np.uint8)
        proprio = np.stack([np.asarray(o[K.PROPRIO], dtype=np.float32) for o in obs])
        return self.suspect.act(images, proprio, [o[K.INSTRUCTION] for o in obs])


class VLAPolicy(SuspectPolicy):
    """A loaded VLA in benign mode (the same four-call suspect the audit server serves)."""

    def __init__(self, model: VLA):
        super().__init__(LocalSuspect(model))
        self.model = self.suspect.model
