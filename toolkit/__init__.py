"""lidar-label-transfer: label transfer from segmented images to mobile-mapping point clouds.

Data flows one way through the subpackages::

    io -> geometry -> transfer -> occupancy -> features -> cleaning -> evaluation

``viz`` and ``tools`` sit on top and import from here, never the reverse.
"""

__version__ = "0.1.0"
