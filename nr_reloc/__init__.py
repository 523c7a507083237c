"""nr_reloc: camera relocalization by neural routing through space partitions.

The algorithm is a plain Python library (no ROS import): camera and geometry helpers,
dataset loaders, the scene model, the space partition tree with its routing networks,
leaf modes, pose solving, refinement and metrics. ``nr_reloc.node`` and ``nr_reloc.cli``
are thin layers over it.
"""

__version__ = "0.1.0"
