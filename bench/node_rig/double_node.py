"""reloc_node with the coordinate-colour test solver (coord_room.py) instead of a trained map.

Usage: double_node.py [--delay SECONDS] [--uncertain-every N] --ros-args ...  (same ROS parameters as reloc_node;
map_dir must still name an existing map directory, its contents are not read).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.node_rig.coord_room import CoordinateColourRelocalizer  # noqa: E402

from nr_reloc.node.main import run  # noqa: E402


def main() -> int:
    argv = sys.argv[1:]
    options = {"--delay": 0.0, "--uncertain-every": 0}
    while argv[:1] and argv[0] in options:
        options[argv[0]] = type(options[argv[0]])(argv[1])
        argv = argv[2:]
    return run([sys.argv[0]] + argv, relocalizer_factory=lambda settings: CoordinateColourRelocalizer(
        delay_s=options["--delay"], uncertain_every=options["--uncertain-every"]))


if __name__ == "__main__":
    sys.exit(main())
