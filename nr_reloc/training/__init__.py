"""Per-level training of the routing networks (Dong et al., CVPR 2021, sec. 3.3.3).

Supervision comes from the mapping frames: each valid pixel's ground-truth world point (depth + pose)
falls into one node per depth, which gives its route. The network of depth ``d`` learns, for a pixel in a
depth-``d`` node, which child holds it. From depth 1 on, a fraction of the samples (the paper: inlier :
outlier = 3 : 1) is shown with the identity of another node of the same depth and the outlier label, so
the network learns to reject pixels that do not belong to the node it is asked about.

Beyond the paper, training can also show the networks objects the map never saw (``occluder_copies``):
synthetic occluders (:func:`nr_reloc.datasets.occluders.paste_occluders`) are pasted into copies of the
mapping frames, and their pixels are labelled outlier at every level, so that moved furniture or a person
in a query is rejected on its own appearance rather than only when it happens to fall outside a node.
Moved furniture, though, looks like mapped structure at another place; ``moved_copies`` shows the networks
exactly that: a patch cut from another mapping frame (:func:`nr_reloc.datasets.occluders.paste_moved_structure`)
is pasted where that structure is not, and its pixels are labelled outlier at every level too.

Runs unchanged under ``torchrun --nproc_per_node=K``: with ``WORLD_SIZE > 1`` in the environment it joins a
process group (gloo on CPU, nccl on GPU), wraps each network in DistributedDataParallel, splits the batch
between ranks and lets rank 0 alone write checkpoints.

Modules: :mod:`~nr_reloc.training.config` (:class:`TrainingConfig`, the preset schedules),
:mod:`~nr_reloc.training.data` (the training pixels and batch sampling),
:mod:`~nr_reloc.training.distributed` (the torchrun process group) and
:mod:`~nr_reloc.training.loop` (:func:`train_tree`, checkpoints, resume).
"""

from nr_reloc.training.config import DEFAULT_TRAINING, TrainingConfig
from nr_reloc.training.data import Batch, TrainingData, sample_batch
from nr_reloc.training.distributed import DistributedContext
from nr_reloc.training.loop import LevelResult, partial_checkpoint_path, recorded_training, train_tree

__all__ = ["DEFAULT_TRAINING", "Batch", "DistributedContext", "LevelResult", "TrainingConfig", "TrainingData",
           "partial_checkpoint_path", "recorded_training", "sample_batch", "train_tree"]
