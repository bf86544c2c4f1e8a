"""The robustness study: post-release attacks on the protected model, each verified with the owner's key.

``run`` builds (or reuses, every stage is cached) the preset's models, the owner's key and its calibration
(guard.demo.prepare_keys; ``link_from`` links the models of another run trained with the same recipe: each is
checked to be the same training run, or refused). Then, for each row of ROWS and each seed s, it attacks the
watermarked model (guardvla.attacks, attack seed s; the weight-space attacks without randomness are the same model
for every seed), runs the attacked model in benign mode from the seed's own initial states (eval.init_seed + 1000
s: the SR and the recorded trigger-mode queries differ per seed) and verifies it with the owner's key. A row
reports SR, WIC and (keys with the exact test) the weakest seed's p-value, sr_ok (mean SR >= tau_sr) and the
decision (the same for every seed, or 'MIXED' with the count of each). Row ``none`` is the released model itself
and ``clean-reference`` an innocent clean model no part of the key saw, unattacked: the scale against which the
attacked rows read; each attack's control puts that innocent through the same attack. The fine-tuning rows keep
snapshots along the way, from which the curves of SR and WIC against fine-tuning steps are measured (paper
Figure 4). The attacked models live in runs/<run>/attacks/<row>-s<seed>-<digest of the attack's options> and are
reused when the same attack was run.

The report is written (atomically) after every row. Rows it already holds under the same key (the digest of its
trigger modules and its threshold), suite, verification settings, options and seeds are kept, so a run that lost
its caches trains again only what it needs for the rows it lacks (rows under a KEY_VARIANTS key are measured
again); ``rerun`` measures them again. A new machine whose CPU computes floats differently trains the same recipe
into a key that is not bitwise the same: the attack rows measured under an earlier training of this very recipe
(its config digest) are kept too, each with its own key's digest and thresholds (report field ``keys``), and only
as a whole family (a row, its control and the rows verifying the same models: compared under one key or not at
all); the unattacked rows are measured again under the new key. ``benchmarks/robustness.py`` is its command line.

The package: rows.py (ROWS, Row, the default rows), keys.py (key variants, covering keys, the calibrations
rows need), measure.py (an attacked model per row and seed, verified; summaries, curves, the figure), study.py
(``Study``, ``run``), tables.py (the report's tables and values).
"""

from __future__ import annotations

from guardvla.experiments.robustness.rows import (CLEAN, CROSS, DEFAULT_ROWS, HIGH_LR, LORA, ROWS, Row, SNAP, family,
                                                  parse_row_options)
from guardvla.experiments.robustness.keys import (COVER, KEY_VARIANTS, KeyVariant, calibrate_base_suite,
                                                  calibrate_null_attacks, covering_key, covers, null_attack,
                                                  null_attack_thresholds, variant_key, variant_record,
                                                  verification_suite)
from guardvla.experiments.robustness.measure import (attack_folder, attacked, curve, draw, plot_curves, ready,
                                                     seed_config, summarize, verify_point)
from guardvla.experiments.robustness.study import Study, held_under, key_covering, run
from guardvla.experiments.robustness.tables import covering_table, every_row, keys_note, summary_table, table, values

__all__ = ['CLEAN', 'CROSS', 'DEFAULT_ROWS', 'HIGH_LR', 'LORA', 'ROWS', 'Row', 'SNAP', 'family', 'parse_row_options',
           'COVER', 'KEY_VARIANTS', 'KeyVariant', 'calibrate_base_suite', 'calibrate_null_attacks', 'covering_key',
           'covers', 'null_attack', 'null_attack_thresholds', 'variant_key', 'variant_record', 'verification_suite',
           'attack_folder', 'attacked', 'curve', 'draw', 'plot_curves', 'ready', 'seed_config', 'summarize',
           'verify_point', 'Study', 'held_under', 'key_covering', 'run', 'covering_table', 'every_row', 'keys_note',
           'summary_table', 'table', 'values']
