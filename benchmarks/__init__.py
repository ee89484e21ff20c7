"""Throughput and scaling benchmarks against the anchors: ``python -m benchmarks --list`` shows the suites,
``python -m benchmarks SUITE`` runs one (benchmarks/__main__.py); shared helpers in :mod:`benchmarks.common`."""
