"""ROS 2 layer of nr_reloc: the ``reloc_node`` node, its parameters, outputs and the synchronizer.

Only this package, nr_reloc.bags, nr_reloc.cli and the message conversions it shares with the bags
(:mod:`nr_reloc.rosmsg`) import ROS; ``sync`` is pure Python.
"""
