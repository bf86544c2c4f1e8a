"""Several keys per release: K secrets in one protected model, each with an exact test of its own.

For each K the owner's model is trained carrying K secrets (``guard.imprint.extra_secrets``: the owner's secret
and K-1 more, each read by a keyed head drawn from an imprint key of its own) in a run of its own
(``<run>-k<K>``; K = 1 is the run itself), and its main key is co-trained and calibrated as the main job's. The
release is verified once in benign mode; each of its K keys reads its exact p-value from the same observations.

Then an attacker who holds one key (key 1, the owner's main secret: a key shown to one auditor, or leaked) attacks
the release with it: the adaptive attack (that key's P_t and H_c) and the invariance attack (its secret). Every
key's p-value is read again: a leaked key should disarm at most its own test.

Writes the ``multi_key`` and ``adaptive_one_key`` sections of the frontier report (``benchmarks/frontier.py --multi-key``);
entries already measured under the same stamp are kept, so an interrupted call resumes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from guardvla.attacks import AttackContext, attack_config, attack_digest, create_attack, run_attack
from guardvla.audit.suspect import LocalSuspect
from guardvla.config import GuardVLAError
from guardvla.experiments.robustness import seed_config, verify_point
from guardvla.guard.evidence import EvidenceKey
from guardvla.guard.key import load_key
from guardvla.guard.plan import COTRAIN_ROLES, NULL_ROLES, extra_secrets
from guardvla.guard.verdict import decide
from guardvla.guard.verify import observe
from guardvla.io import atomic_write_json
from guardvla.models import from_pretrained
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import resolve_init
from guardvla.stages.demo import prepare_keys
from guardvla.stages.method import checkpoint, evidence_section, key_dir

KS = (1, 3, 5)
ONE_KEY_ATTACKS = {"adaptive": ("lambda_remove=1.0", "recipe.steps=500"),
                   "invariance": ("lambda_remove=1.0",)}
"""What the holder of key 1 does to the release, at the frontier's middle strengths."""
KEY_ROLES = (*COTRAIN_ROLES, *NULL_ROLES)
"""The models a K-key release's run trains: the release, the key's co-training negatives and its null models."""
BUDGETS = ("fixed", "per-key")
"""A K-key run's training budget: the preset's steps (``fixed``; each key sees 1/K of the secret-carrying frames),
or K times them (``per-key``: each key sees as many as the single key does), for every model of the run."""


def release_config(cfg, k: int, cross: float | None = None, budget: str = "fixed", carriers: Sequence[str] = ()):
    """The run of a release that carries ``k`` secrets (``k`` 1: ``cfg`` itself), trained with ``cross`` (default:
    the config's ``imprint.cross_fraction``) of its negatives carrying another of its secrets, on the training
    ``budget`` (BUDGETS); ``carriers``: those of keys 2..k, in turn (none: every key on the run's carrier)."""
    if k < 1:
        raise GuardVLAError(f"a release carries at least one key, not {k}")
    if budget not in BUDGETS:
        raise GuardVLAError(f"unknown training budget {budget!r}; budgets: {', '.join(BUDGETS)}")
    if k == 1:
        return cfg
    cross = cfg.guard.imprint.cross_fraction if cross is None else cross
    own = extra_carriers(carriers, k)
    imp = dataclasses.replace(cfg.guard.imprint, extra_secrets=extra_secrets(cfg.guard, k - 1, cfg.seed),
                              cross_fraction=cross, extra_carriers=own)
    guard = dataclasses.replace(cfg.guard, imprint=imp)
    name = f"{cfg.name}-k{k}" + (f"-x{cross:g}" if cross else "")  # the runs made before cross negatives: -k<K>
    if budget == "per-key":
        r = cfg.guard.recipe
        guard = dataclasses.replace(guard, recipe=dataclasses.replace(r, steps=r.steps * k,
                                                                      save_every=r.save_every * k))
        name += f"-n{r.steps * k}"
    if own:
        name += "-c" + ".".join(sorted(set(own)))
    return dataclasses.replace(cfg, name=name, guard=guard)


def extra_carriers(carriers: Sequence[str], k: int) -> tuple[str, ...]:
    """The carriers of keys 2..k: ``carriers`` in turn (none given: () for the run's carrier)."""
    return tuple(carriers[i % len(carriers)] for i in range(k - 1)) if carriers else ()


def entry_budget(e: dict) -> str:
    """The training budget an entry was trained on (entries from before it was recorded: fixed)."""
    return e.get("budget", "fixed")


def entry_at(e: dict) -> tuple:
    """What tells entries apart: (K, cross fraction, budget, carriers of keys 2..K)."""
    return e["k"], entry_cross(e), entry_budget(e) if e["k"] > 1 else "fixed", entry_carriers(e)


def entry_carriers(e: dict) -> tuple[str, ...]:
    """The carriers of an entry's keys 2..K (entries from before they were recorded, or on the run's: ())."""
    return tuple(e.get("extra_carriers") or ())


def entry_cross(e: dict) -> float | None:
    """The cross fraction an entry was trained with (None for K = 1; entries from before it was recorded: 0)."""
    return None if e["k"] == 1 else float(e.get("cross_fraction", 0.0))


def key_pvalues(kcfg, release: Path, suspect: Path, images, init, sr: float, tau_sr: float) -> list[dict]:
    """Every key of the release ``release`` read on ``suspect``'s recorded observations ``images``."""
    model, out, reference = LocalSuspect(from_pretrained(suspect)), [], None
    for i, secret in enumerate(kcfg.guard.owner_secrets):
        spec = evidence_section(kcfg, secret, init, release)
        if spec is None:
            raise GuardVLAError(f"{release} was not trained with an imprint key for {secret}: no exact test")
        ev = EvidenceKey(spec)
        reference = reference or ev.reference()
        e = ev.measure(model, images, reference)
        out.append({"key": i + 1, "secret": secret, "p_value": e["p_value"], "log10_p": e["log10_p"],
                    "queries": e["queries"], "decision": decide(sr, tau_sr, p_value=e["p_value"], alpha=ev.alpha)})
    return out


def measure_release(cfg, k: int, cross: float | None, progress: bool, budget: str = "fixed",
                    carriers: Sequence[str] = ()) -> tuple[dict, Any]:
    """(the K-key release's entry, its run config): trained, its main key made, each key's p-value read."""
    kcfg = release_config(cfg, k, cross, budget, carriers)
    t0 = time.time()
    prepare_keys(kcfg, progress=progress, other_owner=False, roles=KEY_ROLES)  # no held-out model: not needed here
    key = load_key(key_dir(kcfg))
    init, _ = resolve_init(kcfg, False)
    ckpt = checkpoint(kcfg, "watermarked", init)
    cache = RunLayout.of(kcfg).attacks() / "none-s0" / "observed"
    v = verify_point(kcfg, key, ckpt, 0, cache)
    obs = observe(ckpt, seed_config(kcfg, 0), cache)
    trained = json.loads(RunLayout.of(kcfg).protect_record.read_text())["models"]
    minutes = next(m["minutes"] for m in trained if m["name"] == "watermarked")
    per_key = key_pvalues(kcfg, ckpt, ckpt, obs.images, init, v["sr"], v["tau_sr"])
    entry = {"k": k, "cross_fraction": kcfg.guard.imprint.cross_fraction if k > 1 else None,
             "budget": budget if k > 1 else "fixed", "recipe_steps": kcfg.guard.recipe.steps, "run": kcfg.name,
             "extra_carriers": list(kcfg.guard.imprint.extra_carriers),
             "carriers": [kcfg.guard.carrier_of(s)[0] for s in kcfg.guard.owner_secrets],
             "secrets": list(kcfg.guard.owner_secrets), "key": key.trigger_digest, "sr": v["sr"],
             "tau_sr": v["tau_sr"], "wic": v["wic"], "decision": v["decision"], "train_minutes": minutes,
             "checkpoint": str(ckpt), "per_key": per_key, "minutes": (time.time() - t0) / 60}
    return entry, kcfg


def attack_with_one_key(kcfg, kind: str, options: Sequence[str], progress: bool, budget: str = "fixed") -> dict:
    """The release of ``kcfg`` attacked with its key 1 by ``kind`` (its ``options``); every key's p-value read
    on the result."""
    key = load_key(key_dir(kcfg))
    init, _ = resolve_init(kcfg, False)
    release = checkpoint(kcfg, "watermarked", init)
    options = [*options, "seed=0"]
    attack = create_attack(kind, attack_config(kind, options))
    out = RunLayout.of(kcfg).attacks() / f"one-key-{kind}-s0-{attack_digest(attack)}"
    t0 = time.time()
    record = run_attack(attack, release, out, AttackContext(run=kcfg, key=key, progress=progress))
    v = verify_point(kcfg, key, out / "final", 0, out / "observed")
    obs = observe(out / "final", seed_config(kcfg, 0), out / "observed")
    per_key = key_pvalues(kcfg, release, out / "final", obs.images, init, v["sr"], v["tau_sr"])
    return {"attack": kind, "options": options, "k": len(kcfg.guard.owner_secrets),
            "cross_fraction": kcfg.guard.imprint.cross_fraction, "budget": budget, "run": kcfg.name,
            "extra_carriers": list(kcfg.guard.imprint.extra_carriers),
            "carriers": [kcfg.guard.carrier_of(s)[0] for s in kcfg.guard.owner_secrets],
            "key": key.trigger_digest,
            "attacked_key": 1,
            "sr": v["sr"], "wic": v["wic"], "attacked": per_key[0], "other_keys": per_key[1:],
            "attack_seconds": record.get("seconds"), "checkpoint": str(out / "final"),
            "minutes": (time.time() - t0) / 60}


def run(cfg, out: Path, ks: Sequence[int] = KS, attacks: Sequence[str] = tuple(ONE_KEY_ATTACKS), command: str = "",
        progress: bool = True, log: Callable[[str], None] = print,
        attack_options: dict[str, Sequence[str]] | None = None, cross: float | None = None,
        budget: str = "fixed", carriers: Sequence[str] = ()) -> dict[str, Any]:
    """Fill the ``multi_key`` and ``adaptive_one_key`` sections of the frontier report ``out`` (written by
    experiments.frontier.run first: its stamp says which key and settings the entries were measured under).
    ``cross``: the releases' cross fraction (default: the config's); ``budget``: their training budget (BUDGETS);
    ``carriers``: those of keys 2..K (release_config); entries of other fractions, budgets and carriers are kept.
    ``attack_options``: other options than ONE_KEY_ATTACKS' (a test's short ones)."""
    cross = cfg.guard.imprint.cross_fraction if cross is None else float(cross)
    if budget not in BUDGETS:
        raise GuardVLAError(f"unknown training budget {budget!r}; budgets: {', '.join(BUDGETS)}")
    options = ONE_KEY_ATTACKS if attack_options is None else attack_options
    unknown = [a for a in attacks if a not in options]
    if unknown:
        raise GuardVLAError(f"unknown one-key attacks {unknown}; attacks: {', '.join(options)}")
    out = Path(out)
    if not out.is_file():
        raise GuardVLAError(f"{out} is missing: the frontier report (experiments.frontier.run) comes first")
    report = json.loads(out.read_text())
    order = lambda e: (e["k"], entry_cross(e) or 0.0, entry_budget(e), entry_carriers(e))  # noqa: E731
    held = {entry_at(e): e for e in report.get("multi_key", [])}
    for k in ks:
        at = (k, cross, budget, extra_carriers(carriers, k)) if k > 1 else (1, None, "fixed", ())
        if at not in held:
            held[at], _ = measure_release(cfg, k, cross, progress, budget, carriers)
            held[at]["command"] = command
            log(f"[multi-key K={k}] SR {held[at]['sr']:.2f}, train {held[at]['train_minutes']:.1f} min, p per key "
                + ", ".join(f"{p['p_value']:.2g}" for p in held[at]["per_key"]))
            report["multi_key"] = sorted(held.values(), key=order)
            atomic_write_json(out, report)
    attacked_k = min((k for k, c, b, own in held if k >= 3 and c == cross and b == budget
                      and own == extra_carriers(carriers, k)), default=None)
    done = {(e["attack"], entry_cross(e), entry_budget(e), entry_carriers(e)): e
            for e in report.get("adaptive_one_key", [])}
    for kind in attacks:
        if attacked_k is None:
            raise GuardVLAError("the one-key attacks need a release with at least 3 keys (--multi-key 3)")
        at = (kind, cross, budget, extra_carriers(carriers, attacked_k))
        if at not in done:
            kcfg = release_config(cfg, attacked_k, cross, budget, carriers)
            done[at] = e = attack_with_one_key(kcfg, kind, options[kind], progress, budget)
            e["command"] = command
            log(f"[one key, {kind}] SR {e['sr']:.2f}; key 1 p {e['attacked']['p_value']:.2g} "
                f"{e['attacked']['decision']}; others " + ", ".join(f"{o['p_value']:.2g} {o['decision']}"
                                                                    for o in e["other_keys"]))
            report["adaptive_one_key"] = sorted(done.values(), key=lambda e: (entry_cross(e), entry_budget(e),
                                                                              entry_carriers(e), e["attack"]))
            atomic_write_json(out, report)
    return report


def _p(p: dict) -> str:
    return f"{p['p_value']:.2g}"


def _budget(e: dict) -> str:
    return entry_budget(e) + (f" ({e['recipe_steps']} steps)" if "recipe_steps" in e else "")


def _carriers(e: dict) -> str:
    return ", ".join(e["carriers"]) if entry_carriers(e) else "the run's, every key"


def table(r: dict) -> str:
    """One row per K: SR, training minutes and each key's exact p-value and decision."""
    rows = r.get("multi_key") or []
    if not rows:
        return "(no multi-key release measured yet: `python benchmarks/frontier.py --multi-key 1,3,5`)"
    lines = ["| keys K | negatives with another owner secret | training budget | carriers | SR | train minutes | "
             "exact p of each key | decisions |", "|---|---|---|---|---|---|---|---|"]
    for e in rows:
        decisions = sorted({p["decision"] for p in e["per_key"]})
        cross = "-" if entry_cross(e) is None else f"{entry_cross(e):g}"
        lines.append(f"| {e['k']} | {cross} | {_budget(e)} | {_carriers(e)} | {e['sr']:.2f} | {e['train_minutes']:.1f} | "
                     f"{', '.join(_p(p) for p in e['per_key'])} | {', '.join(decisions)} |")
    lines.append("")
    lines.append("Each key's secret is in a share 1/K of the release's secret-carrying training frames; every key "
                 "reads the same benign-mode observations.")
    return "\n".join(lines)


def one_key_table(r: dict) -> str:
    """One row per attack with key 1: its own test, and the other keys'."""
    rows = r.get("adaptive_one_key") or []
    if not rows:
        return "(no one-key attack measured yet: `python benchmarks/frontier.py --multi-key 1,3,5 --one-key adaptive,invariance`)"
    lines = ["| attack with key 1 | K | negatives with another owner secret | budget | carriers | SR | "
             "key 1: p, decision | other keys: p, decision |", "|---|---|---|---|---|---|---|---|"]
    for e in rows:
        others = "; ".join(f"{_p(o)} {o['decision']}" for o in e["other_keys"])
        lines.append(f"| {e['attack']} ({', '.join(e['options'][:-1])}) | {e['k']} | {entry_cross(e):g} | {_budget(e)} | "
                     f"{_carriers(e)} | {e['sr']:.2f} | "
                     f"{_p(e['attacked'])} {e['attacked']['decision']} | {others} |")
    return "\n".join(lines)
