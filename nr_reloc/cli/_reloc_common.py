"""Shared pieces of ``nr-reloc eval`` and ``nr-reloc relocalize``: query frames, method construction."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from nr_reloc.config import ConfigError
from nr_reloc.errors import NrRelocError, UsageError

METHODS = ("nr", "baseline")


def parse_frames(spec: str | None, option: str = "--frames") -> list[int] | slice | None:
    """``--frames``: ``"600:1000:10"`` (a slice of positions), ``"600,610,625"`` (a list) or ``"42"``.

    Raises:
        UsageError: not of that form, or a zero step.
    """
    if spec is None or spec == "":
        return None
    s = spec.strip()
    try:
        if ":" in s:
            parts = s.split(":")
            if len(parts) > 3:
                raise ValueError
            nums = [int(p) if p.strip() else None for p in parts] + [None] * (3 - len(parts))
            sel = slice(*nums)
        else:
            sel = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{option} {spec!r}: expected START:STOP[:STEP] or a comma-separated list of frame positions") from None
    if isinstance(sel, slice) and sel.step == 0:
        raise UsageError(f"{option} {spec!r}: the step must not be 0")
    if isinstance(sel, list) and not sel:
        raise UsageError(f"{option} {spec!r} names no frame position")
    return sel


def open_query(sequence: str | None, bag: str | None, frames: str | None, options: dict | None = None):
    """The query FrameSequence: a dataset directory (any layout ``open_sequence`` reads) or a bag,
    restricted to the ``--frames`` positions; ``options`` are open_sequence keywords
    (:func:`nr_reloc.cli._sequence_args.sequence_options`)."""
    from nr_reloc.datasets import select_positions

    options = dict(options or {})
    if (sequence is None) == (bag is None):
        raise UsageError("give the query frames either as QUERY_SEQUENCE or with --bag BAG (exactly one)")
    sel = parse_frames(frames)
    if bag is not None:
        from nr_reloc.datasets import detect_layout

        if detect_layout(bag) != "bag":
            raise UsageError(f"--bag {bag}: not a rosbag2 bag directory (metadata.yaml is missing)")
        sequence = bag
    from nr_reloc.datasets import open_sequence

    full = open_sequence(sequence, **options)
    if sel is None:
        return full
    idx = select_positions(len(full), sel, f"--frames {frames} of {sequence}")
    return open_sequence(sequence, indices=idx, **options)


def load_config(path: str | os.PathLike | None) -> tuple[Any, dict | None]:
    """(RelocalizerConfig, baseline section) from one YAML file.

    The file holds the pipeline's keys (config/relocalizer.yaml) and optionally a ``baseline:``
    section of :class:`~nr_reloc.baseline.BaselineConfig` keys, so one file configures both
    methods and the baseline shares the pipeline's ``refine`` settings.
    """
    from nr_reloc.pipeline import RelocalizerConfig

    if path is None:
        # The CLI sets torch's threads itself (--threads); routing uses that setting.
        return RelocalizerConfig(torch_threads=0), None
    import yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        from nr_reloc.config import yaml_error_line

        raise ConfigError(f"{p} is not valid YAML: {yaml_error_line(e)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of configuration keys at the top level")
    baseline = data.pop("baseline", None)
    data.setdefault("torch_threads", 0)  # --threads decides unless the file says otherwise
    return RelocalizerConfig.from_dict(data, str(p)), baseline


def build_method(method: str, map_dir: str | os.PathLike, config_path: str | None, device: str = "cpu"):
    """(relocalizer, scene model) for ``method`` ``"nr"`` (the neural-routing pipeline) or
    ``"baseline"`` (FPFH + RANSAC, refined like the pipeline)."""
    from nr_reloc.mapdir import MapDirectory

    if method not in METHODS:
        raise NrRelocError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    md = MapDirectory(map_dir)
    cfg, baseline_cfg = load_config(config_path)
    if method == "nr":
        from nr_reloc.pipeline import Relocalizer

        reloc = Relocalizer.from_map_dir(md, cfg, device=device)
        scene = getattr(reloc, "scene", None)
        if scene is None:
            from nr_reloc.scene import SceneModel

            scene = SceneModel.load(md)
        return reloc, scene
    from nr_reloc.baseline import BaselineConfig, GlobalRegistrationBaseline
    from nr_reloc.scene import SceneModel

    scene = SceneModel.load(md)
    bcfg = BaselineConfig.from_dict(baseline_cfg, f"{config_path}: baseline")
    reloc = GlobalRegistrationBaseline.from_scene(scene, bcfg, cfg.refine, use_refinement=cfg.use_refinement)
    return reloc, scene


def resolve_device(device: str) -> str:
    if device != "auto":
        return device
    try:
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    except ImportError:
        return "cpu"
