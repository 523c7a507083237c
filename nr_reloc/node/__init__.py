"""ROS 2 layer of nr_reloc: the ``reloc_node`` node, message conversions and the synchronizer.

Only this package (and nr_reloc.bags) imports ROS; ``sync`` is pure Python.
"""
