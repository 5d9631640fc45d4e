"""Voxel occupancy across campaigns (paper section 3.2.3): v_count and v_norm per point."""

from .grid import Grid
from .kernel import CountStats, count_distinct_campaigns, count_distinct_reference

__all__ = ["Grid", "CountStats", "count_distinct_campaigns", "count_distinct_reference"]
