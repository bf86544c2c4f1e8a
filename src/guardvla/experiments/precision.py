"""Steps per second of an oft-compact training step and of a trigger-query batch, per precision and option
(``benchmarks/precision.py`` runs it).

Rows (the shipped task model of the embedded default, 96-pixel frames, both views, batch 32 unless named):
``train`` (the recipe's step: augmentation, forward, L1, backward, AdamW), ``train-causal`` (the causal
preset's keyed-head step: the batch twice, with and without the secret, plus the anchor's V), ``trigger-query``
(P_t and H_c swapped in, 64 frames, no gradient); each in fp32 and bf16 autocast (the best of 3 blocks of steps),
and the fp32 train step with one thread, with channels_last images, at batch 16, and (``compile_too``) under
torch.compile. The report holds ``cpu`` (model, torch's capability string, native bf16), ``rows[name,
precision, steps_per_s]`` and ``auto`` (what ``precision='auto'`` chose on this machine) with the machine record.
"""

from __future__ import annotations

import contextlib
import time
from typing import Callable

from guardvla import constants as K, precision as P
from guardvla.config import GuardVLAError
from guardvla.guard.plan import model_plan
from guardvla.guard.trigger import ClassifierHead
from guardvla.models import from_pretrained
from guardvla.run.pipeline import shipped_task_model, task_name
from guardvla.run.presets import get_preset
from guardvla.stages.protect import imprint_objective_for
from guardvla.training.augment import prepare_images


def run(timed_steps: int = 6, compile_too: bool = False, command: str = "", log: Callable[[str], None] = print) -> dict:
    import torch

    cfg = get_preset("causal")
    shipped = shipped_task_model(task_name(cfg))
    init = shipped / "final" if shipped is not None else None
    if init is None:
        raise GuardVLAError("the shipped task model of the embedded default is missing (src/guardvla/assets/task)")
    gen = torch.Generator().manual_seed(0)

    def batch(b: int) -> dict:
        s = cfg.env.image_size
        return {"images": torch.randint(0, 256, (b, 2, 3, s, s), dtype=torch.uint8, generator=gen),
                K.PROPRIO: torch.randn(b, K.PROPRIO_DIM, generator=gen),
                "actions": torch.randn(b, cfg.model.chunk_size, K.ACTION_DIM, generator=gen).clamp(-1, 1),
                K.INSTRUCTION: ["close the drawer"] * b}

    wm = next(m for m in model_plan(cfg.guard, cfg.seed) if m.role == "watermarked")
    transform, causal_loss, _ = imprint_objective_for(cfg, wm, init)

    def train_row(name, precision, b=32, threads=2, channels_last=False, compiled=False, causal=False):
        torch.set_num_threads(threads)
        model = from_pretrained(init)
        model.train()
        fwd = torch.compile(model.loss) if compiled else model.loss
        optim = torch.optim.AdamW([q for q in model.parameters() if q.requires_grad], lr=1e-4)
        ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if precision == "bf16" else contextlib.nullcontext

        def step():
            raw = batch(b)
            if causal:
                raw = transform(raw, gen)
            x = prepare_images(model, raw["images"], True, 0.1, gen)  # (B, NV, C, H, W)
            if channels_last:  # channels_last per view
                x = torch.stack([v.contiguous(memory_format=torch.channels_last) for v in x.unbind(1)], 1)
            raw["images"] = x
            ids, mask = model.tokenizer(raw.pop(K.INSTRUCTION), model.cfg.max_text_len)
            raw.update(text_ids=ids, text_mask=mask)
            with ctx():
                loss = causal_loss(model, raw) if causal else fwd(raw)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()

        return timed(name, precision, step, b=b, threads=threads)

    def query_row(name, precision, b=64):
        torch.set_num_threads(2)
        model = from_pretrained(init).eval()
        p_t = from_pretrained(init).projector
        h_c = ClassifierHead(model.cfg.hidden_size, 256, "mean")
        ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if precision == "bf16" else contextlib.nullcontext

        def step():
            raw = batch(b)
            ids, mask = model.tokenizer(raw.pop(K.INSTRUCTION), model.cfg.max_text_len)
            with torch.no_grad(), ctx(), model.swapped(projector=p_t, head=h_c):
                model({"images": prepare_images(model, raw["images"], False, 0.0, None), K.PROPRIO: raw[K.PROPRIO],
                       "text_ids": ids, "text_mask": mask})

        return timed(name, precision, step, b=b, threads=2)

    def timed(name, precision, step, **extra):
        """Best of 3 blocks of --steps steps after 2 warm-up steps (a row's first steps pay for allocation); bf16
        rows on a CPU without native bf16 are 20x slower: one block of 2 steps."""
        slow = precision == "bf16" and not P.native_bf16()
        steps, blocks = (2, 1) if slow else (timed_steps, 3)
        for _ in range(2):
            step()
        rates = []
        for _ in range(blocks):
            t = time.perf_counter()
            for _ in range(steps):
                step()
            rates.append(steps / (time.perf_counter() - t))
        sps = max(rates)
        log(f"{name:28s} {precision:5s} {sps:8.3f} steps/s")
        return {"name": name, "precision": precision, "steps_per_s": sps, "blocks": rates, **extra}

    rows = []
    for prec in ("fp32", "bf16"):
        rows.append(train_row("train", prec))
        rows.append(train_row("train-causal", prec, causal=True))
        rows.append(query_row("trigger-query", prec))
    rows.append(train_row("train threads=1", "fp32", threads=1))
    rows.append(train_row("train channels_last", "fp32", channels_last=True))
    rows.append(train_row("train batch=16", "fp32", b=16))
    if compile_too:
        rows.append(train_row("train torch.compile", "fp32", compiled=True))
    torch.set_num_threads(2)
    machine = P.machine_record()
    return {"benchmark": "precision", "command": command,
              "cpu": {"model": machine["cpu"], "capability": machine["cpu_capability"],
                      "native_bf16": machine["native_bf16"]},
              "auto": P.auto_precision("cpu"),
              "probe": P.probe() if machine["native_bf16"] else None,
              "timed_steps": timed_steps, "rows": rows, "machine": machine}


# --- tables -----------------------------------------------------------------------------------------------
def table(r: dict) -> str | None:
    """Steps per second per row and precision on the machine that measured them, and what auto chose there."""
    lines = ["| step | precision | steps/s | batch | threads |", "|---|---|---|---|---|"]
    for row in r["rows"]:
        lines.append(f"| {row['name']} | {row['precision']} | {row['steps_per_s']:.3f} | {row['b']} | "
                     f"{row['threads']} |")
    c = r["cpu"]
    lines.append("")
    lines.append(f"{c['model']} (torch capability {c['capability']}, native bf16 {'yes' if c['native_bf16'] else 'no'}); "
                 f"precision auto chose **{r['auto']}** there. `{r['command'].strip()}`")
    return "\n".join(lines)
