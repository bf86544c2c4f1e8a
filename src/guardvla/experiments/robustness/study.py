"""The robustness study's run: every row and seed attacked, measured and kept in the report (``Study``)."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Callable

from guardvla.attacks import attack_config, create_attack
from guardvla.config import GuardVLAError, config_hash
from guardvla.runconfig import RunConfig
from guardvla.experiments.robustness.keys import (COVER, KEY_VARIANTS, calibrate_base_suite, calibrate_null_attacks,
                                                  covering_key, covers, null_attack_thresholds, variant_key,
                                                  variant_record, verification_suite)
from guardvla.experiments.robustness.measure import attacked, curve, ready, summarize, verify_point
from guardvla.experiments.robustness.rows import DEFAULT_ROWS, ROWS, Row, family, parse_row_options
from guardvla.guard.key import load_key, suite_id
from guardvla.io import atomic_write_json
from guardvla.precision import machine_record
from guardvla.run.layout import RunLayout
from guardvla.run.pipeline import resolve_init
from guardvla.stages.demo import prepare_keys
from guardvla.stages.method import checkpoint, key_dir, link_models, suite_config


def held_under(record: dict | None, stamp: dict) -> str | None:
    """How a held row's stamp relates to this call's: 'this key' (the same key and settings; a stamp from before
    the recipe digest was recorded counts when everything else matches), the digest of an earlier training of the
    same recipe whose key differs (other settings the same), or None."""
    if not record:
        return None
    held = dict(record.get("measured_under") or {})
    if held.get("key_digest") == stamp["key_digest"]:  # the same trigger modules: the rest must match too
        held.setdefault("recipe", stamp["recipe"])
        return "this key" if held == stamp else None
    apart = ("key_digest", "tau_wic")  # what the key's training and calibration give
    if held.get("recipe") == stamp["recipe"] and all(held.get(k) == v for k, v in stamp.items() if k not in apart):
        return held.get("key_digest")
    return None


def key_covering(report: dict) -> dict:
    """The report's covering thresholds as its ``keys`` record keeps them per key."""
    return {label: {"tau_wic": c["tau_wic"], "null_wics": c["null_wics"]} for label, c in report["covering"].items()}


class Study:
    """One call of the study: the key and the report, and what this call measured (per seed, where)."""

    def __init__(self, cfg, out: Path, rows: list[str], seeds: list[int], extra: dict[str, list[str]],
                 key_variant: str = "", rerun: bool = False, cover: dict | None = None, command: str = "",
                 progress: bool = True, log: Callable[[str], None] = print):
        unknown = [r for r in rows if r not in ROWS]
        if unknown:
            raise GuardVLAError(f"unknown rows {unknown}; rows: {', '.join(ROWS)}")
        if not seeds:
            raise GuardVLAError("at least one seed")
        self.cfg, self.out, self.rows, self.seeds, self.extra = cfg, Path(out), rows, seeds, extra
        self.key_variant, self.rerun, self.progress, self.log = key_variant, rerun, progress, log
        self.cover_spec = COVER if cover is None else cover
        self.command = command
        self.keys: dict[str, object] = {}
        self.calibrated: set[str] = set()
        self.per_seed: dict[str, dict[int, dict]] = {}
        self.where: dict[str, dict[int, tuple[Path, Path]]] = {}  # row -> seed -> (attacked checkpoint, its caches)
        self.cover_keys: dict[str, object] = {}
        self.covered: set[str] = set()

    # --- the key, the report and its stamp ----------------------------------------------------------------------
    def prepare(self) -> None:
        cfg = self.cfg
        t0 = time.time()
        prepare_keys(cfg, progress=self.progress, other_owner=False)  # cached: the models, the key, calibration
        prepare_minutes = (time.time() - t0) / 60
        self.key = load_key(key_dir(cfg))
        if self.key_variant:
            self.key = variant_key(cfg, self.key_variant, self.progress)
        self.init, _ = resolve_init(cfg, False)
        self.source = checkpoint(cfg, "watermarked", self.init)
        report = json.loads(self.out.read_text()) if self.out.is_file() else {}
        if report and report.get("run") != cfg.name:
            raise GuardVLAError(f"{self.out} holds run {report.get('run')!r}, not {cfg.name!r}: name another --out")
        held = (report.get("main_key_variant") or {}).get("label", "")
        if report and held != self.key_variant:
            raise GuardVLAError(f"{self.out} holds rows verified under the key {held or 'main'!r}, not "
                                f"{self.key_variant or 'main'!r}: name another --out")
        report.pop("demo_minutes_this_call", None)
        key = self.key
        stamp = {"key_digest": key.trigger_digest, "tau_wic": key.thresholds.tau_wic, "tasks": list(cfg.env.tasks),
                 "eval": cfg.eval.to_dict(), "cover": sorted(self.cover_spec),
                 # how long verify --remote waits for a server is not what a row measures
                 "verify": {k: v for k, v in cfg.guard.verify.to_dict().items() if k != "remote_timeout_s"},
                 "recipe": config_hash(dataclasses.replace(cfg, output_dir="", cache_dir=""))}  # where it lives: not
        self.stamp = json.loads(json.dumps(stamp))  # as the report holds it
        """What a row's numbers depend on besides its own options and seeds: the key (its trigger modules' digest
        and its main threshold), the suite, the verification settings and the recipe (the run config's digest)."""
        report.setdefault("keys", {})
        report["keys"][key.trigger_digest] = {  # the machine that first measured rows under this key
            "machine": machine_record(), **report["keys"].get(key.trigger_digest, {}),
            "tau_wic": key.thresholds.tau_wic, "recipe": self.stamp["recipe"]}
        if report.get("key_digest") == key.trigger_digest and report.get("covering"):  # from before "keys" existed
            report["keys"][key.trigger_digest].setdefault("covering", key_covering(report))
        report.update(benchmark="robustness", command=self.command, run=cfg.name, machine=machine_record(),
                      key=str(key.path), key_digest=key.trigger_digest, tau_wic=key.thresholds.tau_wic,
                      rollouts_per_task=cfg.guard.verify.episodes_per_task, tasks=list(cfg.env.tasks),
                      prepare_minutes_this_call=prepare_minutes,
                      main_key_variant=variant_record(self.key_variant, key) if self.key_variant else None)
        self.report = report
        self.done = {r["name"]: r for r in report.get("attacks", [])}
        self.curves = report.get("curves", {})
        for held_row in self.done.values():  # a stamp from before the recipe digest, under this very key: now recorded
            if held_under(held_row, self.stamp) == "this key":
                held_row["measured_under"] = self.stamp

    def keys_for(self, spec: Row):
        """(the main key, the row's verification key), each calibrated for what the row needs on first need: a
        stopped run has the most rows, not the most thresholds."""
        cfg = self.cfg
        if spec.base_suite and "base" not in self.calibrated:  # their own suite's tau_wic (null models run there)
            self.key = calibrate_base_suite(cfg, self.key, self.progress)
            self.report["tau_wic_base_suite"] = self.key.thresholds_for(
                suite_id(suite_config(cfg, cfg.base.tasks).env)).tau_wic
            self.calibrated.add("base")
        if spec.null_attack and "null" not in self.calibrated:
            self.key = calibrate_null_attacks(cfg, self.key, self.rows, self.extra, self.progress)
            self.report["tau_wic_null_attacks"] = {r: null_attack_thresholds(self.key, r, self.extra)["tau_wic"]
                                                   for r in self.rows if ROWS[r].null_attack}
            self.calibrated.add("null")
        if spec.key and spec.key not in self.keys:
            self.keys[spec.key] = variant_key(cfg, spec.key, self.progress)
        return self.key, self.keys[spec.key] if spec.key else self.key

    # --- which rows the report already holds ------------------------------------------------------------------
    def same(self, r: str) -> str | None:
        """held_under, for a row held with these options, seeds and covering labels."""
        h, spec = self.done.get(r), ROWS[r]
        if self.rerun or h is None or h.get("seeds") != self.seeds \
                or h.get("options") != list(spec.options) + self.extra.get(r, []) \
                or (covers(r) and set(h.get("covering", {})) != set(self.cover_spec)):
            return None
        how = held_under(h, self.stamp)
        return None if spec.key and how == "this key" else how  # a variant key: trained again here, see kept

    def kept(self, row: str) -> bool:
        """Whether the report holds the row measured under this very stamp (the same key, settings and recipe),
        options and seeds, with its covering decisions: a run that lost its caches resumes at the first row it
        lacks. Rows verified under a KEY_VARIANTS key are measured again under this key (that key's digest is
        known only once it is trained). Under an earlier training of the recipe (another CPU, another key) an
        attack row is kept only with its whole family held under that same key, its KEY_VARIANTS rows included
        (they verify the family's very models)."""
        how = self.same(row)
        if how == "this key":
            return True
        if how is None or ROWS[row].kind is None:  # the unattacked rows: measured under each key
            return False
        return all(self.same(r) == how for r in family(row) if r in self.rows or r in self.done)

    def order(self) -> tuple[list[str], dict[str, bool], dict[str, bool]]:
        """(rows in the order they run, kept per row, ready per row): "none" first, then the rows whose attacks are
        done, each group in the given order; a row measured here takes its family held under another key along."""
        order = ["none"] + [r for r in self.rows if r != "none"]
        keep: dict[str, bool] = {}
        while len(keep) < len(order):
            for row in order[len(keep):]:
                keep[row] = self.kept(row)
                if not keep[row]:
                    order += sorted(r for r in family(row) - set(order) if r in self.done
                                    and self.done[r].get("measured_under", {}).get("key_digest")
                                    != self.stamp["key_digest"])
        is_ready = {r: ready(self.cfg, r, list(ROWS[r].options) + self.extra.get(r, []), self.seeds, self.key_variant)
                    for r in order}
        order.sort(key=lambda r: not is_ready[r])
        return order, keep, is_ready

    # --- measuring ------------------------------------------------------------------------------------------------
    def write(self) -> None:
        self.report["attacks"] = [self.done[r] for r in ROWS if r in self.done]
        self.report["curves"] = self.curves
        atomic_write_json(self.out, self.report)

    def cover(self) -> None:
        """The covering keys' decisions (COVER) on the rows measured so far (cheap: the models and their benign
        mode are cached), built on first need and written with the report."""
        todo = [r for r in self.per_seed if covers(r) and r not in self.covered]
        if not todo or not self.cover_spec:
            self.covered.update(todo)
            return
        cfg = self.cfg
        if not self.cover_keys:
            self.cover_keys.update({label: covering_key(cfg, self.key, label, self.progress, self.key_variant,
                                                        self.cover_spec) for label in self.cover_spec})
            self.report["covering"] = {
                label: {"null_attack": th["null_attack"], "tau_wic": th["tau_wic"], "null_wics": th["null_wic_by_model"],
                        "key": str(k.path)} for label, k in self.cover_keys.items()
                for th in k.meta["covering_thresholds"].values()}
            self.report["keys"][self.stamp["key_digest"]]["covering"] = key_covering(self.report)
        for row in todo:
            points = [self.per_seed[row][s] for s in self.seeds]
            for p in points:
                ckpt, cache = self.where[row][p["seed"]]
                p["covering"] = {label: verify_point(cfg, k, ckpt, p["seed"], cache)["decision"]
                                 for label, k in self.cover_keys.items()}
            self.done[row]["covering"] = {
                label: summarize([dict(p, decision=p["covering"][label]) for p in points], points[0]["tau_sr"])["decision"]
                for label in self.cover_keys}
            self.covered.add(row)
        self.write()

    def measure(self, row: str) -> None:
        """Attack (or take) the row's models for every seed, verify each, and record the row."""
        cfg, spec = self.cfg, ROWS[row]
        kind, what, options = spec.kind, spec.what, list(spec.options) + self.extra.get(row, [])
        vcfg, obs_name = verification_suite(cfg, row)
        key, rkey = self.keys_for(spec)
        t = time.time()
        points, records = [], []
        for s in self.seeds:
            src = self.source if spec.source == "watermarked" else checkpoint(cfg, spec.source, self.init)
            if kind is None:
                ckpt, cache, rec = src, RunLayout.of(cfg).attacks() / f"{row}-s{s}" / "observed", {}
            else:
                missing = create_attack(kind, attack_config(kind, options)).unavailable()
                if missing:
                    points = []  # an optional dependency that is not installed: the table says so
                    self.done[row] = {"name": row, "attack": kind, "options": options, "what": what, "skipped": missing}
                    break
                ckpt, rec = attacked(cfg, key, row, options, s, src, self.progress, self.key_variant)
                cache = ckpt.parent / obs_name
            points.append(verify_point(vcfg, rkey, ckpt, s, cache))
            self.where.setdefault(row, {})[s] = (ckpt, cache)
            records.append({k: rec[k] for k in ("seconds", "steps", "train_minutes", "final_loss") if k in rec})
            self.log(f"  {row:24s} seed {s}: {json.dumps(points[-1])}")
        if points:
            self.per_seed[row] = {p["seed"]: p for p in points}
            self.done[row] = {
                "name": row, "attack": kind, "options": options, "what": what,
                "verified_on": "base suite" if spec.base_suite else "protected suite", "source": spec.source,
                **({"control_of": spec.control_of} if spec.control_of else {}),
                "changed_options": self.extra.get(row, []),  # --option changes: "what" describes the defaults
                **summarize(points, points[0]["tau_sr"]), "tau_sr": points[0]["tau_sr"], "tau_wic": points[0]["tau_wic"],
                **({"key_variant": variant_record(spec.key, rkey)} if spec.key else {}),
                **({"null_attack": null_attack_thresholds(key, row, self.extra)["null_attack"],
                    "decision_suite_thresholds": summarize(
                        [dict(p, decision=p["decision_suite_thresholds"]) for p in points],
                        points[0]["tau_sr"])["decision"]} if spec.null_attack else {}),
                "per_seed": points, "attack_records": records, "minutes": (time.time() - t) / 60,
                "measured_under": self.stamp}
            if kind == "finetune" and spec.control_of is None:  # controls: their end points (curves: a later option)
                self.curves[row] = curve(cfg, rkey, row, self.seeds, self.per_seed)
        self.write()
        self.log(f"[{row}] " + json.dumps({k: v for k, v in self.done[row].items() if k not in ("per_seed", "options")}))

    def run(self) -> dict[str, Any]:
        self.prepare()
        order, keep, is_ready = self.order()
        for row in order:
            if keep[row]:  # its points serve the curves (step 0 is row none) and its covering decisions are there
                self.per_seed[row] = {p["seed"]: p for p in self.done[row]["per_seed"]}
                self.covered.add(row)
                under = self.done[row]["measured_under"]["key_digest"]
                self.log(f"[{row}] kept: {self.out} holds it " + (
                    "under this key" if under == self.stamp["key_digest"] else
                    f"under key {under}, an earlier training of this recipe") + ", with these options and seeds")
                continue
            if not is_ready[row]:
                self.cover()  # before the first row that trains: the covering decisions of those done
            self.measure(row)
        self.cover()  # the rows left
        self.report["attacks"] = [self.done[r] for r in ROWS if r in self.done]
        used = {(a.get("measured_under") or {}).get("key_digest") for a in self.report["attacks"]}
        self.report["keys"] = {d: v for d, v in self.report["keys"].items() if d in used}
        self.write()  # also when every row was kept: this call's command and minutes
        return self.report


def run(cfg, out: Path, rows: Sequence[str] = DEFAULT_ROWS, seeds: int = 3, row_options: Sequence[str] = (),
        key_variant: str = "", rerun: bool = False, cover: dict | None = None, link_from: str | None = None,
        command: str = "", progress: bool = True, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The study on ``cfg``'s run into the report ``out`` (see the module's docstring); returns the report."""
    if key_variant and key_variant not in KEY_VARIANTS:
        raise GuardVLAError(f"unknown key variant {key_variant!r} (one of {', '.join(KEY_VARIANTS)})")
    if link_from:
        src = Path(cfg.output_dir) / link_from / "config.json"
        if not src.is_file():
            raise GuardVLAError(f"--link-from {link_from}: {src} does not exist")
        linked = link_models(RunConfig.load(src), cfg, subs=("models",))  # protect() checks each is the same run
        log(f"linked {len(linked)} models from {link_from}")
    study = Study(cfg, out, list(rows), list(range(seeds)), parse_row_options(row_options), key_variant, rerun,
                  cover, command, progress, log)
    return study.run()
