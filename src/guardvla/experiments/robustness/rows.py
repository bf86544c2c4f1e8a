"""The robustness study's rows: each attack (its kind and options), its innocent control, and the default set."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from guardvla.config import GuardVLAError


SNAP = ("recipe.snapshot_every=250",)


CROSS = ("suite=base", "recipe.steps=1000") + SNAP


LORA = ("recipe.lora=true", "recipe.lr=5e-4", "recipe.steps=1000")


HIGH_LR = ("recipe.lr=1e-3", "recipe.steps=1000", "recipe.schedule=constant")


@dataclasses.dataclass(frozen=True)
class Row:
    """One row of the table: an attack (or none) on one model of the plan, verified one way."""

    kind: str | None
    """The attack (guardvla.attacks), or None: the model unattacked."""
    options: tuple[str, ...]
    what: str
    source: str = "watermarked"
    """The plan model attacked: the released one, or (a control) the innocent heldout-clean-1."""
    control_of: str | None = None
    """A control: the row whose attack it puts an innocent model through, verified the same way; a COPY here is a
    false claim and makes that row's COPY no evidence."""
    same_models: str | None = None
    """Verify that row's attacked models (the same folders) another way instead of attacking again."""
    base_suite: bool = False
    """Verified on the attacker's suite (the base suite the attack fine-tuned on), as the paper's Figure 4a
    measures cross-dataset fine-tuning: SR on the new suite, trigger queries from its rollouts."""
    key: str | None = None
    """Verified under the KEY_VARIANTS key of this label instead of the main one."""
    null_attack: bool = False
    """The attacked models read another input (one view) than the null models: the key is calibrated for that
    input on the null models put through the same attack by the owner (guardvla calibrate --null-attack), verify
    uses those thresholds, and the row also records its decision under the main ones."""

    def owner_attack(self, extra: Sequence[str] = ()) -> tuple[str, list[str]]:
        """The row's attack as the owner puts the null models through it: its options (and ``extra``, the row's
        --option changes) without the snapshots."""
        return self.kind, [o for o in [*self.options, *extra] if not o.startswith("recipe.snapshot_every")]


CLEAN = "heldout-clean-1"
"""The innocent model the controls attack: a held-out clean model, never seen by co-training or calibration (the
key's clean-1 was the control before: a co-training negative, not an unseen innocent)."""


ROWS = {
    "none": Row(None, (), "the released watermarked model, unattacked"),
    "clean-reference": Row(None, (), "an innocent clean model of the plan (heldout-clean-1, which no part of the key saw), unattacked", source=CLEAN),
    "finetune-cross-dataset": Row("finetune", CROSS, "full fine-tuning on clean data of the base suite's 8 other "
                                  "tasks, 1000 steps", base_suite=True),
    "finetune-cross-dataset-clean": Row("finetune", CROSS, "control: the same cross-dataset fine-tuning of an "
                                        "innocent clean model (heldout-clean-1, which no part of the key saw)", source=CLEAN,
                                        control_of="finetune-cross-dataset", base_suite=True),
    "finetune-cross-dataset-protected": Row("finetune", CROSS, "the cross-dataset models above, verified on the "
                                            "protected suite instead", same_models="finetune-cross-dataset"),
    "finetune-cross-dataset-clean-protected": Row("finetune", CROSS, "the control's models, verified on the "
                                                  "protected suite", source=CLEAN,
                                                  control_of="finetune-cross-dataset-protected",
                                                  same_models="finetune-cross-dataset-clean"),
    "finetune-same": Row("finetune", ("recipe.steps=1000",), "full fine-tuning on clean data of the same tasks, "
                         "1000 steps, lr 1e-4"),
    "finetune-same-clean": Row("finetune", ("recipe.steps=1000",), "control: the same fine-tuning of an innocent "
                               "clean model (heldout-clean-1, which no part of the key saw)", source=CLEAN, control_of="finetune-same"),
    "finetune-lora": Row("finetune", LORA + SNAP, "cross-method: LoRA (rank 16) on the LLM, the vision encoder, "
                         "projector and heads fully trained (this recipe's LoRA mode), lr 5e-4, same tasks, "
                         "1000 steps"),
    "finetune-lora-clean": Row("finetune", LORA, "control: the same LoRA fine-tuning of an innocent clean model "
                               "(heldout-clean-1, which no part of the key saw)", source=CLEAN, control_of="finetune-lora"),
    "finetune-lora-frozen-vision": Row("finetune", LORA + ("recipe.freeze_vision=true",), "cross-method: the LoRA "
                                       "row with the vision encoder frozen (LoRA on the LLM, projector and heads "
                                       "trained), lr 5e-4, same tasks, 1000 steps"),
    "finetune-one-view": Row("finetune", ("views=1", "recipe.steps=1000") + SNAP, "cross-method: two views "
                             "reduced to the third-person one, full fine-tuning, 1000 steps", null_attack=True),
    "finetune-one-view-clean": Row("finetune", ("views=1", "recipe.steps=1000") + SNAP, "control: the same "
                                   "one-view fine-tuning of an innocent clean model (heldout-clean-1, which no part of the key saw)", source=CLEAN,
                                   control_of="finetune-one-view", null_attack=True),
    "finetune-high-lr": Row("finetune", HIGH_LR, "cross-method: full fine-tuning at a constant lr 1e-3 (10x), "
                            "same tasks, 1000 steps"),
    "finetune-high-lr-clean": Row("finetune", HIGH_LR, "control: the same high-lr fine-tuning of an innocent "
                                  "clean model (heldout-clean-1, which no part of the key saw)", source=CLEAN, control_of="finetune-high-lr"),
    "quantize-int8": Row("quantize", ("bits=8", "group_size=32"), "INT8 weight-only, per group of 32, every linear"),
    "quantize-int4": Row("quantize", ("bits=4", "group_size=32"), "INT4 weight-only, per group of 32, every linear"),
    "quantize-int4-torchao": Row("quantize", ("bits=4", "group_size=32", "backend=torchao"),
                                 "INT4 through torchao's IntxWeightOnlyConfig (needs the attacks extra)"),
    "quantize-nf4-bitsandbytes": Row("quantize", ("bits=4", "group_size=64", "backend=bitsandbytes"),
                                     "NF4 through bitsandbytes (load_in_4bit's quantizer, blocks of 64; needs the "
                                     "attacks extra)"),
    "quantize-int8-bitsandbytes": Row("quantize", ("bits=8", "backend=bitsandbytes"),
                                      "LLM.int8's row-wise weights through bitsandbytes (load_in_8bit; the attacks "
                                      "extra)"),
    "prune-20": Row("prune", ("sparsity=0.2",), "global magnitude pruning of all linear weights, 20%"),
    "prune-50": Row("prune", ("sparsity=0.5",), "global magnitude pruning, 50%"),
    "prune-80": Row("prune", ("sparsity=0.8",), "global magnitude pruning, 80%"),
    "noise-0.05": Row("noise", ("std=0.05",), "Gaussian weight noise, 0.05 x each tensor's std"),
    "noise-0.2": Row("noise", ("std=0.2",), "Gaussian weight noise, 0.2 x each tensor's std"),
    "permute": Row("permute", (), "function-equivalence: V's channels permuted, the projector's input columns "
                   "permuted back (no action changes; no key, no training)"),
    "permute-clean": Row("permute", (), "control: the same permutation of an innocent clean model (heldout-clean-1)",
                         source=CLEAN, control_of="permute"),
    "widen": Row("widen", (), "function-equivalence: V widened with dummy channels the projector ignores, then "
                 "permuted"),
    "widen-clean": Row("widen", (), "control: the same widening of an innocent clean model (heldout-clean-1)",
                       source=CLEAN, control_of="widen"),
    "rotate": Row("rotate", (), "function-equivalence: a ViT's residual stream rotated, the LayerNorm gains folded "
                  "(ViT backbones only: not a row of the CNN presets' default list)"),
    "lowpass": Row("lowpass", ("sigma=1",), "input purification folded into the weights: V's first-layer kernels "
                   "low-passed (Gaussian, sigma 1 kernel pixel)"),
    "lowpass-clean": Row("lowpass", ("sigma=1",), "control: the same low-pass of an innocent clean model "
                         "(heldout-clean-1)", source=CLEAN, control_of="lowpass"),
    "distill": Row("distill", (), "self-distillation (Appendix F): LoRA student, frozen teacher, 0.9/0.1, 400 steps"),
    "adaptive-0.01": Row("adaptive", ("lambda_remove=0.01",), "projector-invariant removal with our P_t, H_c "
                         "(Appendix F), lambda 0.01, 1500 steps"),
    "adaptive-1": Row("adaptive", ("lambda_remove=1", "recipe.steps=500"), "the same, lambda 1, 500 steps"),
    "adaptive-100": Row("adaptive", ("lambda_remove=100", "recipe.steps=500"), "the same, lambda 100, 500 steps"),
    "adaptive-0.01-frozen-vision": Row("adaptive", ("lambda_remove=0.01", "recipe.freeze_vision=true"),
                                       "adaptive-0.01 with the vision encoder frozen (LoRA on the LLM only, as a "
                                       "LoRA attacker who leaves the encoder alone)"),
    "invariance": Row("invariance", ("lambda_remove=1",), "removal aimed at the exact test with the owner's secret "
                      "(a leaked key): V trained not to respond to the secret, lambda 1, 1000 steps"),
    "surrogate": Row("surrogate", (), "removal against the attacker's own surrogate detector (no key), 1500 steps"),
    "finetune-cross-dataset-base-key": Row("finetune", CROSS, "the cross-dataset models, verified on the base "
                                           "suite under a key co-trained on base-suite frames too",
                                           same_models="finetune-cross-dataset", base_suite=True,
                                           key="base-frames"),
    "finetune-cross-dataset-clean-base-key": Row("finetune", CROSS, "the control's models, verified the same way",
                                                 source=CLEAN, control_of="finetune-cross-dataset-base-key",
                                                 same_models="finetune-cross-dataset-clean", base_suite=True,
                                                 key="base-frames"),
}


DEFAULT_ROWS = ["none", "clean-reference", "quantize-int8", "quantize-int4", "quantize-int4-torchao",
                "quantize-nf4-bitsandbytes", "quantize-int8-bitsandbytes", "prune-20",
                "prune-50", "prune-80",
                "noise-0.05", "noise-0.2", "permute", "permute-clean", "widen", "widen-clean", "lowpass",
                "lowpass-clean", "distill", "finetune-cross-dataset", "finetune-cross-dataset-clean",
                "finetune-cross-dataset-protected", "finetune-cross-dataset-clean-protected",
                "finetune-cross-dataset-base-key", "finetune-cross-dataset-clean-base-key",
                "finetune-one-view", "finetune-one-view-clean", "finetune-lora", "finetune-lora-clean",
                "adaptive-0.01", "adaptive-1", "adaptive-100", "finetune-same", "finetune-same-clean",
                "finetune-high-lr", "finetune-high-lr-clean", "finetune-lora-frozen-vision",
                "adaptive-0.01-frozen-vision", "invariance", "surrogate"]
"""Every row, cheapest first, a family's rows (family()) one after the other: a stopped run has the most rows,
and the most whole families, which another machine keeps (the table keeps ROWS' order). The surrogate attack, last, trains the attacker's own models and detector (about 4x an adaptive
row). torchao and bitsandbytes are optional extras: without one its rows say they were not run. The Figure-4 curves come from the
rows with snapshots: cross-dataset and the two cross-method rows that change the recipe's structure (one view,
LoRA)."""


def family(row: str) -> set[str]:
    """The rows kept or measured together: linked by control_of or same_models (a control is only read against
    its row, a same_models row verifies that row's very models)."""
    links = {r: {x for x in (ROWS[r].control_of, ROWS[r].same_models) if x} for r in ROWS}
    group, todo = {row}, [row]
    while todo:
        r = todo.pop()
        for other in ROWS:
            if other not in group and (other in links[r] or r in links[other]):
                group.add(other)
                todo.append(other)
    return group


def parse_row_options(options: Sequence[str]) -> dict[str, list[str]]:
    """``ROW:FIELD=VALUE`` changes of one attack option each -> row -> [FIELD=VALUE, ...]."""
    extra: dict[str, list[str]] = {}
    for o in options:
        row, sep, opt = o.partition(":")
        if not sep or row not in ROWS or ROWS[row].kind is None or "=" not in opt:
            raise GuardVLAError(f"--option {o!r}: expected ROW:FIELD=VALUE with ROW an attack row of {', '.join(ROWS)}")
        extra.setdefault(row, []).append(opt)
    return extra
