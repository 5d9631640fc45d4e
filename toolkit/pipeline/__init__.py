"""One command from campaigns to a clean training set: stages, resumability, export, provenance.

The stage *functions* live with their modules (transfer, occupancy, cleaning, ...); this package
only orders them, decides what must run again, and keeps the output directory consistent.
Rendering and the HTML report live in :mod:`viz` (which imports toolkit, never the reverse);
``tools/pipeline.py`` passes them in as extra stages.
"""

from .runner import Stage, StageContext, StageNotApplicable, StageRecord, run_stages, hash_tree

__all__ = ["Stage", "StageContext", "StageNotApplicable", "StageRecord", "run_stages", "hash_tree"]
