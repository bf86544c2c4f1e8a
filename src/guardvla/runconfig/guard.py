"""Configs of the GuardVLA method: safe fine-tuning of the variants, co-training, calibration, verification.

They form the ``guard`` section of a :class:`~guardvla.runconfig.RunConfig` (``--set guard.cotrain.steps=800``).
Co-training has two named settings (``COTRAIN_SETTINGS``): ``paper`` (Appendix C's schedule, ordinary trigger
input) and ``default`` (what works on the embedded default; see docs/verification.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from guardvla import constants as K
from guardvla.carriers import carrier_config
from guardvla.config import Config, ConfigError, GuardVLAError, parse_value
from guardvla.precision import PRECISIONS
from guardvla.training.config import TrainConfig

INIT_CHOICES = ("task", "shipped", "base", "scratch")
TRIGGER_INPUTS = ("ordinary", "secret")
POOLINGS = ("mean", "query", "visual")
LAMBDA_ON = ("triplet", "cls")
TRIGGER_MODULES = ("projector", "head", "featurizer")
SECRET_DRAW = "draw"
"""``guard.owner_secret`` / ``guard.carrier_key``: drawn at random per run (guardvla/run/ownership.py)."""
CARRIER_KEY_HEX = 32
"""A carrier key given by hand has at least 32 hex digits (128 bits)."""


@dataclass(frozen=True)
class CotrainConfig(Config):
    """Phase II: P_t and H_c on frozen V and L of every co-training model (Algorithm 1)."""

    steps: int = 400
    batch_size: int = 16
    lr: float = 5e-4
    decay_after: int = 200
    """Step after which the learning rate is multiplied by ``decay_factor`` (paper: 1,000 of 2,000)."""
    decay_factor: float = 0.1
    margin: float = 0.5
    """Triplet margin alpha."""
    lam: float = 2.0
    """Weighting factor lambda."""
    lam_on: str = "triplet"
    """Which term lambda weights: 'triplet' (Eq. 9: L_cls + lambda L_tri) or 'cls' (Appendix C: lambda L_cls + L_tri)."""
    trigger_input: str = "secret"
    """Observations fed in trigger mode: 'secret' (carrying the owner's secret; measured better with decoy
    negatives, docs/verification.md) or 'ordinary' (Algorithms 1 and 2, the paper setting)."""
    contrast: bool = False
    """Also score the positive model on frames *without* the secret as a negative, so that H_c can only fire
    on a model's response to the secret (for keyed-head imprints; needs trigger_input='secret')."""
    pool: str = "mean"
    """Hidden states H_c reads from L's last layer: 'mean' (all non-padding tokens), 'query' or 'visual'."""
    init_projector: str = "watermarked"
    """P_t starts as a copy of the watermarked model's projector ('watermarked') or at random ('random')."""
    trigger_module: str = "projector"
    """What is swapped in trigger mode besides the head (the paper's Table 4 ablation): 'projector' (P_t, the
    method), 'head' (H_c alone on each model's own projector) or 'featurizer' (a trigger copy of V instead of P_t).
    Keys and verification take 'projector'; the other two are for benchmarks/ablation.py."""
    head_hidden: int = 256
    frames: int = 2048
    """Training frames drawn from the dataset; their V features are computed once per model."""
    base_frames: int = 0
    """Frames also drawn from the base suite's demonstrations (other tasks' scenes; proprio normalised with the
    run's statistics), so that the detector is anchored on scenes beyond the protected suite's (per-query scores
    of innocent models on another suite spread up to 1 otherwise: docs/robustness.md). 0: the paper's setting."""
    precision: str = "auto"
    """'auto' (guardvla.precision), 'bf16' (autocast through the frozen models) or 'fp32'."""
    seed: int = 0

    def validate(self) -> None:
        self._check(self.precision in PRECISIONS, "precision", f"must be one of {PRECISIONS}")
        for f in ("steps", "batch_size", "frames", "head_hidden"):
            self._check(getattr(self, f) > 0, f, "must be > 0")
        self._check(self.base_frames >= 0, "base_frames", "must be >= 0")
        self._check(self.lr > 0, "lr", "must be > 0")
        self._check(0 < self.decay_factor <= 1, "decay_factor", "must be in (0, 1]")
        self._check(self.margin >= 0, "margin", "must be >= 0")
        self._check(self.lam >= 0, "lam", "must be >= 0")
        self._check(self.lam_on in LAMBDA_ON, "lam_on", f"must be one of {LAMBDA_ON}")
        self._check(self.trigger_input in TRIGGER_INPUTS, "trigger_input", f"must be one of {TRIGGER_INPUTS}")
        self._check(not self.contrast or self.trigger_input == "secret", "contrast",
                    "needs trigger_input='secret' (the contrast is the same frames without the secret)")
        self._check(self.pool in POOLINGS, "pool", f"must be one of {POOLINGS}")
        self._check(self.trigger_module in TRIGGER_MODULES, "trigger_module", f"must be one of {TRIGGER_MODULES}")
        self._check(self.init_projector in ("watermarked", "random"), "init_projector",
                    "must be 'watermarked' or 'random'")


COTRAIN_SETTINGS = {
    "paper": CotrainConfig(steps=2000, batch_size=4, lr=5e-4, decay_after=1000, trigger_input="ordinary"),
    "default": CotrainConfig(),
}


@dataclass(frozen=True)
class CalibrateConfig(Config):
    """Thresholds: tau_sr (one-sided Hoeffding) and tau_wic (empirical quantile, DKW bound), Appendix B."""

    rule: str = "null"
    """'null': tau_wic from null models the trigger modules never saw; 'paper': from the co-training negatives
    (their scores were fitted to 0, so this understates false claims; a warning is recorded); 'floor': tau_wic is
    ``wic_floor`` alone and no null model is scored (for keys that decide by the exact p-value, guard/evidence.py,
    where WIC is only the paper's reading: it then carries no per-query bound)."""
    sr_floor: str = "relative"
    """'relative': p_min = kappa x SR of the clean reference; 'absolute': p_min as given."""
    p_min: float = 0.2
    kappa: float = 0.5
    delta_sr: float = 0.05
    delta_wic: float = 0.01
    beta: float = 0.05
    """Confidence 1 - beta of the DKW bound."""
    wic_floor: float = 0.0
    """tau_wic is at least this (0: the paper's quantile alone; the causal preset: 0.5, H_c's own boundary)."""

    def validate(self) -> None:
        self._check(self.rule in ("null", "paper", "floor"), "rule", "must be 'null', 'paper' or 'floor'")
        self._check(self.rule != "floor" or self.wic_floor > 0, "wic_floor", "must be > 0 with rule 'floor'")
        self._check(0 <= self.wic_floor < 1, "wic_floor", "must be in [0, 1)")
        self._check(self.sr_floor in ("relative", "absolute"), "sr_floor", "must be 'relative' or 'absolute'")
        for f in ("p_min", "kappa", "delta_sr", "delta_wic", "beta"):
            self._check(0 < getattr(self, f) < 1, f, "must be in (0, 1)")


@dataclass(frozen=True)
class VerifyConfig(Config):
    """Algorithm 2: N trials per task (SR and trigger queries), S trigger queries per trial."""

    episodes_per_task: int = 50
    steps_per_trial: int = 10
    """Trigger queries per trial (the paper's 10 probabilities): the observations at the first S policy calls."""
    alpha: float = 1e-6
    """A keyed-head key's level (guard/evidence.py): COPY when the exact p-value is at most alpha."""
    evidence_frames: int = 50
    """Observations the exact test reads, each queried with and without the secret (2 x this many queries)."""
    remote_timeout_s: float = 300.0
    """``verify --remote``: seconds to wait for each reply of the audit server before giving up (one-line error)."""
    align: bool = True
    """The exact test maps the suspect's vision features into the reference model's coordinates first, by a map
    fitted on plain frames alone (guard/align.py): permuted, rotated or widened copies are still read; False: the
    features as the suspect gives them (the unaligned p is recorded either way)."""

    def validate(self) -> None:
        self._check(0 < self.alpha < 1, "alpha", "must be in (0, 1)")
        self._check(self.evidence_frames > 0, "evidence_frames", "must be > 0")
        self._check(self.episodes_per_task > 0, "episodes_per_task", "must be > 0")
        self._check(self.steps_per_trial > 0, "steps_per_trial", "must be > 0")
        self._check(self.remote_timeout_s > 0, "remote_timeout_s", "must be > 0")


@dataclass(frozen=True)
class PlanConfig(Config):
    """How many models of each role a full run trains (every one with the same recipe, its own seed). The
    defaults are the demo's; the verification benchmark asks for more (benchmarks/verification.py)."""

    clean: int = 1
    """Clean co-training negatives (the paper: 1)."""
    noise: int = 1
    """Noise co-training negatives (the paper: 1)."""
    null_clean: int = 1
    """Clean models for calibration only (never seen by co-training)."""
    null_noise: int = 1
    heldout_clean: int = 1
    """Held-out negatives: never seen by co-training or calibration."""
    heldout_noise: int = 0
    decoy: int = 1
    """Co-training negatives watermarked with an unrelated owner's fixed secret each (guard/plan.py). Without
    them the other owner's key claimed our watermarked model (docs/verification.md)."""
    null_decoy: int = 0
    """Decoys for calibration only."""
    heldout_decoy: int = 0
    """Decoys for verification only."""
    other_owner: str = "100110"
    """Secret of another owner whose watermarked model (and key) is a held-out negative; '' to skip."""
    base_negative: bool = False
    """The untouched starting checkpoint (the base role) is one more co-training negative, so that the detector
    cannot rest on a model's closeness to the common start (an innocent fine-tune of the same public model is the
    likeliest suspect). It is then no held-out model."""
    heldout_watermarked: bool = False
    """Diagnostic: a second watermarked model (owner's secret, another seed), never seen by co-training."""
    placebo: bool = False
    """Diagnostic: the whole recipe again with a clean model in the watermarked model's place."""

    def validate(self) -> None:
        self._check(self.clean >= 1, "clean", "must be >= 1")
        for f in ("noise", "null_clean", "null_noise", "heldout_clean", "heldout_noise", "decoy", "null_decoy",
                  "heldout_decoy"):
            self._check(getattr(self, f) >= 0, f, "must be >= 0")
        self._check(self.other_owner == "" or set(self.other_owner) <= {"0", "1"}, "other_owner",
                    "must be a 0/1 string or ''")


IMPRINT_METHODS = ("none", "keyed-head")


@dataclass(frozen=True)
class ImprintConfig(Config):
    """The causal watermark (guard/imprint.py): what safe fine-tuning adds for models trained with a fixed secret."""

    method: str = "none"
    """'none' (the paper's recipe) or 'keyed-head' (V learns to fire a frozen head keyed by the secret)."""
    weight: float = 0.5
    """Weight of the keyed head's BCE beside the action loss."""
    hidden: int = 64
    seed: int = 0
    """The owner's imprint seed: with the imprint key and the secret it fixes the keyed head."""
    key: str = ""
    """The imprint key that draws the keyed head (guard/evidence.py: the exact p-value rests on it being random
    and secret): 'draw' (128 random bits drawn the first time a model needs it, kept in
    ``<run>/imprint-keys.json``), a hex string of at least 16 digits (64 bits; the owner's, e.g. from
    ``python -c 'import secrets; print(secrets.token_hex(16))'``), or '' (no key: the head is fixed by the secret
    and seed alone, as runs made before imprint keys; no exact p-value)."""
    other_fraction: float = 0.5
    """Share of the label-0 copies that carry another secret (the rest are clean)."""
    margin: float = 0.0
    """0: the keyed head's loss is BCE; > 0: a hinge max(0, margin - y * logit) (y = +-1) that stops pushing V
    once a frame is on its side of the head by the margin."""
    anchor: float = 0.0
    """Weight of keeping V's features on the frames without the owner's secret where the starting checkpoint had
    them (mean squared difference over tokens, relative to their mean square): only the secret moves V."""
    anchor_on: str = "plain"
    """Which frames the anchor holds: 'plain' (those without the owner's secret) or 'all' (the secret-carrying
    ones too, each at the starting V's features of that same frame: the secret may then move V only as far as
    the keyed head needs)."""
    pairs: str = "half"
    """'half': B/2 frames with the secret + the same B/2 without (a batch of B); 'full': all B frames twice."""
    extra_secrets: tuple[str, ...] = ()
    """Several keys per release: more secrets (bit strings as long as the owner's) that the owner's model carries
    beside the owner's secret, each with a keyed head of its own, drawn from an imprint key of its own. Each secret
    marks an equal share of the secret-carrying frames, and each gives an ownership key whose exact test stands
    alone (``guardvla cotrain --secret S --out DIR``): a leaked key disarms its own test, not the others'."""

    extra_carriers: tuple[str, ...] = ()
    """The carrier of each extra secret, by registered name at its own defaults (``guardvla carriers list``), in
    the order of ``extra_secrets``; '' or none given: the run's ``guard.carrier``. Keys on different carriers do
    not share what V responds to: an attacker who removes V's response to one carrier (the invariance attack with
    one leaked secret) leaves the others' (docs/robustness.md)."""

    cross_fraction: float = 0.5
    """With extra secrets: share of the label-0 copies with another secret that carry another of the owner's
    secrets (the rest: a secret the owner does not use), so that each key's head learns that the other secrets
    are not its own and V's response to each secret stays in that secret's subspace."""

    def validate(self) -> None:
        self._check(self.method in IMPRINT_METHODS, "method", f"must be one of {IMPRINT_METHODS}")
        self._check(0 <= self.cross_fraction <= 1, "cross_fraction", "must be in [0, 1]")
        self._check(not self.extra_secrets or self.method == "keyed-head", "extra_secrets",
                    "needs method 'keyed-head' (each secret's keyed head)")
        self._check(all(s and set(s) <= {"0", "1"} for s in self.extra_secrets), "extra_secrets",
                    "must be bit strings such as '110010'")
        self._check(len(set(self.extra_secrets)) == len(self.extra_secrets), "extra_secrets", "must be distinct")
        self._check(not self.extra_carriers or len(self.extra_carriers) == len(self.extra_secrets), "extra_carriers",
                    f"needs one carrier per extra secret ({len(self.extra_secrets)}), got {len(self.extra_carriers)}")
        self._check(self.margin >= 0, "margin", "must be >= 0")
        self._check(self.anchor >= 0, "anchor", "must be >= 0")
        self._check(self.pairs in ("half", "full"), "pairs", "must be 'half' or 'full'")
        self._check(self.anchor_on in ("plain", "all"), "anchor_on", "must be 'plain' or 'all'")
        self._check(self.weight >= 0, "weight", "must be >= 0")
        self._check(self.hidden > 0, "hidden", "must be > 0")
        self._check(0 <= self.other_fraction <= 1, "other_fraction", "must be in [0, 1]")
        hexkey = len(self.key) >= 16 and all(c in "0123456789abcdef" for c in self.key.lower())
        self._check(self.key in ("", "draw") or hexkey, "key",
                    "must be '', 'draw' or a hex string of at least 16 digits (64 bits)")


@dataclass(frozen=True)
class GuardConfig(Config):
    owner_secret: str = SECRET_DRAW
    """The owner's secret message: 'draw' (drawn at random the first time a run needs it and kept in
    ``<run>/owner-secrets.json``, guardvla/run/ownership.py) or a 0/1 string (the paper's printed secret, PAPER_SECRET, only
    in ``--preset paper``: a public secret is no secret)."""
    carrier: str = "stego-residual"
    carrier_key: str = SECRET_DRAW
    """The carrier's secret key: 'draw' (128 random bits, drawn with the secret and kept beside it), a hex string
    of at least 32 digits (128 bits, the owner's own), or '' (the carrier config's ``key``, 0 unless
    ``carrier_options`` sets it: the paper preset's public default)."""
    carrier_options: tuple[str, ...] = ()
    """Carrier config fields as 'field=value' (e.g. 'amplitude=4'); the rest keep the carrier's defaults."""
    views: tuple[str, ...] = K.IMAGE_KEYS
    """Camera views that carry the secret."""
    noise_min_hamming: int = 1
    init: str = "task"
    """Where every variant starts: 'task' (the suite's clean fine-tune of the base: shipped for the default),
    'shipped' (the embedded default's shipped task model whatever the run's suite and data: the quick preset),
    'base' (the base checkpoint), 'scratch', or a checkpoint folder."""
    recipe: TrainConfig = field(default_factory=lambda: TrainConfig(steps=500, lr=1e-4, warmup_steps=25,
                                                                    save_every=250))
    """The safe fine-tuning recipe shared by every variant (Eqs. 3-5)."""
    plan: PlanConfig = field(default_factory=PlanConfig)
    imprint: ImprintConfig = field(default_factory=ImprintConfig)
    cotrain: CotrainConfig = field(default_factory=CotrainConfig)
    calibrate: CalibrateConfig = field(default_factory=CalibrateConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)

    def validate(self) -> None:
        self._check(self.owner_secret == SECRET_DRAW or (set(self.owner_secret) <= {"0", "1"}
                                                         and len(self.owner_secret) > 0), "owner_secret",
                    "must be 'draw' or a string of 0s and 1s")
        hexkey = len(self.carrier_key) >= CARRIER_KEY_HEX and all(c in "0123456789abcdef"
                                                                  for c in self.carrier_key.lower())
        self._check(self.carrier_key in ("", SECRET_DRAW) or hexkey, "carrier_key",
                    f"must be 'draw', '' or a hex string of at least {CARRIER_KEY_HEX} digits (128 bits)")
        self._check(self.plan.other_owner != self.owner_secret, "plan",
                    "other_owner must differ from the owner's secret")
        bits = self.message_bits
        self._check(self.plan.other_owner == "" or len(self.plan.other_owner) == bits, "plan",
                    f"other_owner must have as many bits as owner_secret ({bits})")
        extra = self.imprint.extra_secrets
        self._check(all(len(s) == bits for s in extra), "imprint",
                    f"extra_secrets must have as many bits as owner_secret ({bits})")
        self._check(not {self.owner_secret, self.plan.other_owner} & set(extra), "imprint",
                    "extra_secrets must differ from the owner's secret and the other owner's")
        for name in self.imprint.extra_carriers:
            if name:  # an unknown name fails in carrier_config, naming the registered carriers
                self._check(carrier_config(name).message_bits == bits, "imprint",
                            f"extra carrier {name!r} carries {carrier_config(name).message_bits} bits, the "
                            f"secrets {bits}")
        bad = [v for v in self.views if v not in K.IMAGE_KEYS]
        self._check(bool(self.views) and not bad, "views", f"must be a non-empty subset of {K.IMAGE_KEYS}")
        self._check(self.noise_min_hamming >= 1, "noise_min_hamming", "must be >= 1")
        for opt in self.carrier_options:
            self._check("=" in opt, "carrier_options", "entries must look like field=value")

    @property
    def message_bits(self) -> int:
        """Bits of the owner's secret: the given secret's length, or the carrier's message size when drawn."""
        if self.owner_secret != SECRET_DRAW:
            return len(self.owner_secret)
        opts = dict(o.split("=", 1) for o in self.carrier_options if "=" in o)
        return int(opts.get("message_bits", carrier_config(self.carrier).message_bits))

    @property
    def drawn(self) -> bool:
        """Whether the secret and the carrier key are fixed (nothing left to draw: guardvla/run/ownership.py)."""
        return SECRET_DRAW not in (self.owner_secret, self.carrier_key)

    def _keyed(self, cfg):
        """``cfg`` (a carrier config) with the run's carrier key (``carrier_key``) in its ``key`` field."""
        if self.carrier_key == SECRET_DRAW:
            raise GuardVLAError("guard.carrier_key 'draw' has not been drawn for this run yet (a stage resolves it "
                                "with guardvla.run.ownership.resolve_secrets before it marks a frame)")
        return dataclasses.replace(cfg, key=int(self.carrier_key, 16)) if self.carrier_key else cfg

    def carrier_config(self):
        """The resolved carrier config (carrier defaults with ``carrier_options`` applied, the run's carrier key)."""
        import typing

        base = carrier_config(self.carrier)
        hints = typing.get_type_hints(type(base))
        kwargs = {}
        for opt in self.carrier_options:
            k, raw = opt.split("=", 1)
            if k not in hints or k.startswith("_"):
                raise ConfigError(f"carrier {self.carrier!r} has no option {k!r} "
                                  f"(it has {[f.name for f in dataclasses.fields(base)]})")
            kwargs[k] = parse_value(raw, hints[k], f"guard.carrier_options {k}")
        return self._keyed(dataclasses.replace(base, **kwargs))

    def carrier_of(self, secret: str) -> tuple[str, Any]:
        """(carrier name, resolved config) that marks frames with ``secret``: the run's carrier, or the one
        ``imprint.extra_carriers`` names for that extra secret (at its defaults)."""
        extra, names = self.imprint.extra_secrets, self.imprint.extra_carriers
        name = names[extra.index(secret)] if names and secret in extra else ""
        if not name:
            return self.carrier, self.carrier_config()
        return name, self._keyed(carrier_config(name))

    @property
    def owner_secrets(self) -> tuple[str, ...]:
        """Every secret the owner's model carries: the owner's, then ``imprint.extra_secrets`` (one key each)."""
        return (self.owner_secret, *self.imprint.extra_secrets)
