"""Voxel occupancy across campaigns (paper section 3.2.3): v_count and v_norm per point.

``toolkit.occupancy.run(inputs, out, OccupancyOptions(...))`` is the stage (see :mod:`.stage`).
"""

from .kernel import CountStats, count_distinct_campaigns, count_distinct_reference
from .stage import OccupancyOptions, OccupancyReport, run

__all__ = ["CountStats", "count_distinct_campaigns", "count_distinct_reference", "OccupancyOptions", "OccupancyReport",
           "run"]
