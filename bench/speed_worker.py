"""One relocalizer of bench_speed.py in its own process: the code of one source tree, one torch thread.

Started as ``python bench/speed_worker.py --root TREE --map MAP --data DATA``; ``TREE``'s ``nr_reloc``
is imported (the tree under test: this checkout, or a worktree of an earlier commit). Reads one
request per line on stdin, ``<set> <frame index>`` with set ``clean`` or ``occN`` (occluder set N,
the occluders of bench_relocalization.py), relocalizes that frame and answers one JSON line:
``{"set", "frame", "success", "reason", "T_world_cam", "timings_ms"}``. The first line it writes,
before any request, is ``{"ready": true, "nr_reloc": <path of the imported package>}``.
"""

from __future__ import annotations

import argparse
import json
import sys


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--root", required=True, help="source tree whose nr_reloc is measured")
    ap.add_argument("--map", required=True)
    ap.add_argument("--data", required=True)
    args = ap.parse_args()
    sys.path.insert(0, args.root)

    import numpy as np
    import torch

    torch.set_num_threads(1)
    import nr_reloc
    from nr_reloc.datasets import open_sequence
    try:
        from nr_reloc.datasets.occluders import paste_occluders
    except ImportError:  # the source trees from before the occluder paster had a module of its own
        from nr_reloc.datasets.synthetic import paste_occluders
    from nr_reloc.pipeline import Relocalizer

    reloc = Relocalizer.from_map_dir(args.map)
    sequences: dict[int, object] = {}

    def frame(kind: str, index: int):
        seq = sequences.get(index)
        if seq is None:
            seq = sequences[index] = open_sequence(args.data, indices=[index])
        f = seq[0]
        if kind == "clean":
            return f
        k = int(kind[3:])
        # The occluders of bench_relocalization.OccludedSequence: seed = frame index + 100003 x set.
        return paste_occluders(f, np.random.default_rng(index + 100003 * k), (0.2, 0.4))

    print(json.dumps({"ready": True, "nr_reloc": nr_reloc.__file__}), flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        kind, index = line.split()
        res = reloc.relocalize(frame(kind, int(index)))
        T = None if res.T_world_cam is None else np.asarray(res.T_world_cam).tolist()
        print(json.dumps({"set": kind, "frame": int(index), "success": bool(res.success), "reason": res.reason,
                          "T_world_cam": T, "timings_ms": {k: float(v) for k, v in res.timings_ms.items()}}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
