"""The fuzz study's harness (bad inputs at every boundary, hostile servers, audit-log tampering): a test tool kept
out of the library ``guardvla`` (which never imports it). ``benchmarks/fuzz.py`` runs it into
benchmarks/results/fuzz.json; ``tests/test_fuzz.py`` and ``tests/test_trust.py`` run its cases as tests."""
