"""Studies of the method, each as typed rows (what is trained and measured), ``run()`` and ``table()``; the scripts
under ``benchmarks/`` are thin entry points over them.

- ``evidence``: the exact p-value (guard/evidence.py) on fresh watermarked models and innocent models of many
  recipes that no part of the key saw (benchmarks/evidence.py -> benchmarks/results/evidence.json).
"""
