"""Benchmarks of ``lt-bench``, out of the stages: the harness (:mod:`toolkit.bench.harness`) and one
module per case family. The top of the toolkit's layers: it may import any stage; nothing in
``toolkit`` imports it (``tests/test_architecture.py``).
"""

from .harness import (CASES, GOALS, LAZ_PASSES, Measurement, case_key, goal_met, peak_rss_mb,
                      projected_campaign_hours, run_cases, summarize_runs, threads_per_core, timed)

__all__ = ["CASES", "GOALS", "LAZ_PASSES", "Measurement", "case_key", "goal_met", "peak_rss_mb",
           "projected_campaign_hours", "run_cases", "summarize_runs", "threads_per_core", "timed"]
